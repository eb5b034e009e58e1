"""LLFF `poses_bounds.npy` (imgs2poses.py): per image 17 numbers, a 3x5 [R | C | hwf] and near / far bounds.

Convention: R's columns are the camera's (down, right, back) axes in world coordinates, C the camera centre, hwf the
full-resolution height, width and focal. The harness converts with the LLFF loader's converter
(harness.core.geometry.world_from_cam_from_llff: OpenCV axes = [c1, c0, -c2]); that column swap is its own inverse,
so the writer uses the same function the other way. Rows are checked by datasets.llff.read_poses_bounds (rotations,
finite centres, positive hwf and bounds, near < far; bad rows named, 0-based).

Intrinsics: focal from hwf, principal point at the image centre, at hwf's H x W, rescaled to the scene's image size
(as the LLFF loader does), so its focal error against the scene's K is in the stats.

Matching: with an image folder beside the file (`images/`, else the first `images_<N>/`), its files in sorted order
name the rows, matched by name (harness.app.formats.common "name"); without one, row k is the scene's k-th image
in sorted-name order ("sorted", as imgs2poses wrote them), and the counts must be equal.

Writing (`write`): every image (LLFF cannot leave one out), rows in sorted-name order, hwf = the loaded image's
height, width and focal fx. Bounds from the run's 3D points where it has them: per image the 0.1 and 99.9
percentiles of the depths of the points it observes (its tracks; all points in front of it without tracks), as
imgs2poses computes them; without points they are assumed (a note says so): near = D, far = 100 D with D the RMS
distance of the camera centres from their mean (1 when that is 0).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from harness.app.formats.common import Estimate, PoseFile
from harness.core.atomic import atomic_write_bytes
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, invert_pose, transform_points, world_from_cam_from_llff

NAME = "llff"
FILE = "poses_bounds.npy"
MIN_POINTS_FOR_BOUNDS = 2
ASSUMED_NEAR, ASSUMED_FAR = 1.0, 100.0  # x the centres' RMS spread, when the run has no points


def _image_names(folder: Path) -> tuple[str, list[str]] | None:
    """(folder name, sorted image names) of the images folder beside poses_bounds.npy, or None."""
    from datasets.imageio import list_images

    candidates = [folder / "images"] + sorted(p for p in folder.glob("images_*") if p.is_dir())
    for image_dir in candidates:
        if image_dir.is_dir():
            files = list_images(image_dir)
            if files:
                return image_dir.name, sorted(f.name for f in files)
    return None


def read(path: Path) -> PoseFile:
    """poses_bounds.npy (or the folder holding it) -> PoseFile (rule "name" with an image folder, else "sorted")."""
    from datasets.llff import read_poses_bounds

    path = Path(path)
    if path.is_dir():
        path = path / FILE
    if path.is_file() and path.stat().st_size == 0:
        raise HarnessError(f"{path}: empty file")
    poses, bounds = read_poses_bounds(path)
    n = len(poses)
    Ks = np.stack([intrinsics_matrix(f, f, (w - 1) / 2.0, (h - 1) / 2.0) for h, w, f in poses[:, :, 4]])
    sizes = [(float(w), float(h)) for h, w, _ in poses[:, :, 4]]
    where = [f"{path}: row {k}" for k in range(n)]
    stats = {"bounds_near_min": float(bounds[:, 0].min()), "bounds_far_max": float(bounds[:, 1].max())}
    named = _image_names(path.parent)
    if named is not None and len(named[1]) != n:
        raise HarnessError(f"{path}: {n} rows but {len(named[1])} images in {path.parent / named[0]} (row k names "
                           f"the k-th image in sorted order, so the counts must be equal)")
    if named is not None:
        keys, rule = named[1], "name"
        stats["names_from"] = named[0]
    else:
        keys, rule = [f"row {k}" for k in range(n)], "sorted"
    return PoseFile(path, NAME, keys, rule, where, world_from_cam_from_llff(poses), K=Ks, sizes=sizes, stats=stats)


def _bounds(estimate: Estimate) -> tuple[np.ndarray, list[str]]:
    """(N, 2) near / far per image and notes (module docstring)."""
    n = len(estimate.image_names)
    cam_from_world = invert_pose(estimate.world_from_cam)
    points = estimate.points
    why = "the run has no 3D points"
    if points is not None and len(points) >= MIN_POINTS_FOR_BOUNDS:
        tracks = estimate.tracks if estimate.tracks is not None and len(estimate.tracks) else None
        bounds = np.zeros((n, 2))
        untracked = 0
        for i in range(n):
            seen = None if tracks is None else np.unique(tracks[tracks[:, 1] == i, 0].astype(int))
            if seen is None or len(seen) < MIN_POINTS_FOR_BOUNDS:
                seen = slice(None)  # all points, those in front of the camera
                untracked += tracks is not None
            z = transform_points(cam_from_world[i], points[seen])[:, 2]
            z = z[z > 0]
            if len(z) < MIN_POINTS_FOR_BOUNDS:
                why = f"fewer than {MIN_POINTS_FOR_BOUNDS} of its points lie in front of {estimate.image_names[i]}"
                break
            bounds[i] = np.percentile(z, 0.1), np.percentile(z, 99.9)
        else:
            note = f"llff bounds: 0.1 / 99.9 percentiles of the depths of the run's {len(points)} points"
            if untracked:
                note += f" (all points for {untracked} images with fewer than {MIN_POINTS_FOR_BOUNDS} tracked)"
            return bounds, [note]
    centres = estimate.world_from_cam[:, :3, 3]
    spread = float(np.sqrt(np.mean(np.sum((centres - centres.mean(0)) ** 2, axis=1))))
    scale = spread if spread > 0 else 1.0
    bounds = np.tile([ASSUMED_NEAR * scale, ASSUMED_FAR * scale], (n, 1))
    return bounds, [f"llff bounds assumed ({why}): near {bounds[0, 0]:.6g}, far {bounds[0, 1]:.6g} "
                    f"({ASSUMED_NEAR:g} and {ASSUMED_FAR:g} x the cameras' RMS spread {scale:.6g})"]


def write(path: Path, estimate: Estimate) -> list[str]:
    """poses_bounds.npy of every image in sorted-name order (module docstring). Returns notes for the user."""
    estimate.require_all_registered(NAME)
    bounds, notes = _bounds(estimate)
    order = np.argsort(np.array(estimate.image_names, dtype=object), kind="stable")
    # world_from_cam_from_llff swaps the first two columns and negates the third: applied to OpenCV axes it gives
    # LLFF's (down, right, back) columns back.
    llff_axes = world_from_cam_from_llff(estimate.world_from_cam[order, :3, :4])
    rows = np.zeros((len(order), 17))
    for k, i in enumerate(order):
        w, h = estimate.sizes[i]
        K = estimate.K[i]
        hwf = np.array([h, w, K[0, 0]])
        rows[k, :15] = np.concatenate([llff_axes[k, :3, :4], hwf[:, None]], axis=1).reshape(-1)
        rows[k, 15:] = bounds[i]
        if abs(K[1, 1] / K[0, 0] - 1.0) > 1e-9:
            notes.append(f"llff keeps one focal: {estimate.image_names[i]} has fx {K[0, 0]:.6g}, fy "
                         f"{K[1, 1]:.6g}; wrote fx")
    buf = io.BytesIO()
    np.save(buf, rows)
    atomic_write_bytes(Path(path), buf.getvalue())
    return notes
