"""Small helpers shared by the real-data loaders (path checks, subsets, numeric text parsing)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError


def require_dir(path: str | Path, what: str = "scene folder") -> Path:
    path = Path(path)
    if not path.is_dir():
        raise HarnessError(f"{path}: {what} not found")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise HarnessError(f"{path}: {what} not found")
    return path


def image_folders(folder: Path) -> list[str]:
    """Names of the `images` / `images_<N>` subfolders present in `folder`, sorted."""
    return sorted(
        p.name for p in folder.iterdir() if p.is_dir() and (p.name == "images" or p.name.startswith("images_"))
    )


def evenly_spaced(n: int, n_views: int) -> list[int]:
    """Indices of `n_views` evenly spaced items out of n, first and last included (all if n_views <= 0 or >= n)."""
    if n_views <= 0 or n_views >= n:
        return list(range(n))
    return [int(i) for i in np.round(np.linspace(0, n - 1, n_views)).astype(int)]


def read_numbers(path: Path, what: str) -> np.ndarray:
    """All whitespace-separated numbers in a text file as float64 (1-D)."""
    require_file(path, what)
    tokens = path.read_text(errors="replace").split()
    try:
        return np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as exc:
        raise HarnessError(f"{path}: {what} is not all numbers ({exc})") from None


def option_int(value, name: str, where: Path) -> int:
    """A loader option as int (the CLI may pass strings such as "8"); HarnessError if it is not an integer."""
    try:
        as_float = float(value)
    except (TypeError, ValueError):
        as_float = float("nan")
    if isinstance(value, bool) or not np.isfinite(as_float) or as_float != int(as_float):
        raise HarnessError(f"{where}: option {name} must be an integer, got {value!r}")
    return int(as_float)


def option_bool(value, name: str, where: Path) -> bool:
    """A loader option as bool; accepts true/false/1/0/yes/no strings (bool("false") would be True)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)) and value in (0, 1):
        return bool(value)
    text = str(value).strip().lower()
    if text in ("true", "1", "yes", "on"):
        return True
    if text in ("false", "0", "no", "off"):
        return False
    raise HarnessError(f"{where}: option {name} must be true or false, got {value!r}")
