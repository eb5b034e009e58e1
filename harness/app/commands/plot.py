"""`harness plot RUN|BENCH_FOLDER [-o DIR]`: figures of a run (trajectory from above and the side, errors per image,
the NeRF family's curves along step) or a bench's summary.png (harness/app/figures.py says what each shows)."""

from __future__ import annotations

from pathlib import Path

import click

from harness.app.cli_common import user_errors
from harness.core.errors import HarnessError


def plot_target(target: Path, out_dir: Path | None = None) -> list[Path]:
    """The PNGs written for a run (its .json or .rrd) or a bench folder (summary.png, default beside table.md)."""
    from harness.app import figures

    target = Path(target)
    if target.is_dir():
        if not (target / "results.json").is_file():
            raise HarnessError(f"{target}: not a bench folder (no results.json); give a run's .json to plot a run")
        return [figures.bench_summary(target / "results.json",
                                      None if out_dir is None else Path(out_dir) / "summary.png")]
    json_path = target.with_suffix(".json")
    if not json_path.is_file():
        raise HarnessError(f"{target}: no results JSON ({json_path})")
    return figures.run_figures(json_path, out_dir)


@click.command("plot")
@click.argument("target", type=click.Path())
@click.option("-o", "--out", "out_dir", default=None, type=click.Path(file_okay=False),
              help="Folder for the PNGs (default: beside the run's JSON, or the bench folder).")
@user_errors
def plot(target, out_dir) -> None:
    """Write figures of a run (RUN.json) or a bench folder (summary.png): trajectories, errors, curves."""
    for png in plot_target(Path(target), Path(out_dir) if out_dir else None):
        click.echo(str(png))
