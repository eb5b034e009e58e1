"""`harness bench`: a methods x datasets x seeds matrix of runs and one comparison table (harness.app.bench)."""

from __future__ import annotations

import sys
from pathlib import Path

import click

from harness.app.cli_common import check_datasets_package, user_errors
from harness.core.errors import HarnessError


@click.command("bench")
@click.option("--methods", required=True, help="Comma-separated method names.")
@click.option("--datasets", required=True, help="Comma-separated dataset names.")
@click.option("--seeds", default="0", show_default=True, help="Comma-separated seeds.")
@click.option("--jobs", "-j", default=1, show_default=True, type=int, help="Runs in parallel (processes).")
@click.option("--preset", default="default", show_default=True, help="Named method configuration.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a method option (`harness options METHOD` lists them), a loader option as "
                   "dataset.KEY=VALUE, or a first stage's as init.KEY=VALUE (repeatable).")
@click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"]))
@click.option("--out", "out_dir", default="recordings", show_default=True, type=click.Path(file_okay=False),
              help="Output folder for .rrd/.json/.npz.")
@click.option("--data-root", default=None, help="Data root (default: $HARNESS_DATA, else ./data).")
@user_errors
def bench(methods, datasets, seeds, jobs, preset, sets, device, out_dir, data_root) -> None:
    """Run a methods x datasets x seeds matrix and print a markdown table (mean ± std per cell)."""
    from harness.app import bench as bench_mod
    from harness.app.config import parse_overrides

    check_datasets_package()
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        raise HarnessError(f"--seeds {seeds}: expected comma-separated integers") from None
    split = lambda s: [x.strip() for x in s.split(",") if x.strip()]  # noqa: E731

    def progress(res: dict) -> None:
        click.echo(f"  {res['dataset']:>20} {res['method']:<16} seed {res['seed']}: {res['status']}"
                   f" {res['n_registered']}/{res['n_images']}"
                   + (f" ate_rel={res['metrics']['ate_rel']:.3g}" if res.get("metrics", {}).get("ate_rel") is not None else "")
                   + (f" ({res['error']})" if res.get("error") else ""), err=True)

    results, table, bench_dir = bench_mod.bench(split(methods), split(datasets), seed_list, preset=preset,
                                                overrides=parse_overrides(sets), jobs=jobs, out_dir=Path(out_dir),
                                                data_root=data_root, device=device, progress=progress)
    click.echo(table)
    click.echo(f"\nbench written to {bench_dir} (table.md, results.json, one .rrd/.json/.npz per run)", err=True)
    if any(r["status"] != "ok" for r in results):
        sys.exit(1)
