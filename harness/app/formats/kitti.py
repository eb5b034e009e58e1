"""KITTI odometry poses: one pose per line, the first 3 rows of a 4x4 matrix, 12 numbers row-major (evo's `kitti`).

Convention: each matrix is camera-to-world (the pose of camera k in the frame of camera 0 in KITTI's ground truth),
OpenCV camera axes, so it is the harness's world_from_cam directly. Blank lines and `#` comments are skipped.

Matching (harness.app.formats.common "order"): line k is image k of the scene; a file with fewer lines leaves the
last images unregistered, one with more lines than images is refused. Writing refuses a run with unregistered
images (KITTI cannot mark a gap; export tum, colmap or nerfstudio instead), 17 significant digits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.app.formats.common import Estimate, PoseFile, check_pose_matrix, numbers, text_lines
from harness.core.atomic import atomic_write_bytes
from harness.core.geometry import make_pose

NAME = "kitti"


def read(path: Path) -> PoseFile:
    """A KITTI file -> PoseFile (rule "order"); HarnessError naming the file and line for bad input."""
    path = Path(path)
    keys, where, poses = [], [], []
    for k, (lineno, tokens) in enumerate(text_lines(path, "KITTI pose")):
        at = f"{path}:{lineno}"
        M = numbers(tokens, at, "a 3x4 camera-to-world matrix, row-major", 12).reshape(3, 4)
        check_pose_matrix(at, M, "pose")
        keys.append(f"pose {k}")
        where.append(at)
        poses.append(make_pose(M[:, :3], M[:, 3]))
    return PoseFile(path, NAME, keys, "order", where, np.stack(poses))


def write(path: Path, estimate: Estimate) -> list[str]:
    """Every image's pose, in scene order. Returns notes for the user (none)."""
    estimate.require_all_registered(NAME)
    lines = [" ".join(f"{v:.17g}" for v in T[:3].reshape(-1)) for T in estimate.world_from_cam]
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())
    return []
