"""Pose-file formats (harness.app.formats): conventions, matching rules, writers, detection, and every bad input.

Conventions are checked against the other tools' own code where it is installed: evo's TUM and KITTI readers,
pycolmap's model reader; nerfstudio's and LLFF's against the harness's loaders' converters. Each bad input must be
refused with ONE HarnessError line naming the file and, where the file has lines, the line.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from harness.app import formats
from harness.app.formats import colmap, common, harness_npz, kitti, llff, nerfstudio, tum
from harness.core.errors import HarnessError
from harness.core.geometry import (intrinsics_matrix, invert_pose, make_pose, quat_wxyz_from_rotation, so3_exp,
                                   world_from_cam_from_llff, world_from_cam_from_opengl)

N = 6
W, H = 96, 72
NAMES = [f"view_{i:03d}.png" for i in range(N)]
SIZES = [(W, H)] * N
SCENE_K = np.repeat(intrinsics_matrix(80.0, 80.0, (W - 1) / 2, (H - 1) / 2)[None], N, 0)


def random_poses(n: int = N, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return make_pose(so3_exp(rng.normal(size=(n, 3))), rng.normal(size=(n, 3)) * 3)


def estimate(registered=None, with_points: bool = True, seed: int = 0) -> formats.Estimate:
    """A run-like estimate: random poses, a K 2% off the scene's, points with tracks in the registered images."""
    rng = np.random.default_rng(seed + 1)
    poses = random_poses(seed=seed)
    reg = np.ones(N, bool) if registered is None else np.asarray(registered, bool)
    K = SCENE_K.copy()
    K[:, 0, 0] *= 1.02
    K[:, 1, 1] *= 1.02
    points = tracks = colors = None
    if with_points:
        points = rng.normal(size=(10, 3))
        colors = rng.integers(0, 256, (10, 3)).astype(np.uint8)
        tracks = np.array([(p, i, rng.uniform(0, W - 1), rng.uniform(0, H - 1))
                           for p in range(10) for i in range(N) if (p + i) % 2 == 0], dtype=np.float64)
    return formats.Estimate(list(NAMES), poses, reg, K, list(SIZES), points, colors, tracks)


def refused(fn, *fragments: str) -> str:
    """fn() must raise one HarnessError line containing every fragment."""
    with pytest.raises(HarnessError) as info:
        fn()
    message = str(info.value)
    assert "\n" not in message, message
    for fragment in fragments:
        assert fragment in message, f"{fragment!r} not in {message!r}"
    return message


def match(pose_file, names=NAMES):
    return formats.match(pose_file, list(names), SIZES[: len(names)], SCENE_K[: len(names)], "test-scene")


# --------------------------------------------------------------------------------------------------
# Round trips through each writer and reader


@pytest.mark.parametrize("fmt", ["tum", "kitti", "colmap", "colmap-binary", "nerfstudio", "llff"])
def test_write_then_read_gives_the_same_poses(tmp_path, fmt):
    est = estimate()
    binary = fmt == "colmap-binary"
    fmt = fmt.removesuffix("-binary")
    target = tmp_path / {"colmap": "model", "nerfstudio": "transforms.json", "llff": "poses_bounds.npy"}.get(
        fmt, "poses.txt")
    formats.write(fmt, target, est, binary=binary)
    assert formats.detect(target) == fmt
    matched = match(formats.read(target, fmt))
    assert matched.registered.all()
    np.testing.assert_allclose(matched.world_from_cam, est.world_from_cam, atol=1e-12)
    if fmt in ("colmap", "nerfstudio", "llff"):  # intrinsics: the K written comes back
        np.testing.assert_allclose(matched.K, est.K, atol=1e-9)
        assert matched.stats["focal_err_rel_mean"] == pytest.approx(0.02, abs=1e-12)
    if fmt == "colmap":  # points, colours and tracks survive
        np.testing.assert_allclose(matched.points, est.points, atol=1e-12)
        np.testing.assert_array_equal(matched.point_colors, est.point_colors)
        order = np.lexsort((matched.tracks[:, 1], matched.tracks[:, 0]))
        np.testing.assert_allclose(matched.tracks[order], est.tracks[np.lexsort((est.tracks[:, 1], est.tracks[:, 0]))],
                                   atol=1e-9)


