"""Real-data loaders (datasets/): counts, sizes, intrinsics, the pose convention via epipolar geometry, bad input.

The convention check: SIFT matches (ratio test 0.75) between neighbouring views must lie on the epipolar
lines of the F built from the loaded poses and K (median symmetric distance < 1 px). Misreading a pose
convention (OpenGL vs OpenCV axes, c2w vs w2c) gives several pixels, which the control cases confirm.
Run with `pytest -s` to see the medians.
"""

from __future__ import annotations

import shutil
import sys
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from datasets import blender, llff, matches, middlebury, strecha
from datasets.imageio import list_images, read_image
from harness.app.compat import check_datasets_package
from harness.core.errors import HarnessError
from harness.core.geometry import (
    camera_centres,
    fundamental_from_poses,
    invert_pose,
    make_pose,
    scale_intrinsics,
    symmetric_epipolar_distance,
)
from harness.app.registry import load_scene
from tests.conftest import require_data

FERN = "nerf_llff_data/fern"
LEGO = "nerf_synthetic/lego"
FOUNTAIN = "strecha/fountain-P11"
TEMPLE = "middlebury/templeSparseRing"
UNITY = "rbe549/unityhall"

EPIPOLAR_MAX_MEDIAN_PX = 1.0
# A wrong camera-axis convention must be clearly worse than this (observed: tens of pixels).
CONTROL_MIN_MEDIAN_PX = 3.0


# --------------------------------------------------------------------------------------------------
# helpers


def _sift_features(images: list[np.ndarray], indices) -> dict:
    sift = cv2.SIFT_create()
    out = {}
    for i in sorted(set(indices)):
        gray = cv2.cvtColor(images[i], cv2.COLOR_RGB2GRAY)
        out[i] = sift.detectAndCompute(gray, None)
    return out


def _ratio_matches(fa, fb, ratio: float = 0.75) -> tuple[np.ndarray, np.ndarray]:
    (ka, da), (kb, db) = fa, fb
    if da is None or db is None or len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
    good = [p[0] for p in knn if len(p) == 2 and p[0].distance < ratio * p[1].distance]
    uv_a = np.array([ka[g.queryIdx].pt for g in good], dtype=np.float64).reshape(-1, 2)
    uv_b = np.array([kb[g.trainIdx].pt for g in good], dtype=np.float64).reshape(-1, 2)
    return uv_a, uv_b


def _pair_matches(scene, pairs, min_matches: int = 20) -> dict:
    """{(i, j): (uv_i, uv_j)} SIFT ratio-test matches for the pairs with at least `min_matches`."""
    feats = _sift_features(scene.images, [k for p in pairs for k in p])
    out = {}
    for i, j in pairs:
        uv_i, uv_j = _ratio_matches(feats[i], feats[j])
        if len(uv_i) >= min_matches:
            out[(i, j)] = (uv_i, uv_j)
    return out


def _epipolar_medians(scene, pair_matches: dict, world_from_cam: np.ndarray) -> dict:
    """{(i, j): median symmetric epipolar error [px]} of the matches under F from the given poses and scene.K."""
    out = {}
    for (i, j), (uv_i, uv_j) in pair_matches.items():
        F = fundamental_from_poses(scene.K[i], world_from_cam[i], scene.K[j], world_from_cam[j])
        out[(i, j)] = float(np.median(symmetric_epipolar_distance(F, uv_i, uv_j)))
    return out


def _nearest_pairs(world_from_cam: np.ndarray, indices, min_baseline: float) -> list[tuple[int, int]]:
    """For each index, the camera with the nearest centre at least `min_baseline` away.

    Near-duplicate viewpoints are skipped: with almost no baseline nearly any F fits the matches, so
    such a pair cannot tell a right convention from a wrong one.
    """
    centres = camera_centres(world_from_cam)
    pairs = []
    for i in indices:
        d = np.linalg.norm(centres - centres[i], axis=1)
        d[d < min_baseline] = np.inf
        pairs.append((i, int(np.argmin(d))))
    return pairs


