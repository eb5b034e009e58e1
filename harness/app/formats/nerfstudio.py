"""nerfstudio / instant-ngp `transforms.json` (also Blender's `transforms_<split>.json`), read and written.

Convention: each frame's `transform_matrix` is camera-to-world with OpenGL camera axes (x right, y up, z back);
the harness converts it once with harness.core.geometry.world_from_cam_from_opengl (c2w @ diag(1, -1, -1, 1)).
`applied_transform` / `applied_scale` (what ns-process-data did to COLMAP's world) are not undone: the metrics
align a similarity anyway.

Intrinsics, per frame or at the top level (a frame's own keys win): `fl_x` (`fl_y` defaults to it), `cx`, `cy`
(defaults w / 2, h / 2), `w`, `h`, in nerfstudio's convention where the top-left pixel's centre is (0.5, 0.5) (the
harness subtracts 0.5); or only `camera_angle_x` (Blender, instant-ngp), from which the focal follows at the scene
image's width, principal point at the image centre, as the Blender loader does. Distortion keys are not used. With
`w` / `h` given and different from the scene's image size, K is rescaled to it.

Matching by `file_path` (harness.app.formats.common "name": `./train/r_0` matches `train/r_0.png`,
`images/IMG_1.JPG` matches `IMG_1.png`). Bad input names the file and the frame (0-based index in `frames`).

Writing: `camera_model` OPENCV without distortion, `w`, `h`, `fl_x`, `fl_y`, `cx`, `cy` at the top level when every
image shares them, else per frame; one frame per registered image, `file_path` = the scene's image name (relative
to the scene folder, where nerfstudio looks for it when the file is put there).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from harness.app.formats.common import Estimate, PoseFile, check_pose_matrix
from harness.core.atomic import atomic_write_json
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, opengl_from_world_from_cam, world_from_cam_from_opengl
from datasets.common import check_positive, read_text

NAME = "nerfstudio"
PIXEL_OFFSET = 0.5  # nerfstudio's rays go through pixel index + 0.5: the top-left pixel's centre is (0.5, 0.5)
INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x")


def load_json(path: Path) -> dict:
    """The file as a JSON object with a non-empty `frames` list; one line otherwise."""
    text = read_text(path, "transforms.json")
    if not text.strip():
        raise HarnessError(f"{path}: empty file")
    try:
        meta = json.loads(text)
    except json.JSONDecodeError as exc:
        raise HarnessError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg}, column {exc.colno})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("frames"), list):
        raise HarnessError(f"{path}: expected a JSON object with a 'frames' list (nerfstudio transforms.json)")
    if not meta["frames"]:
        raise HarnessError(f"{path}: empty file: no frames")
    return meta


def _number(value, where: str, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise HarnessError(f"{where}: {key} must be a number, got {value!r}")
    return float(value)


def _intrinsics(meta: dict, frame: dict, where: str) -> tuple[np.ndarray | None, tuple[float, float] | None,
                                                               float | None]:
    """(K in the harness convention or None, its (w, h) or None, camera_angle_x or None) of one frame."""
    values = {}
    for key in INTRINSIC_KEYS:
        if key in frame or key in meta:
            values[key] = _number(frame[key] if key in frame else meta[key], where, key)
    if values:
        check_positive(where, np.array(list(values.values())), " ".join(values))
    size = (values["w"], values["h"]) if "w" in values and "h" in values else None
    if "fl_x" in values:
        if ("cx" not in values or "cy" not in values) and size is None:
            raise HarnessError(f"{where}: fl_x without cx, cy needs w and h (the principal point defaults to the "
                               f"image centre)")
        cx = (values["cx"] if "cx" in values else size[0] / 2) - PIXEL_OFFSET
        cy = (values["cy"] if "cy" in values else size[1] / 2) - PIXEL_OFFSET
        return intrinsics_matrix(values["fl_x"], values.get("fl_y", values["fl_x"]), cx, cy), size, None
    if "camera_angle_x" in values:
        angle = values["camera_angle_x"]
        if not 0.0 < angle < math.pi:
            raise HarnessError(f"{where}: camera_angle_x {angle:g} is not an angle in (0, pi) radians")
        return None, size, angle
    return None, None, None


def read(path: Path) -> PoseFile:
    """A transforms.json (or a folder holding one) -> PoseFile (rule "name")."""
    path = Path(path)
    if path.is_dir():
        path = path / "transforms.json"
    meta = load_json(path)
    keys, where, poses, Ks, sizes, angles = [], [], [], [], [], []
    for k, frame in enumerate(meta["frames"]):
        at = f"{path}: frame {k}"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise HarnessError(f"{at}: lacks 'file_path' or 'transform_matrix'")
        try:
            c2w = np.array(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            c2w = np.zeros(0)
        if c2w.shape not in ((4, 4), (3, 4)):
            raise HarnessError(f"{at}: transform_matrix is not a 4x4 (or 3x4) matrix of numbers")
        check_pose_matrix(at, c2w, "transform_matrix")
        K, size, angle = _intrinsics(meta, frame, at)
        keys.append(str(frame["file_path"]))
        where.append(at)
        poses.append(world_from_cam_from_opengl(c2w))
        Ks.append(K)
        sizes.append(size)
        angles.append(angle)
    K = fov = None
    size_out = None
    if all(K is not None for K in Ks):
        K = np.stack(Ks)
        size_out = sizes if all(s is not None for s in sizes) else None
    elif all(a is not None for a in angles):
        fov = np.array(angles)
    return PoseFile(path, NAME, keys, "name", where, np.stack(poses), K=K, sizes=size_out, fov_x=fov)


def write(path: Path, estimate: Estimate) -> list[str]:
    """transforms.json of the registered images (module docstring). Returns notes for the user (none)."""
    frames = []
    intrinsics = []
    for i in np.flatnonzero(estimate.registered):
        K = estimate.K[i]
        w, h = estimate.sizes[i]
        intrinsics.append({"w": int(w), "h": int(h), "fl_x": float(K[0, 0]), "fl_y": float(K[1, 1]),
                           "cx": float(K[0, 2] + PIXEL_OFFSET), "cy": float(K[1, 2] + PIXEL_OFFSET)})
        c2w = opengl_from_world_from_cam(estimate.world_from_cam[i])
        frames.append({"file_path": estimate.image_names[i], "transform_matrix": c2w.tolist()})
    meta: dict = {"camera_model": "OPENCV"}
    if all(d == intrinsics[0] for d in intrinsics):
        meta.update(intrinsics[0] if intrinsics else {})
    else:
        for frame, d in zip(frames, intrinsics):
            frame.update(d)
    meta["frames"] = frames
    atomic_write_json(Path(path), meta)
    return []
