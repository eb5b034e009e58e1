"""Middlebury multi-view stereo scenes (middlebury/<scene>): <name>_par.txt + the PNGs beside it.

`_par.txt`: line 1 is the number of images; each later line is
`imgname k11 k12 k13 k21 k22 k23 k31 k32 k33 r11 ... r33 t1 t2 t3` with P = K [R | t], i.e. R, t are
cam_from_world in OpenCV axes (image origin top-left). K is used as given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from datasets.common import check_finite, check_intrinsics, check_rotation, check_scene, read_text, require_dir
from datasets.imageio import read_image
from harness.core.errors import HarnessError
from harness.core.geometry import project_rotation, world_from_cam_from_cam_from_world
from harness.core.scene import Provenance, Scene


def find_par_file(folder: Path) -> Path:
    pars = sorted(folder.glob("*_par.txt"))
    if not pars:
        raise HarnessError(f"{folder}: no *_par.txt camera file (Middlebury format) found")
    if len(pars) > 1:
        raise HarnessError(f"{folder}: several camera files ({', '.join(p.name for p in pars)}); keep one")
    return pars[0]


def read_par(path: Path) -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """Parse a _par.txt -> [(image name, K (3,3), R (3,3), t (3,))] in file order (R, t cam_from_world)."""
    text = read_text(path, "Middlebury camera file")
    lines = [(n, line.split()) for n, line in enumerate(text.splitlines(), 1)]
    lines = [(n, toks) for n, toks in lines if toks]
    if not lines:
        raise HarnessError(f"{path}: empty camera file")
    n0, head = lines[0]
    if len(head) != 1 or not (head[0].isascii() and head[0].isdigit()) or int(head[0]) < 1:
        raise HarnessError(f"{path}:{n0}: expected the number of images (>= 1), got {' '.join(head)[:60]!r}")
    count = int(head[0])
    cams = []
    for n, toks in lines[1:]:
        where = f"{path}:{n}"
        if len(toks) != 22:
            raise HarnessError(f"{where}: expected an image name and 21 numbers (K, R, t), got {len(toks)} fields")
        try:
            v = np.array([float(t) for t in toks[1:]], dtype=np.float64)
        except ValueError as exc:
            raise HarnessError(f"{where}: expected 21 numbers after the image name ({exc})") from None
        check_finite(where, v, "k11..t3")
        K, R = v[:9].reshape(3, 3), v[9:18].reshape(3, 3)
        check_intrinsics(where, K, "k11..k33")
        check_rotation(where, R, "r11..r33", atol=1e-4)
        cams.append((toks[0], K, project_rotation(R), v[18:21]))
    if len(cams) != count:
        raise HarnessError(f"{path}: header says {count} images but {len(cams)} camera lines follow")
    return cams


def load(path: Path) -> Scene:
    """Load a Middlebury scene: world_from_cam (N, 4, 4) OpenCV camera-to-world, K as given, "calibrated"."""
    folder = require_dir(path, "Middlebury scene folder")
    par = find_par_file(folder)
    cams = read_par(par)
    images = [read_image(folder / name) for name, *_ in cams]
    return check_scene(par, Scene(
        name=folder.name,
        image_names=[name for name, *_ in cams],
        images=images,
        K=np.stack([K for _, K, _, _ in cams]),
        world_from_cam=np.stack([world_from_cam_from_cam_from_world(R, t) for _, _, R, t in cams]),
        provenance=Provenance(
            format="middlebury",
            path=str(folder),
            pose_quality="calibrated",
            notes="gantry calibration; some views are rotated 180 degrees in the image plane (negative latitude)",
            params={"camera_file": par.name},
        ),
    ))