def _check_convention(name, scene, pairs, misread, min_matches=20, min_pairs=3):
    """Assert median epipolar error < 1 px on every pair, and > 3 px (median over pairs) for `misread` poses,
    the loaded cameras read with this format's classic mistake (the control proves the check can fail)."""
    pair_matches = _pair_matches(scene, pairs, min_matches)
    medians = _epipolar_medians(scene, pair_matches, scene.world_from_cam)
    print(f"\n{name} median symmetric epipolar error [px] (pair: median, matches): "
          + ", ".join(f"{i}-{j}: {m:.3f} ({len(pair_matches[(i, j)][0])})" for (i, j), m in medians.items()))
    assert len(medians) >= min_pairs, f"{name}: only {len(medians)} pairs with >= {min_matches} SIFT matches"
    for pair, median in medians.items():
        assert median < EPIPOLAR_MAX_MEDIAN_PX, f"{name} pair {pair}: median epipolar error {median:.3f} px"
    control = _epipolar_medians(scene, pair_matches, misread)
    control_median = float(np.median(list(control.values())))
    print(f"{name} control (convention misread): " + ", ".join(f"{m:.1f}" for m in control.values())
          + f" px, median {control_median:.1f} px")
    assert control_median > CONTROL_MIN_MEDIAN_PX
    return medians


def _link_tree(src: Path, dst: Path, skip: tuple[str, ...] = ()) -> Path:
    """Mirror src into dst with symlinked files (cheap broken copies; the shared data stays read-only)."""
    dst.mkdir(parents=True, exist_ok=True)
    for p in src.iterdir():
        if p.name in skip:
            continue
        if p.is_dir():
            _link_tree(p, dst / p.name, ())
        else:
            (dst / p.name).symlink_to(p)
    return dst


# --------------------------------------------------------------------------------------------------
# image reading (no data needed)


def test_read_image_handles_gray_rgba_16bit(tmp_path):
    gray = (np.arange(12 * 10) % 256).astype(np.uint8).reshape(12, 10)
    cv2.imwrite(str(tmp_path / "gray.png"), gray)
    out = read_image(tmp_path / "gray.png")
    assert out.shape == (12, 10, 3) and out.dtype == np.uint8
    assert np.array_equal(out[..., 0], gray) and np.array_equal(out[..., 2], gray)

    bgra = np.zeros((4, 5, 4), np.uint8)
    bgra[..., 0], bgra[..., 1], bgra[..., 2], bgra[..., 3] = 10, 20, 30, 128
    cv2.imwrite(str(tmp_path / "rgba.png"), bgra)
    out = read_image(tmp_path / "rgba.png")
    assert out.shape == (4, 5, 3)
    assert out[0, 0].tolist() == [30, 20, 10]  # RGB order, alpha dropped

    bgr16 = np.zeros((3, 3, 3), np.uint16)
    bgr16[..., 2] = 65535  # red channel full
    bgr16[..., 0] = 257 * 100
    cv2.imwrite(str(tmp_path / "deep.png"), bgr16)
    out = read_image(tmp_path / "deep.png")
    assert out.dtype == np.uint8 and out[0, 0].tolist() == [255, 0, 100]


def test_read_image_errors_name_the_file(tmp_path):
    (tmp_path / "empty.png").write_bytes(b"")
    (tmp_path / "junk.png").write_bytes(b"not a png at all")
    for name, reason in [("missing.png", "file not found"), ("empty.png", "empty file"), ("junk.png", "corrupt")]:
        with pytest.raises(HarnessError) as err:
            read_image(tmp_path / name)
        msg = str(err.value)
        assert name in msg and "cannot read image" in msg and reason in msg and "\n" not in msg


def test_list_images_sorted_case_insensitive(tmp_path):
    for n in ["b.PNG", "a.jpg", "c.JPEG", "notes.txt", "d.png.camera"]:
        (tmp_path / n).write_bytes(b"x")
    (tmp_path / "sub.png").mkdir()
    assert [p.name for p in list_images(tmp_path)] == ["a.jpg", "b.PNG", "c.JPEG"]
    with pytest.raises(HarnessError, match="nowhere"):
        list_images(tmp_path / "nowhere")