def test_unregistered_images_are_left_out_and_stay_unregistered(tmp_path):
    reg = np.array([1, 1, 0, 1, 0, 1], bool)
    est = estimate(reg)
    for fmt, target in [("tum", tmp_path / "t.txt"), ("colmap", tmp_path / "m"),
                        ("nerfstudio", tmp_path / "transforms.json")]:
        formats.write(fmt, target, est)
        matched = match(formats.read(target, fmt))
        np.testing.assert_array_equal(matched.registered, reg)
        np.testing.assert_allclose(matched.world_from_cam[reg], est.world_from_cam[reg], atol=1e-12)
        assert np.isnan(matched.world_from_cam[~reg]).all()
    for fmt in ("kitti", "llff"):  # one pose per image in a fixed order: a gap cannot be written
        refused(lambda: formats.write(fmt, tmp_path / f"x.{fmt}", est), f"{fmt} has no way to mark an unregistered",
                "2 of 6", "view_002.png")


def test_colmap_model_is_read_by_pycolmap_with_the_same_cameras(tmp_path):
    pycolmap = pytest.importorskip("pycolmap")
    est = estimate()
    for binary in (False, True):
        folder = tmp_path / ("bin" if binary else "txt")
        formats.write("colmap", folder, est, binary=binary)
        rec = pycolmap.Reconstruction(str(folder))
        assert rec.num_reg_images() == N and rec.num_points3D() == 10
        for image in rec.images.values():
            i = NAMES.index(image.name)
            cam_from_world = np.asarray(image.cam_from_world().matrix())
            np.testing.assert_allclose(cam_from_world, invert_pose(est.world_from_cam[i])[:3], atol=1e-12)
            camera = rec.cameras[image.camera_id]
            np.testing.assert_allclose(camera.calibration_matrix(), est.K[i] + [[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]],
                                       atol=1e-12)  # COLMAP's pixel centre is at +0.5
        assert rec.compute_mean_track_length() == pytest.approx(len(est.tracks) / 10)


def test_tum_and_kitti_files_are_read_by_evo_as_written(tmp_path):
    from evo.tools import file_interface

    est = estimate()
    formats.write("tum", tmp_path / "t.txt", est)
    traj = file_interface.read_tum_trajectory_file(str(tmp_path / "t.txt"))
    np.testing.assert_allclose(traj.timestamps, np.arange(N))
    np.testing.assert_allclose(np.stack(traj.poses_se3), est.world_from_cam, atol=1e-12)
    formats.write("kitti", tmp_path / "k.txt", est)
    path = file_interface.read_kitti_poses_file(str(tmp_path / "k.txt"))
    np.testing.assert_allclose(np.stack(path.poses_se3), est.world_from_cam, atol=1e-12)


