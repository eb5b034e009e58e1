"""Course SfM data (WPI RBE549, rbe549/<scene>): 1.png..N.png, calibration.txt (K), matchingI.txt.

matchingI.txt lists features of image I (1-based) and their matches in later images:
  line 1 (optional):  `nFeatures: N` -- N is NOT the number of lines that follow, so files are read to EOF
  every other line:   `n r g b u v  j1 u1 v1  j2 u2 v2 ...` with n - 1 (j, u, v) triplets
(u, v) are pixel coordinates (origin top-left) in image I, (u_k, v_k) the matching feature in image j_k.
Copies come with CRLF (or CR) line ends, blank or trailing-space lines, no header, images named 1.jpg or
0001.png, and calibration.txt as a plain 3x3 or MATLAB-style `K = [fx 0 cx; 0 fy cy; 0 0 1]` with comments or
an image list after it (`parse_calibration`); all are accepted, anything else is refused naming the file and
line. There are no reference poses.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from datasets.common import check_finite, check_intrinsics, check_scene, read_text, require_dir
from datasets.imageio import IMAGE_SUFFIXES, read_image
from harness.core.errors import HarnessError
from harness.core.scene import PairMatches, Provenance, Scene

_HEADER = re.compile(r"^\s*nFeatures\s*:\s*\d+\s*$", re.IGNORECASE)


def _numbered_images(folder: Path) -> list[Path]:
    """Images named <k>.<ext>, k = 1..N (numeric order, so 10.png follows 9.png)."""
    found = {}
    for p in folder.iterdir():
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isascii() and p.stem.isdigit():
            k = int(p.stem)
            if k in found:
                raise HarnessError(f"{folder}: two images numbered {k} ({found[k].name}, {p.name})")
            found[k] = p
    if not found:
        raise HarnessError(f"{folder}: no numbered images (1.png, 2.png, ...) found")
    missing = sorted(set(range(1, max(found) + 1)) - set(found))
    if missing or min(found) != 1:
        raise HarnessError(f"{folder}: images must be numbered 1..{max(found)}; missing {', '.join(map(str, missing))}")
    return [found[k] for k in sorted(found)]


# a comment runs from one of these to the end of its line (MATLAB %, shell / Python #, C++ //)
_COMMENT = re.compile(r"(%|#|//).*")
# a label before the numbers of a row or before the bracket: `K =`, `K:`, `intrinsics:`
_LABEL = re.compile(r"^\s*[A-Za-z_][A-Za-z0-9_]*\s*[:=]")
_SEPARATORS = re.compile(r"[,\s]+")
_WHAT = "calibration file"


def parse_calibration(path: Path) -> np.ndarray:
    """K (3, 3) from a course calibration.txt, in the forms it comes in:

    - plain: three rows of three numbers (or one row of nine), spaces or commas between them;
    - MATLAB style: `K = [fx 0 cx; 0 fy cy; 0 0 1]` (a trailing `;` or not), on one line or over several, rows
      ended by `;` or by the line end, numbers separated by spaces or commas;
    - either with comments (`%`, `#`, `//` to the end of the line), an optional label (`K =`, `K:`) and anything
      after the matrix (an image list, notes), which is ignored.
    Raises HarnessError "<path>:<line>: calibration file: ..." naming the line of the first token that is not a
    finite number, of a row of the wrong length, or of a bracket left open.
    """
    text = read_text(path, _WHAT)
    lines = [_COMMENT.sub("", line) for line in text.splitlines()]
    opened = next((n for n, line in enumerate(lines) if "[" in line), None)
    # the bracket form, unless rows of plain numbers come before the first bracket (then K is the plain rows)
    if opened is not None and not any(_is_number_row(line) for line in lines[:opened]):
        rows = _bracket_rows(path, lines, opened)
    else:
        rows = _plain_rows(path, lines)
    if len(rows) == 1 and len(rows[0][1]) == 9:
        return np.array(rows[0][1], dtype=np.float64).reshape(3, 3)
    if len(rows) < 3:
        where = f"{path}:{rows[-1][0]}" if rows else str(path)
        raise HarnessError(f"{where}: {_WHAT}: expected the 3x3 K (three rows of three numbers, or "
                           f"`K = [fx 0 cx; 0 fy cy; 0 0 1]`), found {len(rows)} row(s)")
    return np.array([r for _, r in rows[:3]], dtype=np.float64)


def _numbers_or_none(path: Path, lineno: int, segment: str, label_ok: bool = False) -> list[float] | None:
    """The numbers of one row (spaces / commas between them; with label_ok, after an optional `K =` label), None for
    an empty row; HarnessError naming the line for a token that is not a finite number."""
    if label_ok:
        segment = _LABEL.sub("", segment, count=1)
    tokens = [t for t in _SEPARATORS.split(segment.strip()) if t]
    if not tokens:
        return None
    values = []
    for token in tokens:
        try:
            value = float(token)
        except ValueError:
            raise HarnessError(f"{path}:{lineno}: {_WHAT}: expected a number, got {token!r}") from None
        if not np.isfinite(value):
            raise HarnessError(f"{path}:{lineno}: {_WHAT}: expected a finite number, got {token!r}")
        values.append(value)
    return values


def _row_of_three(path: Path, lineno: int, values: list[float], n_rows: int) -> None:
    if len(values) != 3 and not (n_rows == 0 and len(values) == 9):
        raise HarnessError(f"{path}:{lineno}: {_WHAT}: expected 3 numbers in row {n_rows + 1} of K, got {len(values)}")


def _plain_rows(path: Path, lines: list[str]) -> list[tuple[int, list[float]]]:
    """Rows of numbers from the top until K is complete (3 rows of 3, or 1 of 9); what follows is not read."""
    rows: list[tuple[int, list[float]]] = []
    for n, line in enumerate(lines, 1):
        values = _numbers_or_none(path, n, line, label_ok=not rows)
        if values is None:
            continue
        _row_of_three(path, n, values, len(rows))
        rows.append((n, values))
        if len(rows) == 3 or len(values) == 9:
            break
    return rows


def _bracket_rows(path: Path, lines: list[str], opened: int) -> list[tuple[int, list[float]]]:
    """Rows inside the bracket that opens on line index `opened`, up to the bracket that closes it: a row ends at
    `;`, at a line end or at an inner `]` (`[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`); text after it is ignored."""
    rows: list[tuple[int, list[float]]] = []
    depth = 0

    def flush(segment: list[str], lineno: int) -> None:
        values = _numbers_or_none(path, lineno, "".join(segment))
        if values is not None:
            _row_of_three(path, lineno, values, len(rows))
            rows.append((lineno, values))
        segment.clear()

    for n in range(opened, len(lines)):
        line = lines[n] if n > opened else lines[n][lines[n].index("["):]
        segment: list[str] = []
        for ch in line:
            if ch == "[":
                flush(segment, n + 1)
                depth += 1
            elif ch == "]":
                flush(segment, n + 1)
                depth -= 1
                if depth == 0:
                    return rows
            elif ch == ";":
                flush(segment, n + 1)
            else:
                segment.append(ch)
        flush(segment, n + 1)
    raise HarnessError(f"{path}:{opened + 1}: {_WHAT}: '[' is never closed by ']'")


def _is_number_row(line: str) -> bool:
    tokens = [t for t in _SEPARATORS.split(_LABEL.sub("", line, count=1).strip()) if t]
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return bool(tokens)


def parse_matching_file(path: Path, image_id: int, sizes_wh: list[tuple[int, int]]) -> dict[int, tuple[list, list, list]]:
    """Parse matching<image_id>.txt -> {j (1-based): ([uv_i], [uv_j], [rgb])} for every image j it matches.

    sizes_wh: (width, height) of images 1..N; every (u, v) must lie in its image, [-0.5, W - 0.5] x [-0.5, H - 0.5]
    in the pixel-centre convention. A UTF-8 byte-order mark at the start is skipped.
    Raises HarnessError "<path>:<line>: expected ..., got ..." on the first malformed line (tokens quoted with
    repr, so an unprintable character shows as an escape).
    """
    n_images = len(sizes_wh)
    out: dict[int, tuple[list, list, list]] = {}
    # utf-8-sig: skip a byte-order mark; newline=None: CRLF -> \n
    with open(path, encoding="utf-8-sig", errors="replace", newline=None) as fh:
        first = True
        for lineno, line in enumerate(fh, 1):
            tokens = line.split()
            if not tokens:
                continue
            # the header is the first line with text (blank lines before it are skipped, like any blank line)
            if first and _HEADER.match(line):
                first = False
                continue
            first = False
            where = f"{path}:{lineno}"
            try:
                values = [float(t) for t in tokens]
            except ValueError:
                bad = next(t for t in tokens if not _is_float(t))
                raise HarnessError(f"{where}: expected numbers 'n r g b u v j u v ...', got {bad!r}") from None
            check_finite(where, values, "numbers 'n r g b u v j u v ...'")
            n = values[0]
            if n != int(n) or n < 1:
                raise HarnessError(f"{where}: expected a feature count n >= 1 first, got {tokens[0]!r}")
            n = int(n)
            expected = 6 + 3 * (n - 1)
            if len(values) != expected:
                raise HarnessError(
                    f"{where}: expected {expected} numbers for n={n} (n r g b u v + {n - 1} x 'j u v'), got {len(values)}"
                )
            rgb = values[1:4]
            if any(c != int(c) or not 0 <= c <= 255 for c in rgb):
                raise HarnessError(f"{where}: expected r g b in 0..255, got {' '.join(tokens[1:4])}")
            uv = values[4:6]
            _check_in_image(where, uv, image_id, sizes_wh)
            for k in range(n - 1):
                j, u, v = values[6 + 3 * k: 9 + 3 * k]
                if j != int(j) or not 1 <= j <= n_images or int(j) == image_id:
                    raise HarnessError(
                        f"{where}: expected an image id in 1..{n_images} other than {image_id}, got {tokens[6 + 3 * k]!r}"
                    )
                _check_in_image(where, (u, v), int(j), sizes_wh)
                uv_i, uv_j, colors = out.setdefault(int(j), ([], [], []))
                uv_i.append(uv)
                uv_j.append((u, v))
                colors.append(rgb)
    return out


def _check_in_image(where: str, uv, image_id: int, sizes_wh: list[tuple[int, int]]) -> None:
    """A feature position (u, v) outside image `image_id` (1-based) is impossible: HarnessError naming the line."""
    w, h = sizes_wh[image_id - 1]
    u, v = uv
    if not (-0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5):
        raise HarnessError(f"{where}: feature ({u:g}, {v:g}) lies outside image {image_id} ({w}x{h})")


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def load(path: Path) -> Scene:
    """Load a course scene: images, one K for all (calibration.txt), matches {(i, j): PairMatches} (0-based, i < j).

    world_from_cam is None and pose_quality "none".
    """
    folder = require_dir(path, "matches scene folder")
    calib = folder / "calibration.txt"
    K = parse_calibration(calib)
    check_intrinsics(calib, K)
    files = _numbered_images(folder)
    n = len(files)
    images = [read_image(f) for f in files]  # first: feature positions are checked against the image sizes
    sizes_wh = [(image.shape[1], image.shape[0]) for image in images]

    matching_files = sorted(folder.glob("matching*.txt"))
    if not matching_files:
        raise HarnessError(f"{folder}: no matching<I>.txt files")
    collected: dict[tuple[int, int], tuple[list, list, list]] = {}
    for mf in matching_files:
        m = re.fullmatch(r"matching(\d+)\.txt", mf.name)
        if not m:
            continue
        image_id = int(m.group(1))
        if not 1 <= image_id <= n:
            raise HarnessError(f"{mf}: refers to image {image_id}, but the folder has images 1..{n}")
        for j, (uv_i, uv_j, colors) in parse_matching_file(mf, image_id, sizes_wh).items():
            a, b = image_id - 1, j - 1
            if a > b:  # store pairs with i < j
                a, b, uv_i, uv_j = b, a, uv_j, uv_i
            acc = collected.setdefault((a, b), ([], [], []))
            acc[0].extend(uv_i)
            acc[1].extend(uv_j)
            acc[2].extend(colors)

    matches = {
        pair: PairMatches(
            uv_i=np.array(uv_i, dtype=np.float64).reshape(-1, 2),
            uv_j=np.array(uv_j, dtype=np.float64).reshape(-1, 2),
            colors=np.array(colors, dtype=np.uint8).reshape(-1, 3),
        )
        for pair, (uv_i, uv_j, colors) in sorted(collected.items())
    }
    return check_scene(folder, Scene(
        name=folder.name,
        image_names=[f.name for f in files],
        images=images,
        K=np.repeat(K[None], n, axis=0),
        world_from_cam=None,
        provenance=Provenance(
            format="matches",
            path=str(folder),
            pose_quality="none",
            notes="given feature matches (with outliers); no reference poses",
            params={"n_pairs": len(matches)},
        ),
        matches=matches,
    ))