# --------------------------------------------------------------------------------------------------
# the `datasets` name clash


def test_check_datasets_package_accepts_ours():
    check_datasets_package()


def test_check_datasets_package_detects_shadowing(monkeypatch, tmp_path):
    fake = types.ModuleType("datasets")
    fake.__file__ = str(tmp_path / "site-packages" / "datasets" / "__init__.py")
    monkeypatch.setitem(sys.modules, "datasets", fake)
    with pytest.raises(HarnessError) as err:
        check_datasets_package()
    msg = str(err.value)
    assert "shadows pose-harness's datasets/" in msg and "site-packages" in msg and "uninstall" in msg


# --------------------------------------------------------------------------------------------------
# real scenes: counts, sizes, K, and the pose convention


@pytest.mark.real_data
def test_llff_fern():
    path = require_data(FERN)
    scene = llff.load(path)
    assert scene.n_images == 20 and scene.world_from_cam.shape == (20, 4, 4)
    assert all(im.shape == (378, 504, 3) and im.dtype == np.uint8 for im in scene.images)
    assert scene.image_names[0] == "image000.png" and scene.image_names[-1] == "image019.png"
    np.testing.assert_allclose(scene.K[:, 0, 0], 3260.5 / 8, atol=0.1)  # hwf focal / 8 ~ 407.6
    np.testing.assert_allclose(scene.K[:, 1, 1], scene.K[:, 0, 0])
    np.testing.assert_allclose(scene.K[:, :2, 2], np.tile([251.5, 188.5], (20, 1)))  # image centre, pixel-centre convention
    assert scene.bounds.shape == (20, 2) and np.all(scene.bounds[:, 0] < scene.bounds[:, 1])
    assert scene.provenance.pose_quality == "estimated"
    poses, _ = llff.read_poses_bounds(path / "poses_bounds.npy")
    as_if_opencv_columns = make_pose(poses[:, :, :3], poses[:, :, 3])  # LLFF columns taken as (x, y, z)
    _check_convention("fern", scene, [(0, 1), (5, 6), (10, 11), (15, 16)], as_if_opencv_columns)

    sub = llff.load(path, n_views=5)
    assert sub.image_names == ["image000.png", "image005.png", "image010.png", "image014.png", "image019.png"]
    np.testing.assert_allclose(sub.world_from_cam[1], scene.world_from_cam[5])
    np.testing.assert_allclose(sub.bounds[4], scene.bounds[19])


@pytest.mark.real_data
def test_blender_lego():
    path = require_data(LEGO)
    scene = blender.load(path)
    assert scene.n_images == 100 and scene.splits == {"train": list(range(100))}
    assert all(im.shape == (200, 200, 3) for im in scene.images)
    np.testing.assert_allclose(scene.K[:, 0, 0], 277.777, atol=0.05)
    np.testing.assert_allclose(scene.K[0, :2, 2], [99.5, 99.5])
    assert scene.provenance.pose_quality == "exact"
    # Composited on white: the corner (empty background) is white; on black it is black.
    assert scene.images[0][0, 0].tolist() == [255, 255, 255]
    # Cameras lie on a sphere of radius ~4.03 around the object.
    np.testing.assert_allclose(np.linalg.norm(camera_centres(scene.world_from_cam), axis=1), 4.031, atol=0.01)
    opengl_kept = scene.world_from_cam @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenGL axes not converted
    _check_convention("lego", scene, _nearest_pairs(scene.world_from_cam, [0, 25, 50, 75], min_baseline=0.2),
                      opengl_kept)

    black = blender.load(path, split="val", n_views=4, white_background=False)
    assert black.n_images == 4 and black.image_names == ["val/r_0.png", "val/r_33.png", "val/r_66.png", "val/r_99.png"]
    assert black.images[0][0, 0].tolist() == [0, 0, 0]

    everything = blender.load(path, split="all", n_views=3)
    assert everything.n_images == 9
    assert everything.splits == {"train": [0, 1, 2], "val": [3, 4, 5], "test": [6, 7, 8]}
    assert everything.image_names[6] == "test/r_0.png" and everything.image_names[8] == "test/r_199.png"


