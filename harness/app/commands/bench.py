"""`harness bench`: a methods x datasets x seeds matrix of runs and one comparison table (harness.app.bench).

The options a bench and a sweep share (`bench_options`) and how both run (`run_plan`): the plan is checked whole
first (one line and exit 2 on bad input, nothing written), `--plan` prints it, otherwise the runs go to the
backend under one live progress display over the runs, each run's files are written as it ends, and the table is
printed at the end. Exit status 1 when a run did not end ok.
"""

from __future__ import annotations

import signal
import sys
from pathlib import Path

import click

from harness.app.cli_common import check_datasets_package, console, user_errors
from harness.core.errors import HarnessError


def split_list(text: str) -> list[str]:
    return [x.strip() for x in text.split(",") if x.strip()]


def parse_seeds(text: str) -> list[int]:
    try:
        return [int(s) for s in split_list(text)]
    except ValueError:
        raise HarnessError(f"--seeds {text}: expected comma-separated integers") from None


def bench_options(fn):
    """Options of `bench` and `sweep`: seeds, preset, --set, device, folders, backend and its resources, plan and
    resume."""
    for opt in reversed([
        click.option("--seeds", default="0", show_default=True, help="Comma-separated seeds."),
        click.option("--preset", default="default", show_default=True,
                     help="Preset of every method not given one as NAME[PRESET]."),
        click.option("--set", "sets", multiple=True, metavar="[METHOD.]KEY=VALUE",
                     help="A method option for every method (`harness options METHOD`), or for one as "
                          "METHOD.KEY=VALUE; a loader option as dataset.KEY=VALUE; a first stage's as "
                          "init.KEY=VALUE (repeatable)."),
        click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"])),
        click.option("--out", "out_dir", default="recordings", show_default=True, type=click.Path(file_okay=False),
                     help="Folder the bench folder is made in (on the driver, whatever the backend)."),
        click.option("--data-root", default=None,
                     help="Data root (default: $HARNESS_DATA, else ./data; on Ray: each node's own)."),
        click.option("--backend", default="local", show_default=True, type=click.Choice(["local", "ray"]),
                     help="Where runs execute: this machine, or a Ray cluster (pip install 'pose-harness[ray]')."),
        click.option("--jobs", "-j", default=1, show_default=True, type=click.IntRange(min=1),
                     help="Local backend: runs at once, each on cores/JOBS cores."),
        click.option("--address", default=None, metavar="auto|HOST:PORT",
                     help="Ray backend: the cluster (default auto: RAY_ADDRESS, or the one `ray start` runs here)."),
        click.option("--cpus-per-run", default=None, type=click.IntRange(min=1),
                     help="Ray backend: CPUs each run declares and is held to (default 1)."),
        click.option("--retries", default=2, show_default=True, type=click.IntRange(min=0),
                     help="Times a run whose worker was lost (process or node gone) is started again."),
        click.option("--plan", "plan_only", is_flag=True, help="Print the planned runs and exit; runs nothing."),
        click.option("--resume", default=None, type=click.Path(file_okay=False),
                     help="Continue the bench in FOLDER: run only its runs without a finished result."),
    ]):
        fn = opt(fn)
    return fn


def _result_line(res: dict) -> str:
    metrics = res.get("metrics") or {}
    label = (res.get("bench") or {}).get("label") or res["method"]
    return (f"{res['dataset']} {label} seed {res['seed']}: {res['status']} {res['n_registered']}/{res['n_images']}"
            + (f" ate_rel={metrics['ate_rel']:.3g}" if metrics.get("ate_rel") is not None else "")
            + (f" ({res['error']})" if res.get("error") else ""))


def run_plan(make_variants, datasets: list[str], *, seeds, sets, device, out_dir, data_root, backend, jobs,
             address, cpus_per_run, retries, plan_only, resume, spec: dict) -> None:
    """Check the plan on the backend, then print it (--plan) or run it with a progress bar and print the table.

    `make_variants(overrides) -> (variants, overrides for every run)` builds the table's rows."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from harness.app import bench as bench_mod
    from harness.app.backends import get_backend
    from harness.app.config import parse_overrides

    check_datasets_package()
    seed_list = parse_seeds(seeds)
    variants, shared = make_variants(parse_overrides(sets))
    runner_backend = get_backend(backend, jobs=jobs, address=address, cpus_per_run=cpus_per_run, retries=retries)
    err = console()
    with runner_backend:
        planned = bench_mod.prepare_bench(variants, datasets, seed_list, backend=runner_backend, overrides=shared,
                                          out_dir=Path(out_dir), data_root=data_root, device=device,
                                          resume=Path(resume) if resume else None,
                                          spec={**spec, "seeds": seed_list, "overrides": dict(parse_overrides(sets))})
        skipped = len(planned.runs) - len(planned.pending)
        if plan_only:
            for line in planned.plan_lines():
                click.echo(line)
            click.echo(f"{len(planned.runs)} runs planned ({runner_backend.describe()})"
                       + (f"; {skipped} finished in {planned.bench_dir}, {len(planned.pending)} to run"
                          if resume else ""), err=True)
            return
        if skipped:
            err.print(f"resuming {planned.bench_dir}: {skipped} of {len(planned.runs)} runs finished, skipped",
                      markup=False, highlight=False, soft_wrap=True)
        ended: list[dict] = []
        with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                      TimeElapsedColumn(), console=err, transient=False) as bar:
            task = bar.add_task(f"runs ({runner_backend.describe()})", total=len(planned.pending))

            def progress(res: dict) -> None:
                ended.append(res)
                bar.console.print("  " + _result_line(res), markup=False, highlight=False, soft_wrap=True)
                bar.advance(task)

            try:
                results, table = bench_mod.run_bench(planned, runner_backend, progress)
            except KeyboardInterrupt as exc:  # the runs that ended are on disk: say how to go on
                signum = getattr(exc, "signum", signal.SIGINT)
                bar.stop()
                err.print(f"interrupted: {skipped + len(ended)} of {len(planned.runs)} runs have their results in "
                          f"{planned.bench_dir}; go on with the same command and --resume {planned.bench_dir}",
                          markup=False, highlight=False, soft_wrap=True)
                sys.exit(128 + int(signum))
    click.echo(table)
    click.echo(f"\nbench written to {planned.bench_dir} (table.md, results.json, one .rrd/.json/.npz "
               f"per run)", err=True)
    if any(r["status"] != "ok" for r in results):
        sys.exit(1)


@click.command("bench")
@click.option("--methods", required=True, help="Comma-separated method names, each optionally NAME[PRESET].")
@click.option("--datasets", required=True, help="Comma-separated dataset names.")
@bench_options
@user_errors
def bench(methods, datasets, **options) -> None:
    """Run a methods x datasets x seeds matrix and print a markdown table (mean ± std per cell)."""
    from harness.app import bench as bench_mod

    preset = options.pop("preset")
    run_plan(lambda overrides: bench_mod.bench_variants(methods, preset, overrides), split_list(datasets),
             spec={"kind": "bench", "methods": split_list(methods), "datasets": split_list(datasets),
                   "preset": preset}, **options)
