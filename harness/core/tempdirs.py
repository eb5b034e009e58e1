"""Temporary folders a run needs (COLMAP's database and models): named, removed on every exit path, swept when stale.

`run_tempdir(tag)` makes `<tmp>/pose-harness-tmp-<tag>-<pid>-<random>` and removes it when the block ends, also on
an exception, Ctrl-C, or SIGTERM/SIGHUP (the runner turns those into KeyboardInterrupt). Only SIGKILL can leave one
behind; `sweep_stale()` (called by the runner at start) removes the folders whose process is gone.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

PREFIX = "pose-harness-tmp-"


@contextmanager
def run_tempdir(tag: str, root: str | os.PathLike | None = None) -> Iterator[Path]:
    """A fresh folder for the block's use, removed afterwards whatever happens (but SIGKILL)."""
    path = Path(tempfile.mkdtemp(prefix=f"{PREFIX}{tag}-{os.getpid()}-", dir=root))
    try:
        yield path
    finally:
        shutil.rmtree(path, ignore_errors=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def sweep_stale(root: str | os.PathLike | None = None) -> list[Path]:
    """Remove this project's temporary folders under `root` (default: the system's) whose process has ended."""
    removed = []
    base = Path(root or tempfile.gettempdir())
    for path in base.glob(f"{PREFIX}*"):
        # <tag>-<pid>-<mkdtemp's random part, which has no '-'>: the pid is the second field from the right
        parts = path.name[len(PREFIX):].rsplit("-", 2)
        if len(parts) == 3 and parts[1].isdigit() and path.is_dir() and not _pid_alive(int(parts[1])):
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
    return removed
