"""`harness sweep`: one method over a grid of option values (x datasets x seeds), on either backend.

Every point of the grid is a row of the table (`barf steps=1000 lr=0.001`), each cell mean ± std over the seeds.
A sweep is a bench whose rows are option values: the same plan checks, --plan, --resume, progress display and
folder layout (harness.app.commands.bench).
"""

from __future__ import annotations

import click

from harness.app.cli_common import user_errors
from harness.app.commands.bench import bench_options, run_plan, split_list


@click.command("sweep")
@click.option("--method", "-m", required=True, help="The method (NAME or NAME[PRESET]).")
@click.option("--dataset", "-d", "datasets", required=True, help="Dataset name (or comma-separated names).")
@click.option("--grid", "grid", multiple=True, required=True, metavar="KEY=V1,V2,...",
              help="An option and its values (repeatable: the runs cover every combination); dataset.KEY too.")
@bench_options
@user_errors
def sweep(method, datasets, grid, **options) -> None:
    """Run METHOD at every point of an option grid and print one table, a row per option value."""
    from harness.app import bench as bench_mod

    values = bench_mod.parse_grid(list(grid))
    preset = options.pop("preset")
    run_plan(lambda overrides: bench_mod.sweep_variants(method, values, preset, overrides), split_list(datasets),
             spec={"kind": "sweep", "method": method, "grid": values, "datasets": split_list(datasets),
                   "preset": preset}, **options)
