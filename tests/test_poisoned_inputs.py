"""Numbers checked at the door (issue 16): every loader refuses non-finite or impossible values.

Each test builds a small valid scene folder in tmp_path (synthesised files in the real formats), checks that it
loads, poisons one value and checks that the loader raises ONE HarnessError line naming the file and, where the
file has them, the row or line. The CLI test checks that such a scene is refused before anything is written.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets import blender, llff, matches, middlebury, strecha, synthetic
from datasets.common import check_scene
from harness.core.errors import HarnessError
from harness.core.scene import Provenance, Scene


def refused(load, path, *fragments: str) -> str:
    """Assert load(path) raises one HarnessError line that contains every fragment; return the message."""
    with pytest.raises(HarnessError) as info:
        load(path)
    message = str(info.value)
    assert "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


def write_png(path: Path, w: int, h: int, seed: int, channels: int = 3) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 256, (h, w, channels), dtype=np.uint8)
    assert cv2.imwrite(str(path), pixels)


def rotation_z(degrees: float) -> np.ndarray:
    a = math.radians(degrees)
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


def not_a_rotation() -> np.ndarray:
    return rotation_z(10.0) * 1.1  # det 1.331, R^T R = 1.21 I


# --------------------------------------------------------------------------------------------------
# LLFF: poses_bounds.npy rows [R (3x3) | C | hwf] flattened row-major (3x5), then near, far


LLFF_FULL_HW = (120, 160)  # hwf size; images_8 holds 16x12 images, a uniform 1/10 rescale
POSE = {"R": (slice(0, 3), slice(0, 3)), "C": (slice(0, 3), 3), "H": (0, 4), "W": (1, 4), "focal": (2, 4)}


def llff_rows(n: int) -> np.ndarray:
    rows = []
    for i in range(n):
        pose = np.zeros((3, 5))
        pose[:, :3] = rotation_z(5.0 * i)
        pose[:, 3] = (0.1 * i, 0.0, 0.0)
        pose[:, 4] = (*LLFF_FULL_HW, 150.0)
        rows.append(np.concatenate([pose.ravel(), [1.0, 10.0]]))
    return np.array(rows).reshape(n, 17)


def llff_scene(tmp_path: Path, n: int = 3, rows: np.ndarray | None = None) -> Path:
    folder = tmp_path / "llff_scene"
    folder.mkdir(parents=True)
    for i in range(n):
        write_png(folder / "images_8" / f"image{i:03d}.png", 16, 12, seed=i)
    np.save(folder / "poses_bounds.npy", llff_rows(n) if rows is None else rows)
    return folder


def poison_llff(folder: Path, row: int, key: str, value) -> None:
    arr = np.load(folder / "poses_bounds.npy")
    if key in ("near", "far"):
        arr[row, 15 if key == "near" else 16] = value
    else:
        pose = arr[row, :15].reshape(3, 5)
        pose[POSE[key]] = value
        arr[row, :15] = pose.ravel()
    np.save(folder / "poses_bounds.npy", arr)


def test_llff_valid_scene_loads(tmp_path):
    scene = llff.load(llff_scene(tmp_path))
    assert scene.n_images == 3 and np.allclose(scene.K[:, 0, 0], 15.0)


@pytest.mark.parametrize("key, value, fragments", [
    ("R", np.nan, ("pose rotation", "has nan")),
    ("R", np.inf, ("pose rotation", "has inf")),
    ("C", np.nan, ("camera centre", "has nan")),
    ("focal", np.nan, ("hwf", "has nan")),
    ("focal", -150.0, ("hwf", "must be positive", "-150")),
    ("H", 0.0, ("hwf", "must be positive, got 0 at index 0")),
    ("W", 0.0, ("hwf", "must be positive, got 0 at index 1")),
    ("near", np.nan, ("bounds", "has nan")),
    ("near", -1.0, ("bounds", "must be positive", "-1")),
    ("far", 0.0, ("bounds", "must be positive, got 0")),
    ("near", 20.0, ("near bound 20 is not below far bound 10",)),
    ("R", not_a_rotation(), ("not a rotation matrix", "det 1.331", "|R^T R - I| 0.21")),
    ("R", np.diag([1.0, 1.0, -1.0]), ("not a rotation matrix", "det -1")),
])
def test_llff_poisoned_row_is_refused_naming_file_and_row(tmp_path, key, value, fragments):
    folder = llff_scene(tmp_path)
    poison_llff(folder, 1, key, value)
    refused(llff.load, folder, f"{folder / 'poses_bounds.npy'}: row 1", *fragments)


def test_llff_counts_the_other_bad_rows(tmp_path):
    folder = llff_scene(tmp_path)
    poison_llff(folder, 0, "C", np.nan)
    poison_llff(folder, 2, "C", np.nan)
    refused(llff.load, folder, "row 0 (and 1 more rows)")


def test_llff_one_image_loads_zero_images_refused(tmp_path):
    # The per-method minimum (Method.min_images) is the runner's check; a loader only refuses an empty scene.
    assert llff.load(llff_scene(tmp_path / "one", n=1)).n_images == 1
    empty = llff_scene(tmp_path / "zero", n=0, rows=np.zeros((0, 17)))
    (empty / "images_8").mkdir()
    refused(llff.load, empty, "poses_bounds.npy", "shape (0, 17)")


# --------------------------------------------------------------------------------------------------
# Blender: transforms_<split>.json (camera_angle_x, frames with file_path and an OpenGL transform_matrix)


def blender_scene(tmp_path: Path, n: int = 2) -> Path:
    folder = tmp_path / "blender_scene"
    frames = []
    for i in range(n):
        write_png(folder / "train" / f"r_{i}.png", 8, 8, seed=i, channels=4)
        c2w = np.eye(4)
        c2w[:3, :3] = rotation_z(20.0 * i)
        c2w[:3, 3] = (0.0, 0.0, 4.0)
        frames.append({"file_path": f"./train/r_{i}", "transform_matrix": c2w.tolist()})
    (folder / "transforms_train.json").write_text(json.dumps({"camera_angle_x": 0.69, "frames": frames}))
    return folder


def poison_blender(folder: Path, change) -> None:
    path = folder / "transforms_train.json"
    meta = json.loads(path.read_text())
    change(meta)
    path.write_text(json.dumps(meta))  # writes NaN / Infinity literals, which Python's json reads back


def set_matrix(frame: int, rows, cols, value):
    def change(meta):
        m = np.array(meta["frames"][frame]["transform_matrix"])
        m[rows, cols] = value
        meta["frames"][frame]["transform_matrix"] = m.tolist()
    return change


def test_blender_valid_scene_loads(tmp_path):
    assert blender.load(blender_scene(tmp_path)).n_images == 2


@pytest.mark.parametrize("change, fragments", [
    (set_matrix(1, 0, 3, float("nan")), ("frame 1", "transform_matrix has nan at index [0, 3]")),
    (set_matrix(1, 2, 2, float("inf")), ("frame 1", "transform_matrix has inf")),
    (set_matrix(1, slice(0, 3), slice(0, 3), not_a_rotation()), ("frame 1", "not a rotation matrix", "det 1.331")),
    (set_matrix(1, 3, 0, 0.5), ("frame 1", "last row must be 0 0 0 1")),
    (lambda meta: meta.update(camera_angle_x=float("nan")), ("camera_angle_x nan",)),
    (lambda meta: meta.update(camera_angle_x=0.0), ("camera_angle_x 0.0 is not an angle",)),
    (lambda meta: meta.update(camera_angle_x=-0.5), ("camera_angle_x -0.5 is not an angle",)),
    (lambda meta: meta.update(camera_angle_x=math.pi), ("is not an angle in (0, pi)",)),
    (lambda meta: meta.update(camera_angle_x="wide"), ("camera_angle_x is not a number",)),
])
def test_blender_poisoned_transforms_are_refused_naming_the_file(tmp_path, change, fragments):
    folder = blender_scene(tmp_path)
    poison_blender(folder, change)
    refused(blender.load, folder, str(folder / "transforms_train.json"), *fragments)


# --------------------------------------------------------------------------------------------------
# Strecha: gt_dense_cameras/<stem>.png.camera (K; distortion; R camera-to-world; C; width height)

STRECHA_K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])  # for the 64x48 full-size images


def camera_text(K=STRECHA_K, R=None, centre=(0.0, 0.0, -5.0), size=(64, 48)) -> str:
    R = np.eye(3) if R is None else R
    rows = [*(" ".join(f"{v:g}" for v in row) for row in K), "0 0 0",
            *(" ".join(f"{v:g}" for v in row) for row in R), " ".join(f"{v:g}" for v in centre),
            " ".join(f"{v:g}" for v in size)]
    return "\n".join(rows) + "\n"


def strecha_scene(tmp_path: Path, n: int = 2) -> Path:
    folder = tmp_path / "strecha_scene"
    (folder / "gt_dense_cameras").mkdir(parents=True)
    for i in range(n):
        write_png(folder / "images_4" / f"{i:04d}.png", 16, 12, seed=i)
        (folder / "gt_dense_cameras" / f"{i:04d}.png.camera").write_text(camera_text(R=rotation_z(10.0 * i)))
    return folder


def test_strecha_valid_scene_loads(tmp_path):
    scene = strecha.load(strecha_scene(tmp_path))
    assert scene.n_images == 2 and np.isclose(scene.K[0, 0, 0], 15.0)


@pytest.mark.parametrize("text, fragments", [
    (camera_text().replace("60 0 31.5", "nan 0 31.5", 1), (":1: Strecha camera file: expected a finite number, got 'nan'",)),
    (camera_text(centre=(0.0, float("inf"), 1.0)), (":8:", "got 'inf'")),
    (camera_text(K=np.zeros((3, 3))), (": lines 1-3: K is not a camera matrix (last row must be 0 0 1",)),
    (camera_text(K=[[0.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]]),
     (": lines 1-3: K is not a camera matrix (focal lengths fx 0, fy 60 must be positive",)),
    (camera_text(R=not_a_rotation()), (": lines 5-7: R is not a rotation matrix (det 1.331",)),
    (camera_text(size=(0, 48)), (": line 9: width height must be positive, got 0",)),
])
def test_strecha_poisoned_camera_is_refused_naming_file_and_line(tmp_path, text, fragments):
    folder = strecha_scene(tmp_path)
    camera = folder / "gt_dense_cameras" / "0001.png.camera"
    camera.write_text(text)
    refused(strecha.load, folder, str(camera), *fragments)


def test_strecha_singular_k_file_is_refused(tmp_path):
    folder = strecha_scene(tmp_path)
    k_file = folder / "K_images_4.txt"
    k_file.write_text("0 0 0\n0 0 0\n0 0 0\n")
    refused(strecha.load, folder, f"{k_file}: K is not a camera matrix")


# --------------------------------------------------------------------------------------------------
# Middlebury: <name>_par.txt: count, then `imgname k11..k33 r11..r33 t1 t2 t3` (cam_from_world)

MIDDLEBURY_K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])


def par_line(name: str, K=MIDDLEBURY_K, R=None, t=(0.0, 0.0, 5.0)) -> str:
    R = np.eye(3) if R is None else R
    return " ".join([name, *(f"{v:.17g}" for v in (*np.ravel(K), *np.ravel(R), *t))])


def middlebury_scene(tmp_path: Path, n: int = 2, line_for_second=None) -> Path:
    folder = tmp_path / "middlebury_scene"
    folder.mkdir(parents=True)
    lines = [str(n)]
    for i in range(n):
        name = f"view{i}.png"
        write_png(folder / name, 16, 12, seed=i)
        lines.append(line_for_second if (i == 1 and line_for_second) else par_line(name, R=rotation_z(15.0 * i)))
    (folder / "scene_par.txt").write_text("\n".join(lines) + "\n")
    return folder


def test_middlebury_valid_scene_loads_with_one_image_and_a_bom(tmp_path):
    assert middlebury.load(middlebury_scene(tmp_path / "two")).n_images == 2
    one = middlebury_scene(tmp_path / "one", n=1)
    par = one / "scene_par.txt"
    par.write_bytes(b"\xef\xbb\xbf" + par.read_bytes())  # a byte-order mark, as Windows editors write
    assert middlebury.load(one).n_images == 1


@pytest.mark.parametrize("line, fragments", [
    (par_line("view1.png").replace("20 0 7.5", "nan 0 7.5", 1), ("k11..t3 has nan at index 0",)),
    (par_line("view1.png", t=(0.0, float("inf"), 5.0)), ("k11..t3 has inf at index 19",)),
    (par_line("view1.png", K=np.zeros((3, 3))), ("k11..k33 is not a camera matrix",)),
    (par_line("view1.png", R=not_a_rotation()), ("r11..r33 is not a rotation matrix (det 1.331",)),
])
def test_middlebury_poisoned_line_is_refused_naming_file_and_line(tmp_path, line, fragments):
    folder = middlebury_scene(tmp_path, line_for_second=line)
    refused(middlebury.load, folder, f"{folder / 'scene_par.txt'}:3: ", *fragments)


def test_middlebury_zero_images_refused(tmp_path):
    folder = tmp_path / "empty"
    folder.mkdir()
    (folder / "scene_par.txt").write_text("0\n")
    refused(middlebury.load, folder, f"{folder / 'scene_par.txt'}:1: expected the number of images (>= 1), got '0'")


# --------------------------------------------------------------------------------------------------
# Course data: 1.png..N.png, calibration.txt, matching<I>.txt (`n r g b u v j u v ...`)

CALIBRATION = "20 0 7.5\n0 20 5.5\n0 0 1\n"
MATCHING1 = "nFeatures: 2\n3 10 20 30 1.5 2.5 2 3.5 4.5 3 5 6\n2 1 2 3 7 8 3 9 10\n"
MATCHING2 = "1 5 5 5 4 4\n2 0 0 0 14.5 11 3 0 0\n"


def matches_scene(tmp_path: Path) -> Path:
    folder = tmp_path / "course_scene"
    for i in (1, 2, 3):
        write_png(folder / f"{i}.png", 16, 12, seed=i)
    (folder / "calibration.txt").write_text(CALIBRATION)
    (folder / "matching1.txt").write_text(MATCHING1)
    (folder / "matching2.txt").write_text(MATCHING2)
    return folder


def test_matches_valid_scene_loads(tmp_path):
    scene = matches.load(matches_scene(tmp_path))
    assert sorted(scene.matches) == [(0, 1), (0, 2), (1, 2)]
    assert len(scene.matches[(0, 2)].uv_i) == 2


def test_matches_bom_at_the_start_is_accepted(tmp_path):
    plain = matches.load(matches_scene(tmp_path / "plain"))
    folder = matches_scene(tmp_path / "bom")
    for name in ("matching1.txt", "calibration.txt"):
        (folder / name).write_bytes(b"\xef\xbb\xbf" + (folder / name).read_bytes())
    with_bom = matches.load(folder)
    assert sorted(with_bom.matches) == sorted(plain.matches)
    for pair, m in plain.matches.items():
        assert np.array_equal(with_bom.matches[pair].uv_i, m.uv_i)
    assert np.array_equal(with_bom.K, plain.K)


@pytest.mark.parametrize("name, text, fragments", [
    ("calibration.txt", CALIBRATION.replace("0 20", "0 nan"), (":2: calibration file: expected a finite number, got 'nan'",)),
    ("calibration.txt", "0 0 0\n0 0 0\n0 0 0\n", (": K is not a camera matrix",)),
    ("calibration.txt", "-20 0 7.5\n0 20 5.5\n0 0 1\n", (": K is not a camera matrix (focal lengths fx -20, fy 20",)),
    ("matching1.txt", MATCHING1.replace("7 8 3 9 10", "7 8 3 nan 10"), (":3: ", "has nan at index 7")),
    ("matching1.txt", MATCHING1.replace("1.5 2.5", "inf 2.5"), (":2: ", "has inf at index 4")),
    ("matching1.txt", MATCHING1.replace("7 8 3", "7 80 3"), (":3: feature (7, 80) lies outside image 1 (16x12)",)),
    ("matching2.txt", MATCHING2.replace("14.5 11 3", "14.5 11.6 3"), (":2: feature (14.5, 11.6) lies outside image 2",)),
    ("matching1.txt", MATCHING1.replace("7 8 3", "7 8\u200b 3"), (":3: ", "got '8\\u200b'")),
    ("matching1.txt", "\ufeff" + MATCHING1.replace("2 1 2 3", "\x07 1 2 3"), (":3: ", "got '\\x07'")),
])
def test_matches_poisoned_file_is_refused_naming_file_and_line(tmp_path, name, text, fragments):
    folder = matches_scene(tmp_path)
    (folder / name).write_text(text, encoding="utf-8")
    message = refused(matches.load, folder, str(folder / name), *fragments)
    assert message.isprintable(), repr(message)


# --------------------------------------------------------------------------------------------------
# Synthetic scenes and the scene-level check


def test_synthetic_non_finite_options_refused():
    for key in ("pose_noise", "focal", "fov"):
        with pytest.raises(HarnessError, match=f"option {key}=nan must be a finite number"):
            synthetic.load("forward", n_views=2, width=16, height=12, cache=False, **{key: "nan"})


def test_synthetic_poisoned_cache_is_regenerated(tmp_path, monkeypatch):
    monkeypatch.setenv("HARNESS_CACHE", str(tmp_path))
    small = dict(n_views=2, width=16, height=12, n_points=10, supersample=1)
    fresh = synthetic.load("forward", **small)
    cache_file = Path(fresh.provenance.path)
    with np.load(cache_file) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["world_from_cam"][1, 0, 3] = np.nan
    np.savez(cache_file, **arrays)
    again = synthetic.load("forward", **small)
    assert np.array_equal(again.world_from_cam, fresh.world_from_cam)
    with np.load(cache_file) as f:  # and the regenerated arrays replaced the poisoned file
        assert np.isfinite(f["world_from_cam"]).all()


def tiny_scene(images, K) -> Scene:
    return Scene(name="tiny", image_names=[f"im{i}.png" for i in range(len(images))], images=images,
                 K=np.asarray(K, dtype=np.float64).reshape(len(images), 3, 3), world_from_cam=None,
                 provenance=Provenance(format="test", path="", pose_quality="none"))


def test_check_scene_refuses_empty_scenes_images_and_bad_k(tmp_path):
    K = MIDDLEBURY_K
    assert check_scene(tmp_path, tiny_scene([np.zeros((12, 16, 3), np.uint8)], [K])).n_images == 1
    with pytest.raises(HarnessError, match=": no images$"):
        check_scene(tmp_path, tiny_scene([], np.zeros((0, 3, 3))))
    with pytest.raises(HarnessError, match=r"image im0.png has shape \(0, 16, 3\)"):
        check_scene(tmp_path, tiny_scene([np.zeros((0, 16, 3), np.uint8)], [K]))
    with pytest.raises(HarnessError, match="image im0.png: K is not a camera matrix .focal lengths fx 0, fy 0"):
        check_scene(tmp_path, tiny_scene([np.zeros((12, 16, 3), np.uint8)], [np.diag([0.0, 0.0, 1.0])]))


# --------------------------------------------------------------------------------------------------
# CLI: a poisoned scene is refused before any method runs, and nothing is written


def test_cli_refuses_poisoned_llff_scene_and_writes_nothing(tmp_path):
    folder = llff_scene(tmp_path)
    poison_llff(folder, 2, "C", np.nan)
    out = tmp_path / "out"
    harness = Path(sys.executable).parent / "harness"
    env = {**os.environ, "HARNESS_CACHE": str(tmp_path / "cache")}
    proc = subprocess.run([str(harness), "run", "--method", "sfm", "--dataset", f"llff:{folder}", "--out", str(out)],
                          capture_output=True, text=True, timeout=300, env=env)
    stderr_lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert len(stderr_lines) == 1, proc.stderr
    assert "poses_bounds.npy: row 2: camera centre" in stderr_lines[0] and "has nan" in stderr_lines[0]
    assert not out.exists() or not any(out.iterdir()), sorted(out.rglob("*"))
