"""What every pose-file reader returns (`PoseFile`), how its entries are matched to a scene's images (`match`), and
the checks the readers share (text lines, numbers, quaternions, rotations).

Conventions: every pose here is the harness's `world_from_cam`, (4, 4) float64 camera-to-world with OpenCV camera axes
(x right, y down, z forward); a reader converts its format's convention once, with the converters of
harness.core.geometry. Intrinsics are (3, 3) in the harness's pixel-centre convention (the centre of the top-left
pixel is (0, 0); COLMAP and nerfstudio put it at (0.5, 0.5)), in pixels of the image size the file states.

Bad input is refused with one HarnessError line that names the file and, where the file has them, the line (text),
frame (JSON), row (.npy) or image id (COLMAP binary): a malformed or short line, a number that is nan or inf, a
rotation that is not one (determinant and orthogonality error; a quaternion's norm), duplicate images, names that
match no image of the scene (up to 5 listed, and the count), an empty file.

Matching rules (`match`), one per `PoseFile.match`:
- "name" (COLMAP, nerfstudio, LLFF with an image folder, harness .npz): an entry's name matches a scene image whose
  name is the same, else the same without its extension, else whose file name (last path part) is the same, else
  whose file-name stem is the same -- the first of these that picks exactly one image (so `images/IMG_1.JPG` in a
  COLMAP model matches `IMG_1.png` of LLFF's downsampled folder, and nerfstudio's `./train/r_0` matches `train/r_0.png`).
- "timestamp" (TUM): the timestamp column holds image-name stems (or names), matched as for "name" when any of them
  is one; otherwise frame indices, integral numbers 0..N-1 of the scene's image order.
- "order" (KITTI): line k is image k.
- "sorted" (LLFF without an image folder): row k is the k-th image of the scene in sorted-name order, as LLFF's
  imgs2poses wrote it; the row count must equal the scene's image count.
Images that no entry matches are unregistered, as for any method; two entries that match one image are refused.

Focal error (stats, where the file has intrinsics: COLMAP, nerfstudio, LLFF, harness .npz): over the matched images,
with f = (fx + fy) / 2 in pixels of the scene's images (the file's K rescaled to them), `focal_err_rel_mean` and
`focal_err_rel_max` of |f_file / f_scene - 1|, and `focal_err_px_mean` of |f_file - f_scene|.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np

from datasets.common import ROTATION_ATOL, check_finite, check_rotation, read_text
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, scale_intrinsics

MATCH_RULES = ("name", "timestamp", "order", "sorted")
MAX_LISTED = 5  # names that match no image: how many a message lists before the count


@dataclass
class PoseFile:
    """The poses of one file, in the harness convention, before they are matched to a scene.

    path, format:   the file (or COLMAP folder) and its format name.
    keys:           M entry keys: image names ("name"), TUM timestamp tokens ("timestamp"), or "" ("order", "sorted").
    match:          the matching rule (module docstring, MATCH_RULES).
    where:          M places for messages (`path:line`, `path: frame 3`, `path: row 2`, `path: image id 5`).
    world_from_cam: (M, 4, 4) float64 OpenCV camera-to-world.
    K:              optional (M, 3, 3) intrinsics (pixel-centre convention) for images of `sizes`.
    sizes:          optional M (width, height) the intrinsics refer to; None: the scene's image sizes.
    fov_x:          optional (M,) horizontal field of view [radians] where a file gives only that (Blender,
                    instant-ngp `camera_angle_x`): K follows at matching from the scene image's width w, focal
                    0.5 w / tan(fov_x / 2), square pixels, principal point at the image centre.
    points:         optional (P, 3) sparse points in the poses' frame; point_colors (P, 3) uint8.
    tracks:         optional (T, 4) float64 rows (point index, entry index, u, v), u, v in the pixel-centre
                    convention and pixels of `sizes`.
    stats:          what the reader knows for the results JSON (e.g. which COLMAP sub-model it took).
    notes:          lines for the user (stderr), e.g. which sub-model was taken and why.
    """

    path: Path
    format: str
    keys: list[str]
    match: str
    where: list[str]
    world_from_cam: np.ndarray
    K: np.ndarray | None = None
    sizes: list[tuple[float, float]] | None = None
    fov_x: np.ndarray | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    tracks: np.ndarray | None = None
    stats: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.match not in MATCH_RULES:
            raise ValueError(f"PoseFile: unknown match rule {self.match!r}")
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
        if not len(self.keys) == len(self.where) == len(self.world_from_cam):
            raise ValueError("PoseFile: keys, where and world_from_cam differ in length")
        if len(self.world_from_cam) == 0:
            raise HarnessError(f"{self.path}: no poses in the file")


@dataclass
class MatchedPoses:
    """A PoseFile matched to a scene's N images: what the external method returns (MethodResult's fields).

    world_from_cam (N, 4, 4) (NaN where unregistered), registered (N,), K (N, 3, 3) or None (the file has no
    intrinsics; else the file's where registered, scaled to the scene's image sizes, and the scene's elsewhere),
    points / point_colors / tracks (image index = scene index, pixels of the scene's images), stats, notes.
    """

    image_names: list[str]
    world_from_cam: np.ndarray
    registered: np.ndarray
    K: np.ndarray | None
    points: np.ndarray | None
    point_colors: np.ndarray | None
    tracks: np.ndarray | None
    stats: dict
    notes: list[str]


@dataclass
class Estimate:
    """What an export writes: one run's poses (or the scene's reference) with what the formats need beside them.

    image_names (N), world_from_cam (N, 4, 4) OpenCV camera-to-world, registered (N,), K (N, 3, 3) pixel-centre
    convention, sizes N (width, height), optional points (P, 3) / point_colors (P, 3) uint8 / tracks (T, 4) rows
    (point index, image index, u, v) as in MethodResult.
    """

    image_names: list[str]
    world_from_cam: np.ndarray
    registered: np.ndarray
    K: np.ndarray
    sizes: list[tuple[int, int]]
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    tracks: np.ndarray | None = None

    def require_all_registered(self, fmt: str) -> None:
        """Formats with one pose per image in a fixed order (KITTI, LLFF) cannot leave an image out."""
        missing = np.flatnonzero(~self.registered)
        if missing.size:
            names = ", ".join(self.image_names[i] for i in missing[:MAX_LISTED])
            raise HarnessError(f"{fmt} has no way to mark an unregistered image, and {missing.size} of "
                               f"{len(self.registered)} are ({names}{' ...' if missing.size > MAX_LISTED else ''}); "
                               f"export tum, colmap or nerfstudio instead")


# --------------------------------------------------------------------------------------------------
# Text files: lines and numbers


def text_lines(path: Path, what: str) -> list[tuple[int, list[str]]]:
    """(line number, tokens) of every line that is neither blank nor a '#' comment; HarnessError for an empty file."""
    path = Path(path)
    text = read_text(path, what)
    lines = [(k, line.split()) for k, line in enumerate(text.splitlines(), 1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise HarnessError(f"{path}: empty file (no {what} lines)")
    return lines


def first_line_width(path: Path) -> int | None:
    """How many fields the first data line of a text file holds (format detection), where all but the first
    (a TUM timestamp may be an image name) are numbers; None if others are words or the file has no data line."""
    try:
        with open(path, encoding="utf-8-sig", errors="replace") as fh:
            for line in fh:
                if line.strip() and not line.lstrip().startswith("#"):
                    tokens = line.split()
                    try:
                        [float(t) for t in tokens[1:]]
                    except ValueError:
                        return None
                    return len(tokens)
    except OSError:
        return None
    return None


def numbers(tokens: list[str], where: str, what: str, count: int) -> np.ndarray:
    """Exactly `count` finite numbers from `tokens`, else HarnessError "<where>: <what>: ..."."""
    if len(tokens) != count:
        raise HarnessError(f"{where}: expected {count} numbers ({what}), got {len(tokens)}")
    values = np.empty(count)
    for k, token in enumerate(tokens):
        try:
            values[k] = float(token)
        except ValueError:
            raise HarnessError(f"{where}: {what}: expected a number, got {token!r}") from None
    check_finite(where, values, what)
    return values


def check_quaternion(where: str, q: np.ndarray, what: str = "quaternion") -> None:
    """A unit quaternion to ROTATION_ATOL (files print ~6-17 digits); else one line with its norm."""
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > ROTATION_ATOL:
        raise HarnessError(f"{where}: {what} is not a rotation: its norm is {norm:.6g}, a rotation's is 1 "
                           f"(tolerance {ROTATION_ATOL:g})")


def check_pose_matrix(where: str, M: np.ndarray, what: str) -> None:
    """A (3, 4) or (4, 4) rigid matrix: finite, a rotation block (det, orthogonality), last row 0 0 0 1."""
    check_finite(where, M, what)
    check_rotation(where, M[:3, :3], f"{what} rotation block")
    if M.shape == (4, 4) and np.abs(M[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        raise HarnessError(f"{where}: {what} last row must be 0 0 0 1, got {' '.join(f'{v:g}' for v in M[3])}")


# --------------------------------------------------------------------------------------------------
# Matching to a scene


def _name_keys(name: str) -> list[str]:
    """The match levels of one name: full path, path without extension, file name, file-name stem."""
    path = PurePosixPath(str(name).replace("\\", "/"))
    parts = [p for p in path.parts if p not in (".", "")]
    full = "/".join(parts)
    base = parts[-1] if parts else ""
    no_ext = full[: len(full) - len(PurePosixPath(base).suffix)] if base else full
    return [full, no_ext, base, PurePosixPath(base).stem if base else ""]


def _match_names(keys: list[str], image_names: list[str]) -> list[int | None]:
    """Scene index per key (None: no image), by the first level of `_name_keys` that picks exactly one image."""
    levels: list[dict[str, list[int]]] = [{} for _ in range(4)]
    for i, name in enumerate(image_names):
        for level, key in zip(levels, _name_keys(name)):
            level.setdefault(key, []).append(i)
    out: list[int | None] = []
    for key in keys:
        hit = None
        for level, k in zip(levels, _name_keys(key)):
            if k and len(level.get(k, ())) == 1:
                hit = level[k][0]
                break
        out.append(hit)
    return out


def _place(pose_file: PoseFile, k: int) -> str:
    """Where entry k is, without the file name: 'line 7', 'frame 3', 'row 2', 'images.txt:4' (a model folder's file)."""
    rest = pose_file.where[k].removeprefix(str(pose_file.path))
    return f"line {rest[1:]}" if re.fullmatch(r":\d+", rest) else rest.lstrip("/: ")


def _unmatched_error(pose_file: PoseFile, bad: list[int], scene: str, n: int, kind: str) -> HarnessError:
    listed = ", ".join(f"{pose_file.keys[k]!r} ({_place(pose_file, k)})" for k in bad[:MAX_LISTED])
    more = f" ... {len(bad)} in all" if len(bad) > MAX_LISTED else ""
    return HarnessError(f"{pose_file.path}: {len(bad)} of {len(pose_file.keys)} {kind} match no image of scene "
                        f"{scene} ({n} images): {listed}{more}")


def _timestamp_indices(pose_file: PoseFile, image_names: list[str]) -> tuple[list[int | None], str]:
    """TUM timestamps: image-name stems where any is one ("timestamp=name"), else integral frame indices 0..N-1
    ("timestamp=index")."""
    by_name = _match_names(pose_file.keys, image_names)
    if any(i is not None for i in by_name):
        return by_name, "timestamp=name"
    out: list[int | None] = []
    for token in pose_file.keys:
        try:
            value = float(token)
        except ValueError:
            value = float("nan")
        out.append(int(value) if np.isfinite(value) and value == int(value) and 0 <= value < len(image_names)
                   else None)
    return out, "timestamp=index"


def match(pose_file: PoseFile, image_names: list[str], sizes: list[tuple[int, int]], scene_K: np.ndarray,
          scene: str = "") -> MatchedPoses:
    """Match `pose_file`'s entries to a scene (names, (width, height) and K per image), by its rule.

    Raises HarnessError for duplicate keys, entries that match no image (up to MAX_LISTED listed, and the count),
    two entries matching one image, and a row count that differs from the scene's where the rule needs them equal.
    """
    n = len(image_names)
    m = len(pose_file.keys)
    if pose_file.match in ("name", "timestamp"):
        first: dict[str, int] = {}
        for k, key in enumerate(pose_file.keys):
            if key in first:
                raise HarnessError(f"{pose_file.where[k]}: duplicate image {key!r} (also at "
                                   f"{_place(pose_file, first[key])})")
            first[key] = k
    rule = pose_file.match
    if pose_file.match == "name":
        index = _match_names(pose_file.keys, image_names)
        kind = "names"
    elif pose_file.match == "timestamp":
        index, rule = _timestamp_indices(pose_file, image_names)
        kind = "timestamps (neither image-name stems nor frame indices)"
    elif pose_file.match == "order":
        index = [k if k < n else None for k in range(m)]
        kind = "lines (more poses than images)"
    else:  # sorted
        if m != n:
            raise HarnessError(f"{pose_file.path}: {m} rows, scene {scene} has {n} images (rows are the images in "
                               f"sorted-name order, so the counts must be equal; or put the images folder beside "
                               f"the file to match by name)")
        index = [int(i) for i in np.argsort(np.array(image_names, dtype=object), kind="stable")]
    bad = [k for k, i in enumerate(index) if i is None]
    if bad:
        raise _unmatched_error(pose_file, bad, scene, n, kind)
    taken: dict[int, int] = {}
    for k, i in enumerate(index):
        if i in taken:
            raise HarnessError(f"{pose_file.where[k]}: duplicate image: {pose_file.keys[k]!r} and "
                               f"{pose_file.keys[taken[i]]!r} "
                               f"({_place(pose_file, taken[i])}) "
                               f"both match {image_names[i]!r}")
        taken[i] = k

    index_arr = np.array(index, dtype=int)
    world_from_cam = np.full((n, 4, 4), np.nan)
    world_from_cam[index_arr] = pose_file.world_from_cam
    registered = np.zeros(n, bool)
    registered[index_arr] = True
    stats = {"poses_format": pose_file.format, "poses_file": str(pose_file.path), "match_rule": rule,
             "n_poses_in_file": m, **pose_file.stats}

    K = None
    if pose_file.K is not None or pose_file.fov_x is not None:
        K = np.array(scene_K, dtype=np.float64, copy=True)
        for k, i in enumerate(index):
            if pose_file.K is not None:
                K[i] = _to_scene_pixels(pose_file.K[k], pose_file.sizes[k] if pose_file.sizes else None, sizes[i])
            else:
                w, h = sizes[i]
                focal = 0.5 * w / np.tan(0.5 * pose_file.fov_x[k])
                K[i] = intrinsics_matrix(focal, focal, (w - 1) / 2.0, (h - 1) / 2.0)
        f_est = 0.5 * (K[index_arr, 0, 0] + K[index_arr, 1, 1])
        f_ref = 0.5 * (scene_K[index_arr, 0, 0] + scene_K[index_arr, 1, 1])
        rel = np.abs(f_est / f_ref - 1.0)
        stats.update(focal_err_rel_mean=float(rel.mean()), focal_err_rel_max=float(rel.max()),
                     focal_err_px_mean=float(np.abs(f_est - f_ref).mean()))

    tracks = None
    if pose_file.tracks is not None and len(pose_file.tracks):
        tracks = np.array(pose_file.tracks, dtype=np.float64, copy=True)
        entry = tracks[:, 1].astype(int)
        tracks[:, 1] = index_arr[entry]
        if pose_file.sizes is not None:  # observations in pixels of the scene's images
            for k in np.unique(entry):
                rows = entry == k
                sx, sy = (sizes[index[k]][0] / pose_file.sizes[k][0], sizes[index[k]][1] / pose_file.sizes[k][1])
                tracks[rows, 2] = sx * (tracks[rows, 2] + 0.5) - 0.5
                tracks[rows, 3] = sy * (tracks[rows, 3] + 0.5) - 0.5
    return MatchedPoses(list(image_names), world_from_cam, registered, K, pose_file.points, pose_file.point_colors,
                        tracks, stats, list(pose_file.notes))


def _to_scene_pixels(K: np.ndarray, file_size: tuple[float, float] | None, scene_size: tuple[int, int]) -> np.ndarray:
    """K for an image of `file_size` rescaled to the scene's image size (the file may describe the full-resolution
    images of a downsampled scene, as COLMAP models of LLFF scenes do)."""
    if file_size is None or tuple(file_size) == tuple(scene_size):
        return np.array(K, dtype=np.float64)
    return scale_intrinsics(K, scene_size[0] / file_size[0], scene_size[1] / file_size[1])
