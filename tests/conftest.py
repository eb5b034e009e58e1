"""Shared test setup: the data root for real-data tests.

HARNESS_DATA defaults to `<project root>/../shared/data` (project root = parent of tests/) when unset, so
`pytest` run from anywhere finds the shared datasets; tests that need a folder call `require_data` and are
skipped with the reason when it is absent.
"""

from __future__ import annotations

import faulthandler
import os
import signal
import tempfile
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent

# The signal tests send SIGINT / SIGHUP as a user would. A non-interactive shell starts background jobs with SIGINT
# ignored (and nohup ignores SIGHUP); the harness rightly keeps an ignored signal ignored
# (runner.signals_as_interrupts), so here, where the signals are the test's own, they are given their usual handlers.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN:
    signal.signal(signal.SIGHUP, signal.SIG_DFL)

if not os.environ.get("HARNESS_DATA"):
    os.environ["HARNESS_DATA"] = str((PROJECT_ROOT / ".." / "shared" / "data").resolve())


def data_root_path() -> Path:
    """The data root in use (HARNESS_DATA, absolute)."""
    return Path(os.environ["HARNESS_DATA"]).resolve()


def require_data(relpath: str) -> Path:
    """Path of `relpath` under the data root; skips the calling test if that folder or file is missing."""
    path = data_root_path() / relpath
    if not path.exists():
        pytest.skip(f"data not found: {path} (set HARNESS_DATA to a data root holding {relpath})")
    return path


@pytest.fixture
def data_root() -> Path:
    """The data root (HARNESS_DATA) as an absolute Path; it may not exist (use `require_data`)."""
    return data_root_path()


# A test that hangs (a flush that never returns, a worker that never answers) ends the test run after this many
# seconds, instead of holding CI until its overall limit; the slowest test takes about a minute on the 2-core
# reference machine. pytest holds stderr, so the test's name and every thread's traceback go to WATCHDOG_LOG
# (.ci/run prints it when the tests fail).
TEST_WATCHDOG_S = float(os.environ.get("HARNESS_TEST_WATCHDOG_S", "900"))
# One log per pytest-xdist worker (PYTEST_XDIST_WORKER: gw0, gw1, ...): each worker runs its own tests.
WATCHDOG_LOG = Path(tempfile.gettempdir()) / "pose-harness-test-watchdog{}.log".format(
    "-" + os.environ["PYTEST_XDIST_WORKER"] if os.environ.get("PYTEST_XDIST_WORKER") else "")
_watchdog_file = None


@pytest.fixture(autouse=True)
def _watchdog(request):
    global _watchdog_file
    if _watchdog_file is None:
        _watchdog_file = open(WATCHDOG_LOG, "w")  # noqa: SIM115 (held for the whole session)
    _watchdog_file.seek(0)
    _watchdog_file.truncate()
    _watchdog_file.write(f"watchdog: {request.node.nodeid} ran past {TEST_WATCHDOG_S:.0f} s; its threads:\n")
    _watchdog_file.flush()
    faulthandler.dump_traceback_later(TEST_WATCHDOG_S, exit=True, file=_watchdog_file)
    try:
        yield
    finally:
        faulthandler.cancel_dump_traceback_later()