@pytest.mark.real_data
def test_blender_all_splits_counts():
    scene = blender.load(require_data(LEGO), split="all")
    assert {k: len(v) for k, v in scene.splits.items()} == {"train": 100, "val": 100, "test": 200}
    assert scene.n_images == 400 and scene.world_from_cam.shape == (400, 4, 4)


@pytest.mark.real_data
def test_strecha_fountain():
    path = require_data(FOUNTAIN)
    scene = strecha.load(path)
    assert scene.n_images == 11 and all(im.shape == (512, 768, 3) for im in scene.images)
    K_file = np.loadtxt(path / "K_images_4.txt")
    np.testing.assert_allclose(scene.K, np.repeat(K_file[None], 11, axis=0), atol=1e-9)
    # The file agrees with scaling the full-res .camera K (pixel-centre convention).
    K_full = np.loadtxt(path / "K_fullres.txt")
    np.testing.assert_allclose(scale_intrinsics(K_full, 0.25), K_file, atol=1e-3)
    assert scene.provenance.pose_quality == "calibrated"
    # Metric cameras: the first .camera's centre, verbatim.
    np.testing.assert_allclose(scene.world_from_cam[0, :3, 3], [-7.28137, -7.57667, 0.204446])
    # R, C read as world-to-camera (P = K [R | C]): cam_from_world = [R | C], the inverse of the right pose.
    _check_convention("fountain-P11", scene, [(0, 1), (4, 5), (9, 10)], invert_pose(scene.world_from_cam))


@pytest.mark.real_data
def test_strecha_downsamples_full_res_folder_in_memory(tmp_path):
    """Only images/ present: loaded and downsampled by `factor`, K scaled from the .camera to that size."""
    src = require_data(FOUNTAIN)
    dst = tmp_path / "fountain"
    _link_tree(src, dst, skip=("images_4", "K_images_4.txt"))
    (dst / "images").mkdir()
    for p in sorted((src / "images_4").iterdir())[:11]:
        (dst / "images" / p.name).symlink_to(p)
    scene = strecha.load(dst, factor=2)  # 768x512 "full" images -> 384x256
    assert scene.images[0].shape == (256, 384, 3)
    K_full = np.loadtxt(src / "K_fullres.txt")
    np.testing.assert_allclose(scene.K[0], scale_intrinsics(K_full, 384 / 3072), atol=1e-9)


@pytest.mark.real_data
def test_middlebury_temple():
    path = require_data(TEMPLE)
    scene = middlebury.load(path)
    assert scene.n_images == 16 and scene.image_names[0] == "templeSR0001.png"
    assert all(im.shape == (480, 640, 3) for im in scene.images)
    np.testing.assert_allclose(scene.K[0], [[1520.4, 0, 302.32], [0, 1525.9, 246.87], [0, 0, 1]])
    assert scene.provenance.pose_quality == "calibrated"
    # Adjacent views in file order; some (views across a 180-degree-rotated pair) have almost no true matches.
    # R, t read as camera-to-world: the inverse of the right pose.
    _check_convention("templeSparseRing", scene, [(i, i + 1) for i in range(7)], invert_pose(scene.world_from_cam),
                      min_matches=50, min_pairs=3)


