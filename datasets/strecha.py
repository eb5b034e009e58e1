"""Strecha et al. (CVPR 2008) multi-view benchmark scenes (strecha/<scene>): images + gt_dense_cameras/*.camera.

A `.camera` file has 26 numbers on 9 lines: K (3x3, full resolution), radial distortion (3, zero for the
undistorted images), R (3x3, camera-to-world, OpenCV axes), C (camera centre, metres), width height
(full resolution). Image `0000.png` goes with `0000.png.camera` / `0000.jpg.camera` (same stem).

K is scaled to the loaded image size with `scale_intrinsics` (pixel-centre convention). A
`K_images_<factor>.txt` beside the cameras is used instead when it agrees with the scaled K (it is the
file the data was checked with); when it disagrees it is ignored and the provenance notes say so.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from datasets.common import (check_intrinsics, check_positive, check_rotation, check_scene, image_folders, option_int,
                             read_numbers, require_dir)
from datasets.imageio import list_images, read_image
from harness.core.errors import HarnessError
from harness.core.geometry import project_rotation, scale_intrinsics, world_from_cam_from_strecha
from harness.core.scene import Provenance, Scene

# A K file is "consistent" with the scaled .camera K when every entry agrees to this many pixels.
K_FILE_TOLERANCE_PX = 0.05


def read_camera(path: Path) -> dict:
    """Parse one .camera file -> {K (3,3), distortion (3,), R_c2w (3,3), centre (3,), size_wh (2,)} (full res)."""
    v = read_numbers(path, "Strecha camera file")  # refuses nan / inf, naming the line
    if v.size != 26:
        raise HarnessError(f"{path}: expected 26 numbers (K, distortion, R, C, width height), got {v.size}")
    K, R = v[:9].reshape(3, 3), v[12:21].reshape(3, 3)
    check_intrinsics(f"{path}: lines 1-3", K)
    # The files carry 6 significant digits; re-orthonormalise, but refuse anything that is not a rotation.
    check_rotation(f"{path}: lines 5-7", R, "R")
    check_positive(f"{path}: line 9", v[24:26], "width height")
    return {
        "K": K,
        "distortion": v[9:12],
        "R_c2w": project_rotation(R),
        "centre": v[21:24],
        "size_wh": v[24:26],
    }


def _camera_files(camera_dir: Path) -> dict[str, Path]:
    cams = sorted(camera_dir.glob("*.camera"))
    if not cams:
        raise HarnessError(f"{camera_dir}: no *.camera files")
    return {p.name.split(".")[0]: p for p in cams}


def load(path: Path, factor: int = 4) -> Scene:
    """Load a Strecha scene.

    factor: images_<factor>/ (images/ for factor 1). If images_<factor>/ is absent but full-resolution
            images/ exist, those are downsampled in memory by `factor` (cv2.INTER_AREA, as images_4 was made).
    Returns a Scene with world_from_cam (N, 4, 4) OpenCV camera-to-world (metric), K per loaded image,
    pose_quality "calibrated".
    """
    folder = require_dir(path, "Strecha scene folder")
    factor = option_int(factor, "factor", folder)
    if factor < 1:
        raise HarnessError(f"{folder}: Strecha factor must be >= 1, got {factor}")
    image_dir = folder / ("images" if factor == 1 else f"images_{factor}")
    downsample = 1
    if not image_dir.is_dir() and (folder / "images").is_dir():
        image_dir, downsample = folder / "images", factor
    if not image_dir.is_dir():
        present = image_folders(folder)
        have = f"found: {', '.join(present)}" if present else "no images*/ folder found"
        raise HarnessError(f"{image_dir}: image folder for factor {factor} not found ({have})")
    camera_dir = folder / "gt_dense_cameras"
    if not camera_dir.is_dir():
        raise HarnessError(f"{camera_dir}: Strecha camera folder not found")

    files = list_images(image_dir)
    cams = _camera_files(camera_dir)
    if len(files) != len(cams):
        raise HarnessError(f"{camera_dir}: {len(cams)} .camera files but {len(files)} images in {image_dir}")

    k_file = folder / f"K_images_{factor}.txt"
    k_from_file = None
    if k_file.is_file():
        v = read_numbers(k_file, "intrinsics file")
        if v.size != 9:
            raise HarnessError(f"{k_file}: expected 9 numbers (3x3 K), got {v.size}")
        k_from_file = v.reshape(3, 3)
        check_intrinsics(k_file, k_from_file)
    notes = []

    images, Ks, poses = [], [], []
    for f in files:
        stem = f.name.split(".")[0]
        if stem not in cams:
            raise HarnessError(f"{f}: no matching {stem}.*.camera in {camera_dir}")
        cam = read_camera(cams[stem])
        image = read_image(f)
        if downsample > 1:
            h0, w0 = image.shape[:2]
            image = cv2.resize(image, (w0 // downsample, h0 // downsample), interpolation=cv2.INTER_AREA)
        h, w = image.shape[:2]
        full_w, full_h = cam["size_wh"]
        sx, sy = w / full_w, h / full_h
        if abs(sx - sy) > 0.01 * max(sx, sy):
            raise HarnessError(
                f"{f}: image is {w}x{h} but {cams[stem].name} is for {full_w:g}x{full_h:g} (not a uniform rescale)"
            )
        K = scale_intrinsics(cam["K"], sx, sy)
        if k_from_file is not None:
            if np.max(np.abs(k_from_file - K)) <= K_FILE_TOLERANCE_PX:
                K = k_from_file.copy()
            elif not notes:
                notes.append(f"{k_file.name} disagrees with the scaled .camera K (ignored)")
        images.append(image)
        Ks.append(K)
        poses.append(world_from_cam_from_strecha(cam["R_c2w"], cam["centre"]))

    if downsample > 1:
        notes.append(f"images/ downsampled {downsample}x in memory (INTER_AREA)")
    return check_scene(folder, Scene(
        name=folder.name,
        image_names=[f.name for f in files],
        images=images,
        K=np.stack(Ks),
        world_from_cam=np.stack(poses),
        provenance=Provenance(
            format="strecha",
            path=str(folder),
            pose_quality="calibrated",
            notes="; ".join(["metric, laser-scan based reference cameras", *notes]),
            params={"factor": factor, "image_dir": image_dir.name},
        ),
    ))