def test_conventions_match_the_loaders_converters(tmp_path):
    """nerfstudio's transform_matrix is Blender's OpenGL c2w; LLFF rows are the loader's [c1, c0, -c2]."""
    c2w_gl = random_poses(2, seed=3)
    meta = {"fl_x": 80.0, "cx": 48.0, "cy": 36.0, "w": W, "h": H,
            "frames": [{"file_path": f"./{n}", "transform_matrix": T.tolist()} for n, T in zip(NAMES, c2w_gl)]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    got = formats.read(tmp_path / "transforms.json")
    np.testing.assert_allclose(got.world_from_cam, world_from_cam_from_opengl(c2w_gl), atol=1e-12)
    np.testing.assert_allclose(got.K[0], intrinsics_matrix(80.0, 80.0, 47.5, 35.5))  # top-left pixel centre 0.5

    rows = np.zeros((N, 17))
    poses_3x5 = np.concatenate([random_poses(seed=4)[:, :3, :4], np.tile([[H], [W], [90.0]], (N, 1, 1))], axis=2)
    rows[:, :15] = poses_3x5.reshape(N, 15)
    rows[:, 15:] = [1.0, 10.0]
    np.save(tmp_path / "poses_bounds.npy", rows)
    got = formats.read(tmp_path / "poses_bounds.npy")
    np.testing.assert_allclose(got.world_from_cam, world_from_cam_from_llff(poses_3x5), atol=1e-12)
    assert got.match == "sorted"


def test_colmap_any_camera_model_gives_its_focal_and_principal_point(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    models = [("SIMPLE_RADIAL", "100 48 36 0.01"), ("OPENCV", "100 110 48 36 0.1 0.01 0 0"),
              ("RAD_TAN_THIN_PRISM_FISHEYE", "100 110 48 36" + " 0" * 12), ("EUCM", "100 110 48 36 0.5 1")]
    (folder / "cameras.txt").write_text("".join(f"{k + 1} {m} {W} {H} {p}\n" for k, (m, p) in enumerate(models)))
    q = quat_wxyz_from_rotation(np.eye(3))
    (folder / "images.txt").write_text("".join(f"{k + 1} {' '.join(map(str, q))} {k} 0 0 {k + 1} {NAMES[k]}\n\n"
                                               for k in range(len(models))))
    got = formats.read(folder)
    assert got.stats["camera_models"] == sorted(m for m, _ in models)
    np.testing.assert_allclose(got.K[0], intrinsics_matrix(100, 100, 47.5, 35.5))
    np.testing.assert_allclose(got.K[1:, 1, 1], 110)
    assert got.points is None  # no points3D file: poses only
    (folder / "cameras.txt").write_text(f"1 EQUIRECTANGULAR {W} {H} {W} {H}\n" + "".join(
        f"{k + 1} SIMPLE_PINHOLE {W} {H} 100 48 36\n" for k in range(1, 4)))
    got = formats.read(folder)
    assert got.K is None and "not all have a focal length" in got.notes[0]


def test_colmap_intrinsics_of_full_resolution_images_are_rescaled_to_the_scene(tmp_path):
    folder = tmp_path / "m"
    folder.mkdir()
    (folder / "cameras.txt").write_text(f"1 PINHOLE {4 * W} {4 * H} 400 400 {2 * W} {2 * H}\n")
    (folder / "images.txt").write_text(f"1 1 0 0 0 0 0 0 1 images/view_000.JPG\n\n")
    matched = match(formats.read(folder))
    assert matched.registered[0] and matched.registered.sum() == 1  # matched by stem across folder and extension
    np.testing.assert_allclose(matched.K[0], intrinsics_matrix(100, 100, (W - 1) / 2, (H - 1) / 2))


def test_colmap_sub_models_largest_by_default_and_model_n(tmp_path):
    sparse = tmp_path / "sparse"
    for label, n in (("0", 2), ("1", 4)):
        formats.write("colmap", sparse / label, estimate([k < n for k in range(N)], with_points=False))
    assert formats.detect(tmp_path) == "colmap"
    got = formats.read(tmp_path)
    assert got.stats["colmap_model"] == "1" and got.stats["colmap_models"] == {"0": 2, "1": 4}
    assert len(got.keys) == 4 and "took COLMAP sub-model 1 (4 images; the largest" in got.notes[0]
    got = formats.read(sparse, model=0)
    assert got.stats["colmap_model"] == "0" and len(got.keys) == 2 and "asked with model=N" in got.notes[0]
    refused(lambda: formats.read(sparse, model=7), "model=7", "has sub-models 0, 1")
    refused(lambda: formats.read(sparse / "0", model=0), "single COLMAP model")


def test_model_option_applies_to_colmap_only(tmp_path):
    formats.write("tum", tmp_path / "t.txt", estimate())
    refused(lambda: formats.read(tmp_path / "t.txt", model=0), "model=0", "only COLMAP files have sub-models")


def test_harness_npz_reads_the_registered_images(tmp_path):
    est = estimate([1, 0, 1, 1, 1, 1])
    np.savez(tmp_path / "run.npz", world_from_cam=np.where(est.registered[:, None, None], est.world_from_cam, np.nan),
             registered=est.registered, K=est.K, image_names=np.array(NAMES), points=est.points,
             point_colors=est.point_colors, tracks=est.tracks)
    (tmp_path / "run.json").write_text(json.dumps({"method": "m", "dataset": "d", "poses": "run.npz"}))
    assert formats.detect(tmp_path / "run.json") == "harness" and formats.detect(tmp_path / "run.npz") == "harness"
    matched = match(formats.read(tmp_path / "run.json"))
    np.testing.assert_array_equal(matched.registered, est.registered)
    keep = est.tracks[:, 1] != 1  # tracks in the unregistered image have no entry
    np.testing.assert_allclose(matched.tracks, est.tracks[keep])


# --------------------------------------------------------------------------------------------------
# Matching rules


def _tum(path: Path, stamps: list[str], seed: int = 0) -> Path:
    poses = random_poses(len(stamps), seed)
    lines = []
    for s, T in zip(stamps, poses):
        qw, qx, qy, qz = quat_wxyz_from_rotation(T[:3, :3])
        lines.append(f"{s} " + " ".join(repr(float(v)) for v in (*T[:3, 3], qx, qy, qz, qw)))
    path.write_text("# a comment\n\n" + "\n".join(lines) + "\n")
    return path


def test_tum_timestamps_as_frame_indices_or_name_stems(tmp_path):
    matched = match(formats.read(_tum(tmp_path / "a.txt", ["4.000000000000000000e+00", "0", "2.0"])))
    assert matched.stats["match_rule"] == "timestamp=index"
    np.testing.assert_array_equal(np.flatnonzero(matched.registered), [0, 2, 4])
    matched = match(formats.read(_tum(tmp_path / "b.txt", ["view_005", "view_001.png"])))
    assert matched.stats["match_rule"] == "timestamp=name"
    np.testing.assert_array_equal(np.flatnonzero(matched.registered), [1, 5])


def test_kitti_lines_in_order_fewer_leave_the_rest_unregistered(tmp_path):
    est = estimate()
    (tmp_path / "k.txt").write_text("".join(" ".join(repr(float(v)) for v in T[:3].reshape(-1)) + "\n"
                                            for T in est.world_from_cam[:4]))
    matched = match(formats.read(tmp_path / "k.txt"))
    np.testing.assert_array_equal(matched.registered, [1, 1, 1, 1, 0, 0])
    refused(lambda: match(formats.read(tmp_path / "k.txt"), NAMES[:3]), "k.txt: 1 of 4 lines",
            "match no image of scene test-scene (3 images)", "'pose 3' (line 4)")


def test_llff_rows_by_image_folder_names_or_sorted_scene_order(tmp_path):
    est = estimate()
    formats.write("llff", tmp_path / "poses_bounds.npy", est)
    shuffled = [NAMES[k] for k in (3, 1, 0, 5, 4, 2)]  # the scene's order need not be sorted
    matched = match(formats.read(tmp_path / "poses_bounds.npy"), shuffled)
    for k, name in enumerate(shuffled):
        np.testing.assert_allclose(matched.world_from_cam[k], est.world_from_cam[NAMES.index(name)], atol=1e-12)
    refused(lambda: match(formats.read(tmp_path / "poses_bounds.npy"), NAMES[:5]), "6 rows", "5 images",
            "sorted-name order")
    images = tmp_path / "images"
    images.mkdir()
    import cv2

    for name in NAMES[1:]:  # an image folder beside the file names the rows ... and must hold one per row
        cv2.imwrite(str(images / name), np.zeros((4, 4, 3), np.uint8))
    refused(lambda: formats.read(tmp_path / "poses_bounds.npy"), "6 rows but 5 images")
    cv2.imwrite(str(images / "view_000.JPG"), np.zeros((4, 4, 3), np.uint8))
    pose_file = formats.read(tmp_path / "poses_bounds.npy")
    assert pose_file.match == "name" and pose_file.keys[0] == "view_000.JPG"
    assert match(pose_file).registered.all()


def test_llff_bounds_from_points_or_assumed(tmp_path):
    est = estimate(with_points=False)
    est.world_from_cam = make_pose(np.tile(np.eye(3), (N, 1, 1)), np.c_[np.arange(N) * 0.1, np.zeros((N, 2))])
    est.points = np.c_[np.zeros((2, 2)), [2.0, 10.0]]  # in front of every camera, at depths 2 and 10
    notes = formats.write("llff", tmp_path / "a.npy", est)
    assert "0.1 / 99.9 percentiles of the depths of the run's 2 points" in notes[0]
    np.testing.assert_allclose(np.load(tmp_path / "a.npy")[:, 15:], [[2.008, 9.992]] * N)
    est.tracks = np.array([[0, 0, 1.0, 1.0]])  # image 0 tracks too few points: all points are used for it
    assert "all points for 6 images with fewer than 2 tracked" in formats.write("llff", tmp_path / "b.npy", est)[0]
    est.points = None
    notes = formats.write("llff", tmp_path / "c.npy", est)
    assert "llff bounds assumed (the run has no 3D points): near 0.170783" in notes[0]
    bounds = np.load(tmp_path / "c.npy")[:, 15:]
    np.testing.assert_allclose(bounds[:, 1], 100 * bounds[:, 0])


def test_name_levels_path_stem_and_basename():
    names = ["train/r_0.png", "train/r_1.png", "test/r_0.png"]
    pose_file = common.PoseFile(Path("f.json"), "nerfstudio", ["./train/r_1", "test/r_0.png", "images/train/r_0.JPG"],
                                "name", ["f.json: frame 0", "f.json: frame 1", "f.json: frame 2"], random_poses(3))
    with pytest.raises(HarnessError, match="1 of 3 names match no image"):
        # r_0 alone is ambiguous (train/ and test/): images/train/r_0.JPG has no unique level
        formats.match(pose_file, names, [(W, H)] * 3, SCENE_K[:3], "s")
    pose_file.keys[2] = "train/r_0.JPG"
    matched = formats.match(pose_file, names, [(W, H)] * 3, SCENE_K[:3], "s")
    assert matched.registered.all()
    np.testing.assert_allclose(matched.world_from_cam[[1, 2, 0]], pose_file.world_from_cam)


# --------------------------------------------------------------------------------------------------
# Detection


def test_detect_names_what_it_tried(tmp_path):
    (tmp_path / "five.txt").write_text("1 2 3 4 5\n")
    refused(lambda: formats.detect(tmp_path / "five.txt"), "five.txt: cannot tell the format", "tried tum",
            "kitti", "colmap", "llff", "nerfstudio", "5 numbers on its first data line", "--format")
    (tmp_path / "words.txt").write_text("hello world\n")
    refused(lambda: formats.detect(tmp_path / "words.txt"), "no data line of numbers")
    (tmp_path / "other.json").write_text('{"a": 1}')
    refused(lambda: formats.detect(tmp_path / "other.json"), "tried nerfstudio", "harness")
    empty_dir = tmp_path / "nothing"
    empty_dir.mkdir()
    refused(lambda: formats.detect(empty_dir), "cannot tell the format of this folder", "tried colmap",
            "llff: no poses_bounds.npy", "nerfstudio: no transforms.json")
    refused(lambda: formats.detect(tmp_path / "missing.txt"), "missing.txt: no such file or folder")


def test_detect_refuses_an_ambiguous_folder(tmp_path):
    formats.write("colmap", tmp_path, estimate(with_points=False))
    formats.write("nerfstudio", tmp_path / "transforms.json", estimate())
    refused(lambda: formats.detect(tmp_path), "several formats (colmap, nerfstudio)", "--format")
    assert formats.read(tmp_path, "nerfstudio").format == "nerfstudio"


# --------------------------------------------------------------------------------------------------
# Bad input: one line naming the file (and line)

TUM_OK = "0 0 0 0 0 0 0 1"
KITTI_OK = "1 0 0 0 0 1 0 0 0 0 1 0"


def _colmap_model(folder: Path, images: str, cameras: str = f"1 PINHOLE {W} {H} 80 80 48 36\n") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.txt").write_text(cameras)
    (folder / "images.txt").write_text(images)
    return folder


BAD_TEXT = [
    # (format, file text, fragments of the message)
    ("tum", f"{TUM_OK}\n1 0 0 0 0 0\n", ["p.txt:2", "expected 8 fields", "got 6"]),
    ("tum", f"{TUM_OK}\n1 0 0 zero 0 0 0 1\n", ["p.txt:2", "expected a number, got 'zero'"]),
    ("tum", f"{TUM_OK}\n1 0 0 0 0 0 0 0.5\n", ["p.txt:2", "not a rotation", "norm is 0.5"]),
    ("tum", f"{TUM_OK}\n1 0 nan 0 0 0 0 1\n", ["p.txt:2", "has nan"]),
    ("tum", f"{TUM_OK}\n1 0 0 inf 0 0 0 1\n", ["p.txt:2", "has inf"]),
    ("tum", "", ["p.txt: empty file"]),
    ("tum", "# only a comment\n\n", ["p.txt: empty file"]),
    ("kitti", f"{KITTI_OK}\n1 0 0 0 0 1 0 0 0 0 1\n", ["p.txt:2", "expected 12 numbers", "got 11"]),
    ("kitti", f"{KITTI_OK}\n2 0 0 0 0 1 0 0 0 0 1 0\n", ["p.txt:2", "not a rotation matrix", "det 2",
                                                         "max |R^T R - I| 3"]),
    ("kitti", f"{KITTI_OK}\n1 0 0 0 0 1 0 0 0 0 1 -inf\n", ["p.txt:2", "has -inf"]),
    ("kitti", "\n", ["p.txt: empty file"]),
]


@pytest.mark.parametrize("fmt, text, fragments", BAD_TEXT)
def test_bad_text_files_are_refused_naming_file_and_line(tmp_path, fmt, text, fragments):
    (tmp_path / "p.txt").write_text(text)
    refused(lambda: formats.read(tmp_path / "p.txt", fmt), *fragments)


def test_duplicate_images_are_refused(tmp_path):
    (tmp_path / "p.txt").write_text(f"{TUM_OK}\n3 0 0 0 0 0 0 1\n0 1 0 0 0 0 0 1\n")
    refused(lambda: match(formats.read(tmp_path / "p.txt")), "p.txt:3: duplicate image '0' (also at line 1)")
    (tmp_path / "q.txt").write_text(f"3 {TUM_OK[2:]}\n3.0 {TUM_OK[2:]}\n")
    refused(lambda: match(formats.read(tmp_path / "q.txt")), "q.txt:2: duplicate image", "'3.0' and '3' (line 1)",
            "both match 'view_003.png'")
    model = _colmap_model(tmp_path / "m", f"1 1 0 0 0 0 0 0 1 {NAMES[0]}\n\n2 1 0 0 0 1 0 0 1 {NAMES[0]}\n\n")
    refused(lambda: match(formats.read(model)), "images.txt:3: duplicate image 'view_000.png' (also at images.txt:1)")
    meta = {"fl_x": 80, "w": W, "h": H, "frames": [{"file_path": n, "transform_matrix": np.eye(4).tolist()}
                                                   for n in ("a/view_001.png", "b/view_001.png")]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    refused(lambda: match(formats.read(tmp_path / "transforms.json")), "transforms.json: frame 1: duplicate image",
            "both match 'view_001.png'")


def test_names_that_match_no_image_list_five_and_the_count(tmp_path):
    frames = [{"file_path": f"other_{k}.png", "transform_matrix": np.eye(4).tolist()} for k in range(7)]
    frames.append({"file_path": NAMES[0], "transform_matrix": np.eye(4).tolist()})
    (tmp_path / "transforms.json").write_text(json.dumps({"camera_angle_x": 1.0, "frames": frames}))
    message = refused(lambda: match(formats.read(tmp_path / "transforms.json")),
                      "transforms.json: 7 of 8 names match no image of scene test-scene (6 images)",
                      "'other_0.png' (frame 0)", "'other_4.png' (frame 4)", "... 7 in all")
    assert "other_5" not in message
    (tmp_path / "p.txt").write_text(f"1305031102.175304 {TUM_OK[2:]}\n")
    refused(lambda: match(formats.read(tmp_path / "p.txt")), "1 of 1 timestamps",
            "neither image-name stems nor frame indices", "'1305031102.175304' (line 1)")


def test_bad_colmap_models_are_refused(tmp_path):
    ok_image = f"1 1 0 0 0 0 0 0 1 {NAMES[0]}\n\n"
    model = _colmap_model(tmp_path / "a", ok_image)
    (model / "cameras.txt").unlink()
    refused(lambda: formats.read(model), "a: COLMAP model lacks cameras.txt / cameras.bin", "found: images.txt")
    model = _colmap_model(tmp_path / "b", ok_image + f"2 1 0 0 0 1 0 1 {NAMES[1]}\n\n")
    refused(lambda: formats.read(model), "images.txt:3", "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME",
            "got 9 fields")
    model = _colmap_model(tmp_path / "b2", ok_image + f"2 1 0 0 0 1 0 x 1 {NAMES[1]}\n\n")
    refused(lambda: formats.read(model), "images.txt:3", "expected a number, got 'x'")
    model = _colmap_model(tmp_path / "c", ok_image + f"2 0.5 0 0 0 1 0 0 1 {NAMES[1]}\n\n")
    refused(lambda: formats.read(model), "images.txt:3", "not a rotation", "norm is 0.5")
    model = _colmap_model(tmp_path / "d", ok_image + f"2 1 0 0 0 nan 0 0 1 {NAMES[1]}\n\n")
    refused(lambda: formats.read(model), "images.txt:3", "has nan")
    model = _colmap_model(tmp_path / "e", "# no images\n")
    refused(lambda: formats.read(model), "images.txt: empty model")
    model = _colmap_model(tmp_path / "f", ok_image, cameras=f"1 PINHOLE {W} {H} 80 80 48\n")
    refused(lambda: formats.read(model), "cameras.txt:1", "expected 6 numbers", "PINHOLE")
    model = _colmap_model(tmp_path / "g", ok_image, cameras=f"1 PINHOLE {W} {H} 80 -80 48 36\n")
    refused(lambda: formats.read(model), "cameras.txt:1", "focal lengths must be positive")
    model = _colmap_model(tmp_path / "h", ok_image, cameras=f"1 BROWN {W} {H} 80 80 48 36\n")
    refused(lambda: formats.read(model), "cameras.txt:1", "unknown camera model 'BROWN'")
    model = _colmap_model(tmp_path / "i", f"1 1 0 0 0 0 0 0 1 {NAMES[0]}\n1 2 3\n")
    (model / "points3D.txt").write_text("1 0 0 1 255 0 0 -1 9 0\n")
    refused(lambda: formats.read(model), "points3D.txt:1", "IMAGE_ID 9")


def test_bad_colmap_binary_files_are_refused(tmp_path):
    formats.write("colmap", tmp_path / "m", estimate(), binary=True)
    data = bytearray((tmp_path / "m" / "images.bin").read_bytes())
    truncated = tmp_path / "t"
    formats.write("colmap", truncated, estimate(), binary=True)
    (truncated / "images.bin").write_bytes(bytes(data[:100]))
    refused(lambda: formats.read(truncated), "images.bin: byte 0: 6 images cannot fit in the 92 bytes left")
    (truncated / "images.bin").write_bytes(struct.pack("<Q", 1) + bytes(data[8:8 + 70]))  # the count fits, the name not
    refused(lambda: formats.read(truncated), "images.bin: truncated at byte 72 while reading image id 1's name")
    struct.pack_into("<d", data, 8 + 4 + 8 * 4, float("nan"))  # the first image's TX
    (tmp_path / "m" / "images.bin").write_bytes(bytes(data))
    refused(lambda: formats.read(tmp_path / "m"), "images.bin: image id 1", "has nan")
    (tmp_path / "m" / "images.bin").write_bytes(b"")
    refused(lambda: formats.read(tmp_path / "m"), "images.bin: empty file")


def test_bad_nerfstudio_files_are_refused(tmp_path):
    path = tmp_path / "transforms.json"

    def write(meta):
        path.write_text(meta if isinstance(meta, str) else json.dumps(meta))
        return lambda: formats.read(path)

    frame = {"file_path": NAMES[0], "transform_matrix": np.eye(4).tolist()}
    refused(write(""), "transforms.json: empty file")
    refused(write({"frames": []}), "transforms.json: empty file: no frames")
    refused(write('{"frames": [\n  {"file_path": 1,}\n]}'), "transforms.json:2: not valid JSON")
    refused(write({"frames": [frame, {"file_path": "x.png"}]}), "frame 1: lacks 'file_path' or 'transform_matrix'")
    skewed = (np.eye(4) * [1, 1, 0.5, 1]).tolist()
    refused(write({"frames": [frame, {**frame, "transform_matrix": skewed}]}), "frame 1", "not a rotation matrix",
            "det 0.5")
    nan = np.eye(4)
    nan[0, 3] = np.nan
    refused(write({"frames": [frame, {**frame, "transform_matrix": nan.tolist()}]}), "frame 1", "has nan")
    refused(write({"fl_x": float("inf"), "frames": [frame]}), "frame 0", "has inf")
    refused(write({"camera_angle_x": 4.0, "frames": [frame]}), "frame 0", "camera_angle_x 4")


def test_bad_llff_and_npz_files_are_refused(tmp_path):
    rows = np.zeros((2, 17))
    rows[:, :15] = np.concatenate([np.tile(np.eye(3), (2, 1, 1)), np.zeros((2, 3, 1)),
                                   np.tile([[H], [W], [90.0]], (2, 1, 1))], axis=2).reshape(2, 15)
    rows[:, 15:] = [1.0, 10.0]
    rows[1, 0] = 3.0
    np.save(tmp_path / "poses_bounds.npy", rows)
    refused(lambda: formats.read(tmp_path / "poses_bounds.npy"), "poses_bounds.npy: row 1", "not a rotation matrix")
    rows[1, 0] = np.nan
    np.save(tmp_path / "poses_bounds.npy", rows)
    refused(lambda: formats.read(tmp_path / "poses_bounds.npy"), "row 1", "has nan")
    (tmp_path / "empty.npy").write_bytes(b"")
    refused(lambda: formats.read(tmp_path / "empty.npy"), "empty.npy: empty file")
    np.savez(tmp_path / "run.npz", world_from_cam=np.zeros((2, 4, 4)), registered=np.ones(3, bool),
             image_names=np.array(NAMES[:2]))
    refused(lambda: formats.read(tmp_path / "run.npz"), "run.npz: registered has shape (3,), expected (2,)")
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, :3] *= 2
    np.savez(tmp_path / "run.npz", world_from_cam=poses, registered=np.ones(2, bool), image_names=np.array(NAMES[:2]))
    refused(lambda: formats.read(tmp_path / "run.npz"), "run.npz: image 1 (view_001.png)", "det 8")
