"""`harness view RUN`: open a run's recording (a .rrd, its .json, or a folder such as a bench) in the Rerun viewer."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import click

from harness.app.cli_common import user_errors
from harness.core.errors import HarnessError


def find_recordings(target: Path) -> list[Path]:
    """The .rrd files of `target`: itself (a .rrd), the .rrd beside a results .json, or every .rrd under a folder
    (sorted). HarnessError when there is none."""
    target = Path(target)
    if target.is_dir():
        files = sorted(target.rglob("*.rrd"))
    elif target.suffix == ".rrd":
        files = [target]
    else:
        files = [target.with_suffix(".rrd")]
    files = [f for f in files if f.is_file()]
    if not files:
        raise HarnessError(f"{target}: no .rrd recording found")
    return files


def rerun_executable() -> str:
    """The `rerun` binary that rerun-sdk installs beside this Python (else the one on PATH)."""
    beside = Path(sys.executable).with_name("rerun")
    if beside.exists():
        return str(beside)
    found = shutil.which("rerun")
    if found is None:
        raise HarnessError("the Rerun viewer (`rerun`) is not on PATH; it comes with rerun-sdk")
    return found


@click.command("view")
@click.argument("run_path", type=click.Path())
@user_errors
def view(run_path) -> None:
    """Open a run's recording (a .rrd, its .json, or a folder such as a bench) in the Rerun viewer."""
    files = find_recordings(Path(run_path))
    subprocess.Popen([rerun_executable(), *map(str, files)])
