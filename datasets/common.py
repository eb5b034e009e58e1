"""Small helpers shared by the real-data loaders (path checks, subsets, text parsing, numbers checked at the door).

Every loader refuses non-finite or impossible numbers before any method runs, with one HarnessError line that
names the file and, where the file has them, the row or line. The checks live here so that each loader calls
them once: `check_finite`, `check_positive`, `check_rotation`, `check_intrinsics` on the numbers it reads, and
`check_scene` on the Scene it returns.

`where` arguments are the start of the message: the file (`path`) or the file and its place in it
(`f"{path}:{line}"`, `f"{path}: frame 3"`). With `row_label`, the array's first axis is rows of the file and the
first bad row is named (`row 3`, 0-based, as numpy counts the rows of an .npy array).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.core.errors import HarnessError
from harness.core.scene import Scene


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


def read_text(path: Path, what: str) -> str:
    """A text file as str: UTF-8 with an optional byte-order mark (editors on Windows write one), bad bytes replaced.

    Messages that quote the file's text should quote it with repr (`{token!r}`), so that an unprintable
    character shows as an escape instead of vanishing.
    """
    require_file(path, what)
    return path.read_bytes().decode("utf-8-sig", errors="replace")


def read_numbers(path: Path, what: str) -> np.ndarray:
    """All whitespace-separated numbers in a text file as float64 (1-D); each must be finite.

    HarnessError "<path>:<line>: ..." naming the first token that is not a number or is nan / inf.
    """
    values = []
    for lineno, line in enumerate(read_text(path, what).splitlines(), 1):
        for token in line.split():
            try:
                value = float(token)
            except ValueError:
                raise HarnessError(f"{path}:{lineno}: {what}: expected a number, got {token!r}") from None
            if not np.isfinite(value):
                raise HarnessError(f"{path}:{lineno}: {what}: expected a finite number, got {token!r}")
            values.append(value)
    return np.array(values, dtype=np.float64)


# Default tolerance for a rotation read from a file: entries printed with 6 significant digits are off by ~1e-6,
# a matrix that is not a rotation is off by far more (a 1e-3 error is a 0.06 degree skew).
ROTATION_ATOL = 1e-3


def _rows(bad: np.ndarray, where: str | Path, row_label: str | None) -> tuple[str, int | None]:
    """(message prefix naming the first bad row, its index); (where, None) without rows."""
    if row_label is None:
        return f"{where}", None
    rows = np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))
    first = int(rows[0])
    more = f" (and {len(rows) - 1} more {row_label}s)" if len(rows) > 1 else ""
    return f"{where}: {row_label} {first}{more}", first


def _first_bad(values: np.ndarray, bad: np.ndarray, where: str | Path, row_label: str | None) -> tuple[str, float, str]:
    """(message prefix, the first bad value, ' at index [i, j]' within its row, '' for a scalar)."""
    prefix, row = _rows(bad, where, row_label)
    if row is not None:
        values, bad = values[row], bad[row]
    if bad.ndim == 0:
        return prefix, float(values), ""
    index = tuple(int(i) for i in np.argwhere(bad)[0])
    return prefix, float(values[index]), f" at index {index[0]}" if len(index) == 1 else f" at index {list(index)}"


def check_finite(where: str | Path, values, what: str, row_label: str | None = None) -> None:
    """HarnessError "<where>[: <row_label> r]: <what> has nan at index [i, j]" if any entry is nan or inf."""
    values = np.asarray(values, dtype=np.float64)
    bad = ~np.isfinite(values)
    if bad.any():
        prefix, value, at = _first_bad(values, bad, where, row_label)
        raise HarnessError(f"{prefix}: {what} has {value:g}{at}")


def check_positive(where: str | Path, values, what: str, row_label: str | None = None) -> None:
    """Finite and > 0 (sizes, focal lengths, depths); HarnessError naming the first value that is not."""
    check_finite(where, values, what, row_label)
    values = np.asarray(values, dtype=np.float64)
    bad = ~(values > 0)
    if bad.any():
        prefix, value, at = _first_bad(values, bad, where, row_label)
        raise HarnessError(f"{prefix}: {what} must be positive, got {value:g}{at}")


def check_rotation(where: str | Path, R, what: str = "rotation", row_label: str | None = None,
                   atol: float = ROTATION_ATOL) -> None:
    """R (3, 3), or (N, 3, 3) with row_label, must be finite, orthonormal and of determinant +1 to `atol`.

    The message says by how much it is not a rotation: the determinant and max |R^T R - I|.
    """
    R = np.asarray(R, dtype=np.float64)
    check_finite(where, R, what, row_label)
    stack = R.reshape(-1, 3, 3)
    det = np.linalg.det(stack)
    orthogonality = np.abs(np.swapaxes(stack, -1, -2) @ stack - np.eye(3)).max(axis=(1, 2))
    bad = (np.abs(det - 1.0) > atol) | (orthogonality > atol)
    if bad.any():
        prefix, _ = _rows(bad, where, row_label)
        k = int(np.flatnonzero(bad)[0])
        raise HarnessError(f"{prefix}: {what} is not a rotation matrix (det {det[k]:.6g}, max |R^T R - I| "
                           f"{orthogonality[k]:.3g}; tolerance {atol:g})")


def check_intrinsics(where: str | Path, K, what: str = "K", row_label: str | None = None) -> None:
    """K (3, 3), or (N, 3, 3) with row_label: finite, focal lengths fx = K[0, 0], fy = K[1, 1] > 0, last row 0 0 1.

    Together these make K invertible: an all-zero calibration is refused here, naming its file, instead of as
    `LinAlgError: Singular matrix` deep inside a method.
    """
    K = np.asarray(K, dtype=np.float64)
    check_finite(where, K, what, row_label)
    stack = K.reshape(-1, 3, 3)
    focal = stack[:, [0, 1], [0, 1]]
    last_row_bad = np.abs(stack[:, 2] - (0.0, 0.0, 1.0)).max(axis=1) > 1e-9
    bad = ~(focal > 0).all(axis=1) | last_row_bad
    if bad.any():
        prefix, _ = _rows(bad, where, row_label)
        k = int(np.flatnonzero(bad)[0])
        if last_row_bad[k]:
            problem = f"last row must be 0 0 1, got {' '.join(f'{v:g}' for v in stack[k, 2])}"
        else:
            problem = f"focal lengths fx {focal[k, 0]:g}, fy {focal[k, 1]:g} must be positive"
        raise HarnessError(f"{prefix}: {what} is not a camera matrix ({problem})")


def check_scene(where: str | Path, scene: Scene) -> Scene:
    """The last check of every loader, on what it built: at least one image, none empty, a valid K for each.

    Fewer than the two images most methods need is the runner's business (`Method.min_images`), not the loader's.
    Returns `scene`, so a loader can end with `return check_scene(folder, Scene(...))`.
    """
    if scene.n_images == 0:
        raise HarnessError(f"{where}: no images")
    for name, image, K in zip(scene.image_names, scene.images, scene.K):
        if image.ndim != 3 or image.shape[2] != 3 or image.shape[0] == 0 or image.shape[1] == 0:
            raise HarnessError(f"{where}: image {name} has shape {image.shape}, expected (H >= 1, W >= 1, 3)")
        check_intrinsics(f"{where}: image {name}", K)
    return scene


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