@pytest.mark.real_data
def test_matches_unityhall():
    path = require_data(UNITY)
    scene = matches.load(path)
    assert scene.n_images == 5 and scene.world_from_cam is None and scene.provenance.pose_quality == "none"
    assert all(im.shape == (600, 800, 3) for im in scene.images)
    np.testing.assert_allclose(scene.K[0], [[531.122155322710, 0, 407.192550839899],
                                            [0, 531.541737503901, 313.308715048366], [0, 0, 1]])
    counts = {pair: len(m.uv_i) for pair, m in scene.matches.items()}
    # The folder README's pair counts (1-based there).
    assert counts == {(0, 1): 672, (0, 2): 308, (0, 3): 352, (0, 4): 206, (1, 2): 533,
                      (1, 3): 585, (1, 4): 301, (2, 3): 1183, (2, 4): 656, (3, 4): 597}
    cv2.setRNGSeed(0)
    medians = {}
    for (i, j), m in scene.matches.items():
        assert np.all((m.uv_i >= 0) & (m.uv_i < [800, 600])) and np.all((m.uv_j >= 0) & (m.uv_j < [800, 600]))
        F, mask = cv2.findFundamentalMat(m.uv_i, m.uv_j, cv2.FM_RANSAC, 1.0, 0.999, 10000)
        inliers = mask.ravel().astype(bool)
        medians[(i, j)] = (float(np.median(symmetric_epipolar_distance(F, m.uv_i[inliers], m.uv_j[inliers]))),
                           float(inliers.mean()))
        # Sanity only: a consistent set of given matches exists (README: RANSAC keeps 31-85% per pair).
        assert inliers.mean() > 0.25
        assert medians[(i, j)][0] < EPIPOLAR_MAX_MEDIAN_PX
    print("\nunityhall given matches vs RANSAC F (pair: median inlier error px, inlier ratio): "
          + ", ".join(f"{i}-{j}: {e:.3f} ({r:.0%})" for (i, j), (e, r) in medians.items()))


@pytest.mark.real_data
def test_registry_names_and_format_prefix():
    path = require_data(TEMPLE)
    scene = load_scene("templeSparseRing")
    assert scene.name == "templeSparseRing" and scene.n_images == 16
    scene = load_scene(f"middlebury:{path}")
    assert scene.n_images == 16 and scene.provenance.format == "middlebury"


# --------------------------------------------------------------------------------------------------
# bad input: one-line errors that name the file and the problem


def _message(exc_info) -> str:
    msg = str(exc_info.value)
    assert "\n" not in msg
    return msg


def test_missing_folder_errors(tmp_path):
    for loader in (llff.load, blender.load, strecha.load, middlebury.load, matches.load):
        with pytest.raises(HarnessError) as err:
            loader(tmp_path / "nowhere")
        assert "nowhere" in _message(err) and "not found" in _message(err)


@pytest.mark.real_data
def test_llff_missing_pose_file(tmp_path):
    dst = _link_tree(require_data(FERN), tmp_path / "fern", skip=("poses_bounds.npy",))
    with pytest.raises(HarnessError) as err:
        llff.load(dst)
    assert "poses_bounds.npy" in _message(err) and "not found" in _message(err)


@pytest.mark.real_data
def test_llff_wrong_row_count(tmp_path):
    src = require_data(FERN)
    dst = _link_tree(src, tmp_path / "fern", skip=("poses_bounds.npy",))
    np.save(dst / "poses_bounds.npy", np.load(src / "poses_bounds.npy")[:19])
    with pytest.raises(HarnessError) as err:
        llff.load(dst)
    msg = _message(err)
    assert "poses_bounds.npy" in msg and "19 poses" in msg and "20 images" in msg


@pytest.mark.real_data
def test_llff_missing_factor_names_present_folders():
    with pytest.raises(HarnessError) as err:
        llff.load(require_data(FERN), factor=4)
    msg = _message(err)
    assert "images_4" in msg and "found: images_8" in msg


