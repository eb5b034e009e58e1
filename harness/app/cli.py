"""The `harness` command line: a thin shim over harness.app.runner / bench / tables (imports methods lazily).

Errors caused by the user's input print one line (`error: ...`) and exit with status 2; `--debug` shows tracebacks.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import click

from harness.app.cli_common import check_datasets_package as _check_datasets_package
from harness.app.cli_common import console as _console
from harness.app.cli_common import print_run, user_errors
from harness.core.errors import HarnessError


def _version() -> str:
    from harness import __version__

    return __version__


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--debug", is_flag=True, help="Show full tracebacks instead of one-line errors.")
@click.version_option(_version(), "--version", prog_name="harness", message="%(prog)s %(version)s")
def main(debug: bool) -> None:
    """Pose-estimation experiment harness: run methods on scenes, score them, record them for Rerun."""


@main.command("list")
@click.option("--data-root", default=None, help="Data root (default: $HARNESS_DATA, else ./data).")
@user_errors
def list_cmd(data_root: str | None) -> None:
    """List methods and datasets (and whether each dataset is found under the data root)."""
    from harness.app import registry

    click.echo("methods:")
    width = max(len(n) for n in registry.METHODS)
    for name, spec in registry.METHODS.items():
        click.echo(f"  {name:<{width}}  {spec.description}")
    click.echo(f"datasets (data root: {registry.data_root(data_root)}):")
    width = max(len(n) for n in registry.DATASETS)
    for name, spec in registry.DATASETS.items():
        if spec.subdir is None:
            where = "generated"
        else:
            path = registry.data_root(data_root) / spec.subdir
            where = f"found at {path}" if path.is_dir() else f"not found ({path})"
        click.echo(f"  {name:<{width}}  {spec.description}; {where}")
    click.echo("any folder: " + ", ".join(f"{f}:PATH" for f in registry.FORMATS))


@main.command("options")
@click.argument("method", required=False)
@user_errors
def options_cmd(method: str | None) -> None:
    """List every option of METHOD (or of every method): type, default, choices or range, help, and presets."""
    from harness.app import registry
    from harness.core.options import describe_options

    names = [method] if method else list(registry.METHODS)
    for k, name in enumerate(names):
        cls = registry.method_class(name)
        if k:
            click.echo("")
        click.echo(f"{name}: {cls.description}")
        click.echo("  presets: " + ", ".join(
            p + (f" ({', '.join(f'{a}={b}' for a, b in v.items())})" if v and len(v) <= 4 else f" ({len(v)} changes)" if v else "")
            for p, v in cls.presets.items()))
        if cls.init_option:
            click.echo(f"  first stage: {cls.init_option}=<method>|<results.json> (also {', '.join(cls.init_builtin)});"
                       f" configure it with --set init.preset=P, --set init.KEY=VALUE")
        for info in describe_options(cls.Options):
            allowed = ""
            if info.choices:
                allowed = f" [{'|'.join(map(str, info.choices))}]"
            elif info.minimum is not None or info.maximum is not None:
                lo = "" if info.minimum is None else f"{info.minimum} <= "
                hi = "" if info.maximum is None else f" <= {info.maximum}"
                allowed = f" [{lo}x{hi}]"
            default = ",".join(map(str, info.default)) if isinstance(info.default, list) else info.default
            click.echo(f"  {info.name} ({info.type}, default {default}){allowed}: {info.help}")


def _common_run_options(fn):
    for opt in reversed([
        click.option("--preset", default="default", show_default=True, help="Named method configuration."),
        click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
                     help="Override a method option (`harness options METHOD` lists them), a loader option as "
                          "dataset.KEY=VALUE, or a first stage's as init.KEY=VALUE (repeatable)."),
        click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"])),
        click.option("--out", "out_dir", default="recordings", show_default=True, type=click.Path(file_okay=False),
                     help="Output folder for .rrd/.json/.npz."),
        click.option("--data-root", default=None, help="Data root (default: $HARNESS_DATA, else ./data)."),
    ]):
        fn = opt(fn)
    return fn


@main.command()
@click.option("--method", "-m", required=True, help="Method name (see `harness list`).")
@click.option("--dataset", "-d", required=True, help="Dataset name or FORMAT:PATH.")
@_common_run_options
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--json", "json_path", default=None, type=click.Path(dir_okay=False), help="Also write the results JSON here.")
@click.option("--init-from", "init_from", default=None, type=click.Path(dir_okay=False),
              help="Two-step run: start from this results JSON's poses (the same as --set init=PATH).")
@click.option("--force", is_flag=True, help="Overwrite result files that exist (refused otherwise).")
@click.option("--spawn", is_flag=True, help="Open the recording in the Rerun viewer afterwards.")
@user_errors
def run(method, dataset, preset, sets, device, out_dir, data_root, seed, json_path, init_from, force, spawn) -> None:
    """Run one method on one dataset; write a recording, results JSON and poses; print the metrics."""
    from harness.app import runner
    from harness.app.config import parse_overrides

    _check_datasets_package()
    debug = click.get_current_context().find_root().params.get("debug", False)
    overrides = parse_overrides(sets)
    if init_from:
        if "init" in overrides and overrides["init"] != init_from:
            raise HarnessError(f"--init-from {init_from} and --set init={overrides['init']}: give one of them")
        overrides["init"] = init_from
    req = runner.RunRequest(method=method, dataset=dataset, preset=preset, overrides=overrides,
                            seed=seed, device=device, out_dir=Path(out_dir), data_root=data_root,
                            json_path=Path(json_path) if json_path else None, debug=debug, force=force)
    prepared = runner.prepare(req)  # every check on the input, before the live display and before any write
    console = _console()
    with console.status(f"[bold]{method}[/] on [bold]{dataset}[/] ..."):
        results = runner.run(prepared)
    print_run(results)
    if spawn:
        _open_viewer(Path(results["recording"]))
    if results["status"] != "ok":
        sys.exit(1)


@main.command()
@click.argument("results", nargs=-1, required=True, type=click.Path())
@user_errors
def compare(results) -> None:
    """Print the comparison table from earlier results (JSON files or folders of them)."""
    from harness.app.tables import load_results, markdown_table

    click.echo(markdown_table(load_results(list(results))))


def _open_viewer(path: Path) -> None:
    from harness.app.commands.view import find_recordings

    files = find_recordings(path)
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists() and not shutil.which("rerun"):
        raise HarnessError("the Rerun viewer (`rerun`) is not on PATH; it comes with rerun-sdk")
    subprocess.Popen([exe, *map(str, files)])


@main.command()
@click.argument("what", type=click.Choice(["transnet"]))
@click.option("--preset", default="cpu", show_default=True, help="Training preset.")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE", help="Override a training option.")
@click.option("--seed", default=0, show_default=True, type=int)
@click.option("--device", default="auto", show_default=True, type=click.Choice(["auto", "cpu", "cuda"]))
@click.option("--out", "out_dir", default="recordings/train", show_default=True, type=click.Path(file_okay=False))
@user_errors
def train(what, preset, sets, seed, device, out_dir) -> None:
    """Train a learned method (TransformationNet) and write a checkpoint plus a training recording."""
    from harness.app.config import parse_overrides, resolve_method_config
    from harness.app.runner import resolve_device, seed_everything

    try:
        from methods.transnet import train as train_mod
    except ImportError as exc:
        raise HarnessError(f"training for {what} is not available: {exc}") from None
    config = resolve_method_config(f"train {what}", train_mod.TRAIN_PRESETS, preset, parse_overrides(sets))
    dev = resolve_device(device)
    seed_everything(seed)
    from harness.app.recording import Recorder

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with Recorder(out / f"train-{what}-{preset}-s{seed}.rrd", method=what) as rec:
        rec.log_config({"preset": preset, "seed": seed, "device": dev, **config})
        ckpt = train_mod.main(config, out, dev, seed, rec)
    click.echo(f"checkpoint: {ckpt}")


from harness.app.commands.view import view as _view_command  # noqa: E402 - registered after the group exists

main.add_command(_view_command)
from harness.app.commands.snapshot import snapshot as _snapshot_command  # noqa: E402

main.add_command(_snapshot_command)
from harness.app.commands.plot import plot as _plot_command  # noqa: E402

main.add_command(_plot_command)
from harness.app.commands.bench import bench as _bench_command  # noqa: E402

main.add_command(_bench_command)
from harness.app.commands.sweep import sweep as _sweep_command  # noqa: E402

main.add_command(_sweep_command)
from harness.app.commands.score import score as _score_command  # noqa: E402

main.add_command(_score_command)
from harness.app.commands.export import export as _export_command  # noqa: E402

main.add_command(_export_command)

if __name__ == "__main__":
    main()
