"""LLFF forward-facing scenes (nerf_llff_data/<scene>): poses_bounds.npy + images_<factor>/.

poses_bounds.npy holds one row of 17 numbers per image, in the sorted order of the image files: a 3x5
matrix [R | C | hwf] (camera-to-world, rotation columns = camera (down, right, back) axes) and near/far
bounds. hwf = (H, W, focal) is for the full-resolution images.

Intrinsics assumption: LLFF keeps only the focal length; the principal point is taken at the image
centre, which in the harness's pixel-centre convention is ((W - 1) / 2, (H - 1) / 2) (COLMAP's (W/2, H/2)
with pixel corners at integers, as `scale_intrinsics` maps it). Pixels are square.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datasets.common import (check_finite, check_positive, check_rotation, check_scene, evenly_spaced, image_folders,
                             option_int, require_dir, require_file)
from datasets.imageio import list_images, read_image
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, world_from_cam_from_llff
from harness.core.scene import Provenance, Scene


def read_poses_bounds(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """poses_bounds.npy -> (poses (N, 3, 5) float64, bounds (N, 2) float64).

    Every row is checked (row i is image i in sorted order, 0-based): the rotation block a rotation, the centre
    finite, hwf H, W and focal positive, bounds 0 < near < far. HarnessError "<path>: row i: ..." otherwise.
    """
    require_file(path, "LLFF pose file")
    try:
        arr = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy raises ValueError/OSError/EOFError/UnpicklingError depending on the damage
        raise HarnessError(f"{path}: cannot read LLFF poses ({type(exc).__name__}: {exc})".replace("\n", " ")) from None
    if arr.ndim != 2 or arr.shape[1] != 17 or arr.shape[0] == 0:
        raise HarnessError(f"{path}: expected an (N, 17) array of LLFF poses and bounds, got shape {arr.shape}")
    arr = arr.astype(np.float64)
    poses, bounds = arr[:, :15].reshape(-1, 3, 5), arr[:, 15:17].copy()
    check_rotation(path, poses[:, :, :3], "pose rotation (columns 0-2 of the 3x5 pose)", row_label="row")
    check_finite(path, poses[:, :, 3], "camera centre (column 3 of the 3x5 pose)", row_label="row")
    check_positive(path, poses[:, :, 4], "hwf (height, width, focal)", row_label="row")
    check_positive(path, bounds, "near/far bounds", row_label="row")
    inverted = np.flatnonzero(bounds[:, 0] >= bounds[:, 1])
    if inverted.size:
        r = int(inverted[0])
        raise HarnessError(f"{path}: row {r}: near bound {bounds[r, 0]:g} is not below far bound {bounds[r, 1]:g}")
    return poses, bounds


def load(path: Path, factor: int = 8, n_views: int = 0) -> Scene:
    """Load an LLFF scene folder.

    factor:  which images to load: images_<factor>/ (images/ for factor 1). K is scaled to the size of
             the images actually found, not to `factor` (folders are sometimes resized to odd sizes).
    n_views: > 0 keeps that many evenly spaced views (first and last included).
    Returns a Scene with world_from_cam (N, 4, 4) OpenCV camera-to-world, K (N, 3, 3), bounds (N, 2),
    pose_quality "estimated" (the reference poses are COLMAP's).
    """
    folder = require_dir(path, "LLFF scene folder")
    factor = option_int(factor, "factor", folder)
    n_views = option_int(n_views, "n_views", folder)
    if factor < 1:
        raise HarnessError(f"{folder}: LLFF factor must be >= 1, got {factor}")
    poses_file = folder / "poses_bounds.npy"
    poses, bounds = read_poses_bounds(poses_file)

    image_dir = folder / ("images" if factor == 1 else f"images_{factor}")
    if not image_dir.is_dir():
        present = image_folders(folder)
        have = f"found: {', '.join(present)}" if present else "no images*/ folder found"
        raise HarnessError(f"{image_dir}: image folder for factor {factor} not found ({have})")
    files = list_images(image_dir)
    if len(files) != len(poses):
        raise HarnessError(
            f"{poses_file}: {len(poses)} poses but {len(files)} images in {image_dir}"
        )

    keep = evenly_spaced(len(files), n_views)
    world_from_cam = world_from_cam_from_llff(poses[keep])
    images, Ks = [], []
    for i in keep:
        image = read_image(files[i])
        h, w = image.shape[:2]
        full_h, full_w, focal = poses[i, :, 4]
        sx, sy = w / full_w, h / full_h
        # A resized folder must be a uniform scaling of the hwf image; otherwise hwf belongs to other images.
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise HarnessError(
                f"{files[i]}: image is {w}x{h} but {poses_file.name} hwf says {full_w:g}x{full_h:g} (not a uniform rescale)"
            )
        Ks.append(intrinsics_matrix(focal * sx, focal * sy, (w - 1) / 2.0, (h - 1) / 2.0))
        images.append(image)

    return check_scene(folder, Scene(
        name=folder.name,
        image_names=[files[i].name for i in keep],
        images=images,
        K=np.stack(Ks),
        world_from_cam=world_from_cam,
        provenance=Provenance(
            format="llff",
            path=str(folder),
            pose_quality="estimated",
            notes="reference poses are COLMAP estimates (arbitrary scale and frame); principal point assumed at the image centre",
            params={"factor": factor, "n_views": n_views, "image_dir": image_dir.name},
        ),
        bounds=bounds[keep],
    ))
