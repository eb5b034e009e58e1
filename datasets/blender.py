"""Blender / NeRF synthetic scenes (nerf_synthetic/<scene>): transforms_<split>.json + RGBA PNGs.

Each frame's `transform_matrix` is camera-to-world in OpenGL camera axes (x right, y up, z back);
`file_path` is relative to the scene folder, usually without extension (`./train/r_0`).
Intrinsics: focal = 0.5 W / tan(0.5 camera_angle_x) at the loaded width, square pixels, principal point
at the image centre ((W - 1) / 2, (H - 1) / 2) in the harness's pixel-centre convention (Blender renders
with the optical axis through the centre of the image rectangle).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from datasets.common import (check_finite, check_rotation, check_scene, evenly_spaced, option_bool, option_int,
                             read_text, require_dir)
from datasets.imageio import IMAGE_SUFFIXES, float_to_uint8, read_image_rgba
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, world_from_cam_from_opengl
from harness.core.scene import Provenance, Scene

SPLITS = ("train", "val", "test")


def _read_transforms(path: Path) -> dict:
    try:
        meta = json.loads(read_text(path, "Blender transforms file"))
    except json.JSONDecodeError as exc:
        raise HarnessError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or "camera_angle_x" not in meta or not isinstance(meta.get("frames"), list):
        raise HarnessError(f"{path}: expected a JSON object with 'camera_angle_x' and a 'frames' list")
    return meta


def _frame_image(folder: Path, frame: dict, transforms: Path, index: int) -> Path:
    if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
        raise HarnessError(f"{transforms}: frame {index} lacks 'file_path' or 'transform_matrix'")
    rel = Path(str(frame["file_path"]))
    candidates = [folder / rel] if rel.suffix.lower() in IMAGE_SUFFIXES else []
    candidates += [folder / f"{rel}{ext}" for ext in (".png", ".PNG", ".jpg", ".jpeg")]
    for c in candidates:
        if c.is_file():
            return c
    raise HarnessError(f"{transforms}: frame {index}: image {folder / rel}(.png) not found")


def _frame_pose(frame: dict, transforms: Path, index: int) -> np.ndarray:
    """The frame's transform_matrix, checked (finite, a rotation, last row 0 0 0 1), as OpenCV world_from_cam."""
    where = f"{transforms}: frame {index}"
    try:
        c2w = np.array(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        c2w = np.zeros(0)
    if c2w.shape not in ((4, 4), (3, 4)):
        raise HarnessError(f"{where}: transform_matrix is not a 4x4 (or 3x4) matrix of numbers")
    check_finite(where, c2w, "transform_matrix")
    check_rotation(where, c2w[:3, :3], "transform_matrix rotation block")
    if c2w.shape == (4, 4) and np.abs(c2w[3] - (0.0, 0.0, 0.0, 1.0)).max() > 1e-6:
        raise HarnessError(f"{where}: transform_matrix last row must be 0 0 0 1, got {' '.join(f'{v:g}' for v in c2w[3])}")
    return world_from_cam_from_opengl(c2w)


def load(path: Path, split: str = "train", n_views: int = 0, white_background: bool = True) -> Scene:
    """Load a Blender scene.

    split:            "train", "val", "test", or "all" (train + val + test, in that order).
    n_views:          > 0 keeps that many evenly spaced frames of each split loaded.
    white_background: composite RGBA on white (rgb * a + (1 - a)) as NeRF/BARF do; False: on black.
    Returns a Scene with world_from_cam (N, 4, 4) OpenCV camera-to-world, K (N, 3, 3), splits
    {split: [indices]} and pose_quality "exact".
    """
    folder = require_dir(path, "Blender scene folder")
    if split == "all":
        splits = list(SPLITS)
    elif split in SPLITS:
        splits = [split]
    else:
        raise HarnessError(f"blender split '{split}' unknown; choose one of {', '.join(SPLITS)}, all")
    n_views = option_int(n_views, "n_views", folder)
    white_background = option_bool(white_background, "white_background", folder)
    background = 1.0 if white_background else 0.0

    names, images, Ks, poses, split_index = [], [], [], [], {}
    for s in splits:
        transforms = folder / f"transforms_{s}.json"
        meta = _read_transforms(transforms)
        try:
            angle_x = float(meta["camera_angle_x"])
        except (TypeError, ValueError):
            raise HarnessError(f"{transforms}: camera_angle_x is not a number") from None
        if not 0.0 < angle_x < math.pi:  # also false for nan
            raise HarnessError(f"{transforms}: camera_angle_x {angle_x} is not an angle in (0, pi) radians")
        frames = meta["frames"]
        if not frames:
            raise HarnessError(f"{transforms}: no frames")
        split_index[s] = []
        for k in evenly_spaced(len(frames), n_views):
            frame = frames[k]
            image_path = _frame_image(folder, frame, transforms, k)
            pose = _frame_pose(frame, transforms, k)
            rgb, alpha = read_image_rgba(image_path)
            if alpha is not None:
                rgb = rgb * alpha[..., None] + background * (1.0 - alpha[..., None])
            h, w = rgb.shape[:2]
            focal = 0.5 * w / math.tan(0.5 * angle_x)
            split_index[s].append(len(images))
            images.append(float_to_uint8(rgb))
            Ks.append(intrinsics_matrix(focal, focal, (w - 1) / 2.0, (h - 1) / 2.0))
            poses.append(pose)
            names.append(image_path.relative_to(folder).as_posix())

    return check_scene(folder, Scene(
        name=folder.name,
        image_names=names,
        images=images,
        K=np.stack(Ks),
        world_from_cam=np.stack(poses),
        provenance=Provenance(
            format="blender",
            path=str(folder),
            pose_quality="exact",
            notes=f"synthetic renders, composited on {'white' if white_background else 'black'}",
            params={"split": split, "n_views": n_views, "white_background": white_background},
        ),
        splits=split_index,
    ))
