"""Shared test setup: the data root for real-data tests.

HARNESS_DATA defaults to `<project root>/../shared/data` (project root = parent of tests/) when unset, so
`pytest` run from anywhere finds the shared datasets; tests that need a folder call `require_data` and are
skipped with the reason when it is absent.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

PROJECT_ROOT = Path(__file__).resolve().parent.parent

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