@pytest.mark.real_data
def test_llff_corrupt_png(tmp_path):
    dst = _link_tree(require_data(FERN), tmp_path / "fern")
    bad = dst / "images_8" / "image007.png"
    data = bad.read_bytes()
    bad.unlink()
    bad.write_bytes(data[: len(data) // 3])  # truncated PNG
    with pytest.raises(HarnessError) as err:
        llff.load(dst)
    msg = _message(err)
    assert "image007.png" in msg and "cannot read image" in msg


@pytest.mark.real_data
def test_blender_missing_transforms_and_bad_split(tmp_path):
    dst = _link_tree(require_data(LEGO), tmp_path / "lego", skip=("transforms_val.json",))
    with pytest.raises(HarnessError) as err:
        blender.load(dst, split="val")
    assert "transforms_val.json" in _message(err) and "not found" in _message(err)
    with pytest.raises(HarnessError, match="split 'tain' unknown"):
        blender.load(dst, split="tain")


@pytest.mark.real_data
def test_strecha_missing_camera(tmp_path):
    src = require_data(FOUNTAIN)
    dst = _link_tree(src, tmp_path / "fountain")
    (dst / "gt_dense_cameras" / "0005.jpg.camera").unlink()
    with pytest.raises(HarnessError) as err:
        strecha.load(dst)
    msg = _message(err)
    assert "gt_dense_cameras" in msg and "10 .camera files but 11 images" in msg
    shutil.rmtree(dst / "gt_dense_cameras")
    with pytest.raises(HarnessError, match="gt_dense_cameras: Strecha camera folder not found"):
        strecha.load(dst)


@pytest.mark.real_data
def test_middlebury_count_mismatch_and_missing_par(tmp_path):
    src = require_data(TEMPLE)
    dst = _link_tree(src, tmp_path / "temple", skip=("templeSR_par.txt",))
    with pytest.raises(HarnessError, match="no \\*_par.txt"):
        middlebury.load(dst)
    lines = (src / "templeSR_par.txt").read_text().splitlines()
    (dst / "templeSR_par.txt").write_text("\n".join(lines[:-1]) + "\n")
    with pytest.raises(HarnessError) as err:
        middlebury.load(dst)
    msg = _message(err)
    assert "templeSR_par.txt" in msg and "16 images" in msg and "15 camera lines" in msg


@pytest.mark.real_data
def test_matches_malformed_line_names_file_and_line(tmp_path):
    src = require_data(UNITY)
    dst = _link_tree(src, tmp_path / "unity", skip=("matching2.txt",))
    lines = (src / "matching2.txt").read_text().splitlines()
    assert lines[0].startswith("nFeatures")
    lines[16] = " ".join(lines[16].split()[:-1])  # line 17 loses its last number
    (dst / "matching2.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(HarnessError) as err:
        matches.load(dst)
    msg = _message(err)
    assert "matching2.txt:17: expected" in msg and "got" in msg

    lines[16] = lines[16] + " abc"
    (dst / "matching2.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(HarnessError, match="matching2.txt:17: expected numbers .* got 'abc'"):
        matches.load(dst)


@pytest.mark.real_data
def test_matches_crlf_without_header_reads_the_same(tmp_path):
    src = require_data(UNITY)
    dst = _link_tree(src, tmp_path / "unity", skip=tuple(f"matching{i}.txt" for i in range(1, 5)))
    for i in range(1, 5):
        lines = (src / f"matching{i}.txt").read_text().splitlines()[1:]  # drop the nFeatures header
        (dst / f"matching{i}.txt").write_bytes(("\r\n".join(lines) + "\r\n").encode())
    a, b = matches.load(src), matches.load(dst)
    assert a.matches.keys() == b.matches.keys()
    for pair in a.matches:
        np.testing.assert_array_equal(a.matches[pair].uv_i, b.matches[pair].uv_i)
        np.testing.assert_array_equal(a.matches[pair].uv_j, b.matches[pair].uv_j)
        np.testing.assert_array_equal(a.matches[pair].colors, b.matches[pair].colors)


@pytest.mark.real_data
def test_loaders_write_nothing(tmp_path):
    """Loading leaves the scene folder unchanged (no caches or converted files written beside the data)."""
    cases = [(llff.load, FERN), (strecha.load, FOUNTAIN), (middlebury.load, TEMPLE), (matches.load, UNITY)]
    for k, (loader, rel) in enumerate(cases):
        copy = _link_tree(require_data(rel), tmp_path / str(k))
        before = sorted(str(p.relative_to(copy)) for p in copy.rglob("*"))
        loader(copy)
        assert sorted(str(p.relative_to(copy)) for p in copy.rglob("*")) == before


def test_evenly_spaced_and_option_coercion(tmp_path):
    from datasets.common import evenly_spaced, option_bool, option_int

    assert evenly_spaced(10, 0) == list(range(10)) and evenly_spaced(3, 5) == [0, 1, 2]
    assert evenly_spaced(100, 4) == [0, 33, 66, 99]
    assert option_int("8", "factor", tmp_path) == 8 and option_bool("false", "w", tmp_path) is False
    with pytest.raises(HarnessError, match="option factor must be an integer, got 'x'"):
        option_int("x", "factor", tmp_path)
    with pytest.raises(HarnessError, match="option w must be true or false"):
        option_bool("maybe", "w", tmp_path)


@pytest.mark.real_data
def test_blender_options_from_cli_strings():
    scene = blender.load(require_data(LEGO), split="test", n_views="2", white_background="false")
    assert scene.image_names == ["test/r_0.png", "test/r_199.png"] and scene.images[0][0, 0].tolist() == [0, 0, 0]


@pytest.mark.real_data
def test_strecha_inconsistent_k_file_is_ignored(tmp_path):
    src = require_data(FOUNTAIN)
    dst = _link_tree(src, tmp_path / "fountain", skip=("K_images_4.txt",))
    K_wrong = np.loadtxt(src / "K_images_4.txt")
    K_wrong[0, 2] += 3.0
    np.savetxt(dst / "K_images_4.txt", K_wrong)
    scene = strecha.load(dst)
    np.testing.assert_allclose(scene.K[0], scale_intrinsics(np.loadtxt(src / "K_fullres.txt"), 0.25), atol=1e-9)
    assert "K_images_4.txt disagrees" in scene.provenance.notes


# --------------------------------------------------------------------------------------------------
# Course data as it comes (datasets/matches.py): calibration.txt forms, matching-file line ends, image names

_COURSE_K = np.array([[20.0, 0.0, 7.5], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])
_COURSE_MATCHING1 = "nFeatures: 2\n3 10 20 30 1.5 2.5 2 3.5 4.5 3 5 6\n2 1 2 3 7 8 3 9 10\n"
_COURSE_MATCHING2 = "1 5 5 5 4 4\n2 0 0 0 14.5 11 3 0 0\n"


def _course_scene(folder: Path, calibration: str = "20 0 7.5\n0 20 5.5\n0 0 1\n", names=("1.png", "2.png", "3.png"),
                  matching=(_COURSE_MATCHING1, _COURSE_MATCHING2), newline: str = "\n") -> Path:
    """Three 16x12 images, calibration.txt and matching1/2.txt, written as given (bytes, `newline` line ends)."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for name in names:
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (12, 16, 3), dtype=np.uint8))
    (folder / "calibration.txt").write_bytes(calibration.replace("\n", newline).encode())
    for k, text in enumerate(matching, 1):
        (folder / f"matching{k}.txt").write_bytes(text.replace("\n", newline).encode())
    return folder


def _same_matches(a, b) -> None:
    assert sorted(a.matches) == sorted(b.matches) == [(0, 1), (0, 2), (1, 2)]
    for pair, m in a.matches.items():
        np.testing.assert_array_equal(b.matches[pair].uv_i, m.uv_i)
        np.testing.assert_array_equal(b.matches[pair].uv_j, m.uv_j)
        np.testing.assert_array_equal(b.matches[pair].colors, m.colors)


@pytest.mark.parametrize("variant, text", [
    ("plain 3x3", "20 0 7.5\n0 20 5.5\n0 0 1\n"),
    ("plain with commas", "20, 0, 7.5\n0, 20, 5.5\n0, 0, 1\n"),
    ("one row of nine", "20 0 7.5 0 20 5.5 0 0 1\n"),
    ("MATLAB one line", "K = [20 0 7.5; 0 20 5.5; 0 0 1];\n"),
    ("MATLAB one line, commas", "K=[20, 0, 7.5; 0, 20, 5.5; 0, 0, 1]\n"),
    ("MATLAB several lines", "K = [20, 0, 7.5;\n     0, 20, 5.5;\n     0, 0, 1];\n"),
    ("MATLAB rows by line ends", "K = [ 20 0 7.5\n 0 20 5.5\n 0 0 1 ]\n"),
    ("nested brackets", "[[20, 0, 7.5], [0, 20, 5.5], [0, 0, 1]]\n"),
    ("plain, comments and trailing image list",
     "% intrinsics\n20 0 7.5  # fx 0 cx\n0 20 5.5\n0 0 1\n1.png\n2.png\n3.png\n"),
    ("MATLAB, comments and trailing image list", "% course data\nK = [20 0 7.5; 0 20 5.5; 0 0 1]; % pixels\n"
                                                 "images: 1.png 2.png 3.png\n"),
    ("labelled plain rows", "K: 20 0 7.5\n0 20 5.5\n0 0 1\n"),
    ("CRLF and blank lines", "\r\n20 0 7.5\r\n\r\n0 20 5.5\r\n0 0 1\r\n"),
])
def test_course_calibration_variants_parse(tmp_path, variant, text):
    scene = matches.load(_course_scene(tmp_path / "scene", calibration=text))
    np.testing.assert_array_equal(scene.K[0], _COURSE_K)


@pytest.mark.parametrize("text, fragment", [
    ("20 0 7.5\n0 20 x\n0 0 1\n", ":2: calibration file: expected a number, got 'x'"),
    ("20 0\n0 20 5.5\n0 0 1\n", ":1: calibration file: expected 3 numbers in row 1 of K, got 2"),
    ("K = [20 0 7.5; 0 20 5.5; 0 0 1\n", ":1: calibration file: '[' is never closed by ']'"),
    ("K = [20 0 7.5; 0 20 5.5 7; 0 0 1]\n", ":1: calibration file: expected 3 numbers in row 2 of K, got 4"),
    ("20 0 7.5\n0 20 5.5\n", ":2: calibration file: expected the 3x3 K"),
    ("% nothing\n", "calibration file: expected the 3x3 K"),
    ("20 0 7.5\n0 20 inf\n0 0 1\n", ":2: calibration file: expected a finite number, got 'inf'"),
])
def test_course_calibration_unreadable_names_file_and_line(tmp_path, text, fragment):
    folder = _course_scene(tmp_path / "scene", calibration=text)
    with pytest.raises(HarnessError) as err:
        matches.load(folder)
    message = _message(err)
    assert message.startswith(str(folder / "calibration.txt")) and fragment in message and "\n" not in message


@pytest.mark.parametrize("variant, transform", [
    ("CRLF", lambda t: t.replace("\n", "\r\n")),
    ("CR only", lambda t: t.replace("\n", "\r")),
    ("blank lines", lambda t: "\n\n" + t.replace("\n", "\n\n")),
    ("trailing spaces and tabs", lambda t: t.replace("\n", "  \t\n")),
    ("lines of spaces", lambda t: t.replace("\n", "\n   \n")),
    ("no final line end", lambda t: t.rstrip("\n")),
    ("no header", lambda t: t.split("\n", 1)[1] if t.startswith("nFeatures") else t),
])
def test_course_matching_file_variants_read_the_same(tmp_path, variant, transform):
    plain = matches.load(_course_scene(tmp_path / "plain"))
    varied = matches.load(_course_scene(tmp_path / "varied", matching=tuple(
        transform(t) for t in (_COURSE_MATCHING1, _COURSE_MATCHING2))))
    _same_matches(plain, varied)


@pytest.mark.parametrize("names", [("1.jpg", "2.jpg", "3.jpg"), ("0001.png", "0002.png", "0003.png"),
                                   ("001.JPG", "002.JPG", "003.JPG")])
def test_course_image_names_numbered_either_way(tmp_path, names):
    plain = matches.load(_course_scene(tmp_path / "plain"))
    scene = matches.load(_course_scene(tmp_path / "named", names=names))
    assert scene.image_names == list(names) and scene.n_images == 3
    _same_matches(plain, scene)


def test_course_images_numbered_twice_or_with_gaps_are_refused(tmp_path):
    with pytest.raises(HarnessError, match="two images numbered 1"):
        matches.load(_course_scene(tmp_path / "twice", names=("1.png", "0001.jpg", "2.png", "3.png")))
    with pytest.raises(HarnessError, match="missing 2"):
        matches.load(_course_scene(tmp_path / "gap", names=("1.png", "3.png", "4.png")))
