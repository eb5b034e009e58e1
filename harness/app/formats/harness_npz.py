"""The harness's own poses file: a run's `.npz` (or its results `.json`, whose `.npz` lies beside it).

Arrays (harness.app.runner): `world_from_cam` (N, 4, 4) OpenCV camera-to-world, `registered` (N,), `image_names`
(N,), `K` (N, 3, 3) pixel-centre convention, optional `points` (P, 3), `point_colors` (P, 3), `tracks` (T, 4) rows
(point, image, u, v). Already the harness's convention: nothing is converted. The registered images are the entries;
they are matched by name (harness.app.formats.common "name"), so a run on one scene can be scored on another that
holds the same images (a subset, another loader). Bad input names the file and the image (index and name).
"""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from harness.app.formats.common import PoseFile, check_pose_matrix
from harness.core.errors import HarnessError
from datasets.common import check_finite, check_intrinsics

NAME = "harness"


def npz_of(path: Path) -> Path:
    """The .npz of a run: `path` itself, or the results JSON's neighbour (its `poses` entry if that is missing)."""
    path = Path(path)
    if path.suffix != ".json":
        return path
    beside = path.with_suffix(".npz")
    if beside.is_file():
        return beside
    try:
        results = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise HarnessError(f"{path}: not a readable results JSON ({type(exc).__name__})") from None
    poses = results.get("poses") if isinstance(results, dict) else None
    if not isinstance(poses, str) or not Path(poses).is_file():
        raise HarnessError(f"{path}: its poses file {beside} is missing")
    return Path(poses)


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Every array of a run's .npz, checked for the keys and shapes a run writes (one line otherwise)."""
    path = npz_of(path)
    if not path.is_file():
        raise HarnessError(f"{path}: harness poses file not found")
    if path.stat().st_size == 0:
        raise HarnessError(f"{path}: empty file")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: np.asarray(data[key]) for key in data.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise HarnessError(f"{path}: not a readable .npz ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
    missing = [k for k in ("world_from_cam", "registered", "image_names") if k not in arrays]
    if missing:
        raise HarnessError(f"{path}: not a harness poses file: no {', '.join(missing)} "
                           f"(has {', '.join(sorted(arrays)) or 'nothing'})")
    n = len(arrays["image_names"])
    shapes = {"world_from_cam": (n, 4, 4), "registered": (n,), "K": (n, 3, 3), "ref_world_from_cam": (n, 4, 4)}
    for key, shape in shapes.items():
        if key in arrays and arrays[key].shape != shape:
            raise HarnessError(f"{path}: {key} has shape {arrays[key].shape}, expected {shape} for {n} images")
    arrays["registered"] = arrays["registered"].astype(bool)
    arrays["image_names"] = np.array([str(s) for s in arrays["image_names"]], dtype=object)
    return arrays


def read(path: Path) -> PoseFile:
    """A run's .npz (or results .json) -> PoseFile of its registered images (rule "name")."""
    arrays = read_arrays(path)
    path = npz_of(path)
    reg = np.flatnonzero(arrays["registered"])
    if reg.size == 0:
        raise HarnessError(f"{path}: empty: no registered image")
    names = [str(arrays["image_names"][i]) for i in reg]
    where = [f"{path}: image {i} ({arrays['image_names'][i]})" for i in reg]
    poses = arrays["world_from_cam"].astype(np.float64)[reg]
    for at, T in zip(where, poses):
        check_pose_matrix(at, T, "world_from_cam")
    K = None
    if "K" in arrays:
        K = arrays["K"].astype(np.float64)[reg]
        for at, Ki in zip(where, K):
            check_intrinsics(at, Ki)
    points = colors = tracks = None
    if "points" in arrays:
        points = arrays["points"].astype(np.float64).reshape(-1, 3)
        check_finite(path, points, "points", row_label="point")
        if "point_colors" in arrays and len(arrays["point_colors"]) == len(points):
            colors = arrays["point_colors"].astype(np.uint8).reshape(-1, 3)
        if "tracks" in arrays:
            tracks = _tracks(path, arrays["tracks"], reg, len(points), len(arrays["image_names"]))
    return PoseFile(path, NAME, names, "name", where, poses, K=K, points=points, point_colors=colors, tracks=tracks)


def _tracks(path: Path, tracks: np.ndarray, reg: np.ndarray, n_points: int, n_images: int) -> np.ndarray:
    """The npz's tracks on registered images, their image column renumbered to entries (positions in `reg`)."""
    tracks = np.asarray(tracks, dtype=np.float64).reshape(-1, 4)
    check_finite(path, tracks, "tracks", row_label="track")
    point, image = tracks[:, 0].astype(int), tracks[:, 1].astype(int)
    bad = np.flatnonzero((point < 0) | (point >= n_points) | (image < 0) | (image >= n_images))
    if bad.size:
        k = int(bad[0])
        raise HarnessError(f"{path}: track {k}: point {point[k]} / image {image[k]} out of range "
                           f"({n_points} points, {n_images} images)")
    entry_of = np.full(n_images, -1)
    entry_of[reg] = np.arange(len(reg))
    keep = entry_of[image] >= 0
    out = tracks[keep].copy()
    out[:, 1] = entry_of[image[keep]]
    return out
