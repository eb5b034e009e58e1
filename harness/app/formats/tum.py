"""TUM RGB-D trajectories: one pose per line, `timestamp tx ty tz qx qy qz qw` (evo's `tum` format).

Convention: (tx, ty, tz) is the camera centre and (qx, qy, qz, qw) the camera-to-world rotation, scalar last, so a
line is the harness's world_from_cam directly (OpenCV axes assumed: TUM's own cameras use them; any other rigid
camera-axis convention only changes the rotation metrics, never the centres). Blank lines and `#` comments are
skipped; separators are spaces or tabs.

Matching (harness.app.formats.common "timestamp"): the timestamp column holds image-name stems (`IMG_4026`, or
whole names), matched by name when any timestamp is one; otherwise frame indices, integral numbers 0..N-1 in the
scene's image order (`3`, `3.0`, `3.000000000000000000e+00` as evo writes them). A trajectory with real clock times
cannot be matched to images and is refused, listing the first timestamps.

Writing: the registered images only, timestamp = frame index (so evo's `evo_ape tum` associates two exports of one
scene exactly), 17 significant digits.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from harness.app.formats.common import Estimate, PoseFile, check_quaternion, numbers, text_lines
from harness.core.atomic import atomic_write_bytes
from harness.core.errors import HarnessError
from harness.core.geometry import make_pose, quat_wxyz_from_rotation, rotation_from_quat_wxyz

NAME = "tum"
FIELDS = "timestamp tx ty tz qx qy qz qw"


def read(path: Path) -> PoseFile:
    """A TUM file -> PoseFile (rule "timestamp"); HarnessError naming the file and line for bad input."""
    path = Path(path)
    keys, where, poses = [], [], []
    for lineno, tokens in text_lines(path, "TUM pose"):
        at = f"{path}:{lineno}"
        if len(tokens) != 8:
            raise HarnessError(f"{at}: expected 8 fields ({FIELDS}), got {len(tokens)}")
        values = numbers(tokens[1:], at, FIELDS.partition(" ")[2], 7)  # the timestamp may be an image name
        quat_xyzw = values[3:7]
        check_quaternion(at, quat_xyzw, "quaternion (qx qy qz qw)")
        R = rotation_from_quat_wxyz(np.roll(quat_xyzw, 1))
        keys.append(tokens[0])
        where.append(at)
        poses.append(make_pose(R, values[:3]))
    return PoseFile(path, NAME, keys, "timestamp", where, np.stack(poses))


def write(path: Path, estimate: Estimate) -> list[str]:
    """The registered poses as a TUM file, timestamp = frame index. Returns notes for the user (none)."""
    lines = [f"# {FIELDS}  (harness export: timestamp = frame index, camera-to-world, OpenCV camera axes)"]
    for i in np.flatnonzero(estimate.registered):
        T = estimate.world_from_cam[i]
        qw, qx, qy, qz = quat_wxyz_from_rotation(T[:3, :3])
        lines.append(f"{i} " + " ".join(f"{v:.17g}" for v in (*T[:3, 3], qx, qy, qz, qw)))
    atomic_write_bytes(Path(path), ("\n".join(lines) + "\n").encode())
    return []
