"""Reduced runs of the `sfm` method: given-matches synthetic geometry, a small rendered synthetic scene,
unregistrable views, and the course unityhall data (real_data)."""

from __future__ import annotations

import numpy as np
import pytest

from harness.core.geometry import intrinsics_matrix, invert_pose, look_at, project
from harness.core.method import run_on_scene
from harness.core.metrics import evaluate_poses
from harness.core.scene import PairMatches, Provenance, Scene
from methods.sfm.method import SfM
from tests.conftest import require_data


def _matches_scene(n_views=6, noise=0.0, outlier_frac=0.0, seed=0, n_points=600, isolated_view=False):
    """Cameras on an arc around a point cloud; pairwise matches of co-visible points (given-matches format)."""
    rng = np.random.default_rng(seed)
    K = intrinsics_matrix(500.0, 500.0, 320.0, 240.0)
    X = rng.uniform(-1.5, 1.5, (n_points, 3))
    poses = []
    for k in range(n_views):
        a = np.radians(-40 + 80 * k / max(n_views - 1, 1))
        poses.append(look_at([6 * np.sin(a), -0.5 + 0.2 * np.cos(3 * a), -6 * np.cos(a)], [0, 0, 0], up=[0, -1, 0]))
    poses = np.stack(poses)
    uvs, vis = [], []
    for T in poses:
        uv, z = project(K, invert_pose(T), X)
        uvs.append(uv + rng.normal(0, noise, uv.shape))
        vis.append((z > 0) & np.all((uv > 0) & (uv < [640, 480]), 1) & (rng.random(n_points) < 0.85))
    matches = {}
    for i in range(n_views):
        for j in range(i + 1, n_views):
            if isolated_view and n_views - 1 in (i, j):
                continue
            both = np.flatnonzero(vis[i] & vis[j])
            uv_i, uv_j = uvs[i][both].copy(), uvs[j][both].copy()
            n_out = int(outlier_frac * len(both))
            out = rng.choice(len(both), n_out, replace=False)
            uv_j[out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
            matches[(i, j)] = PairMatches(uv_i, uv_j, np.full((len(both), 3), 128, np.uint8))
    images = [np.zeros((480, 640, 3), np.uint8) for _ in range(n_views)]
    return Scene("synthetic-matches", [f"{k}.png" for k in range(n_views)], images, np.repeat(K[None], n_views, 0),
                 poses, Provenance("test", "", "exact"), matches=matches)


@pytest.mark.parametrize("preset", ["default", "seed"])
def test_sfm_matches_noise_free_is_exact(preset):
    scene = _matches_scene()
    res = run_on_scene(SfM.create(preset), scene)
    assert res.registered.all()
    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
    assert m["ate_rel"] < 1e-6 and m["rot_err_deg"] < 1e-5
    assert res.stats["mean_reproj_error_px"] < 1e-4


@pytest.mark.parametrize("solver", ["scipy", "colmap"])
def test_sfm_other_ba_solvers_noise_free_are_exact(solver):
    scene = _matches_scene()
    res = run_on_scene(SfM.create("default", ba_solver=solver), scene)
    assert res.registered.all()
    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
    assert m["ate_rel"] < 1e-6 and m["rot_err_deg"] < 1e-5


@pytest.mark.parametrize("preset", ["default", "seed"])
def test_sfm_matches_noise_and_outliers(preset):
    scene = _matches_scene(noise=1.0, outlier_frac=0.3, seed=1)
    # 1 px noise per coordinate: the RANSAC threshold follows the noise (the default 1 px suits SIFT's ~0.3 px)
    res = run_on_scene(SfM.create(preset, verify_threshold_px=1.5), scene)
    assert res.registered.all()
    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
    # 1 px noise, ~500 points per view at 6 units, baselines of 1-4 units: errors of order 1e-3 rel.
    # rot_err_deg is limited by the centre-based Sim(3) alignment (~ ate_rel rad); relative rotations are not
    assert m["ate_rel"] < 0.01 and m["rot_err_deg"] < 0.5
    # without outliers and with a plain L2 BA the same scene gives 0.075 deg (narrow view: rotation and
    # translation trade off), so 0.2 deg leaves room for the robust loss and surviving outliers
    assert _mean_relative_rotation_error_deg(res.world_from_cam, scene.world_from_cam) < 0.2
    assert res.stats["mean_reproj_error_px"] < 1.5


@pytest.mark.parametrize("preset", ["default", "seed"])
def test_sfm_same_seed_same_numbers(preset):
    scene = _matches_scene(noise=0.5, outlier_frac=0.2, seed=2)
    a = run_on_scene(SfM.create(preset, seed=3), scene)
    b = run_on_scene(SfM.create(preset, seed=3), scene)
    assert np.array_equal(a.world_from_cam[a.registered], b.world_from_cam[b.registered])


@pytest.mark.parametrize("preset", ["default", "seed"])
def test_sfm_different_seeds_different_numbers(preset):
    # OpenCV's RANSAC / USAC ignore cv2.setRNGSeed; the seed reaches them through the order of the matches, so
    # a bench over seeds has a spread (both seeds still reconstruct the scene)
    scene = _matches_scene(noise=0.5, outlier_frac=0.2, seed=2)
    a = run_on_scene(SfM.create(preset, seed=3), scene)
    b = run_on_scene(SfM.create(preset, seed=4), scene)
    assert a.registered.all() and b.registered.all()
    assert not np.array_equal(a.world_from_cam, b.world_from_cam)
    for res in (a, b):
        assert evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)["ate_rel"] < 0.01


def test_cv2_estimators_follow_the_seed():
    """Each cv2 robust call sees the matches in a seeded order: same seed, same mask; another seed, other samples."""
    from methods.sfm.features import essential_cv2, seeded_order
    from methods.sfm.pnp import pnp_ransac_cv2

    scene = _matches_scene(n_views=2, noise=0.5, outlier_frac=0.3, seed=5)
    m = scene.matches[(0, 1)]
    K = scene.K[0]
    runs = {s: essential_cv2(m.uv_i, m.uv_j, K, K, "usac_magsac", 1.0, 0.999, seeded_order(s, (0, 1), len(m.uv_i)))
            for s in (0, 1)}
    again = essential_cv2(m.uv_i, m.uv_j, K, K, "usac_magsac", 1.0, 0.999, seeded_order(0, (0, 1), len(m.uv_i)))
    assert np.array_equal(runs[0][0], again[0]) and np.array_equal(runs[0][1], again[1])
    assert not np.array_equal(runs[0][0], runs[1][0])
    assert np.array_equal(seeded_order(7, (2, 3), 50), seeded_order(7, (2, 3), 50))
    assert not np.array_equal(seeded_order(7, (2, 3), 50), seeded_order(7, (3, 2), 50))
    # PnP: the mask is returned in the caller's order whatever order cv2 saw
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (200, 3))
    T_true = invert_pose(scene.world_from_cam[1])
    uv, _ = project(K, T_true, X)
    uv[:40] = rng.uniform([0, 0], [640, 480], (40, 2))
    for order in (None, rng.permutation(200)):
        T, inl = pnp_ransac_cv2(X, uv, K, 2.0, order=order)
        assert not inl[:40].any() and inl[40:].all()
        assert np.abs(T - T_true).max() < 1e-6


def _track_reprojection_errors(res, K):
    """Pixel distance between each track row's (u, v) and its point projected into its (registered) image."""
    tracks = res.tracks
    point, image = tracks[:, 0].astype(int), tracks[:, 1].astype(int)
    assert res.registered[image].all() and point.max() < len(res.points)
    cam_from_world = invert_pose(res.world_from_cam[image])
    p = np.einsum("mij,mj->mi", cam_from_world[:, :3, :3], res.points[point]) + cam_from_world[:, :3, 3]
    uv = np.einsum("mij,mj->mi", K[image], p)
    return np.linalg.norm(uv[:, :2] / uv[:, 2:3] - tracks[:, 2:4], axis=1)


def test_sfm_tracks_reproject_onto_their_points():
    scene = _matches_scene(noise=0.5, outlier_frac=0.2, seed=2)
    res = run_on_scene(SfM.create("default"), scene)
    assert res.tracks.shape[1] == 4 and res.tracks.dtype == np.float64
    # every point is seen at least twice; every observation kept lies within the filter's max_reproj_px
    assert np.all(np.bincount(res.tracks[:, 0].astype(int), minlength=len(res.points)) >= 2)
    e = _track_reprojection_errors(res, scene.K)
    assert e.max() < SfM.resolve("default").max_reproj_px and np.median(e) < 1.0
    assert len(res.point_colors) == len(res.points)


def test_sfm_unregistrable_view_is_reported_not_raised():
    scene = _matches_scene(n_views=5, isolated_view=True)
    res = run_on_scene(SfM.create("default"), scene)
    assert res.registered[:4].all() and not res.registered[4]
    assert np.isnan(res.world_from_cam[4]).all()
    # the view left out is named with its reason
    assert list(res.stats["unregistered"]) == ["4"] and "no verified pair" in res.stats["unregistered"]["4"]


def _rotation_only_scene(n_views=4):
    """Cameras turning about one centre: every pair is a homography, no pair can start a model."""
    rng = np.random.default_rng(0)
    K = intrinsics_matrix(500.0, 500.0, 320.0, 240.0)
    X = rng.uniform(-1.5, 1.5, (400, 3)) + [0, 0, 6]
    poses = [look_at([0, 0, 0], [0.15 * k, 0.05 * k, 6], up=[0, -1, 0]) for k in range(n_views)]
    uvs = [project(K, invert_pose(T), X)[0] + rng.normal(0, 0.3, (len(X), 2)) for T in poses]
    matches = {(i, j): PairMatches(uvs[i], uvs[j], np.full((len(X), 3), 128, np.uint8))
               for i in range(n_views) for j in range(i + 1, n_views)}
    images = [np.zeros((480, 640, 3), np.uint8) for _ in range(n_views)]
    return Scene("rotation-only", [f"{k}.png" for k in range(n_views)], images, np.repeat(K[None], n_views, 0),
                 np.stack(poses), Provenance("test", "", "exact"), matches=matches)


def test_sfm_without_initial_pair_fails_in_one_line_naming_the_pairs():
    from harness.core.errors import HarnessError

    with pytest.raises(HarnessError) as info:
        run_on_scene(SfM.create("default"), _rotation_only_scene())
    message = str(info.value)
    assert "\n" not in message and message.startswith("sfm: no initial pair")
    # every pair was tried, each with its reason
    for pair in ["(0,1)", "(0,2)", "(0,3)", "(1,2)", "(1,3)", "(2,3)"]:
        assert pair in message
    assert "init_min_points" in message or "degenerate" in message


def test_sfm_synthetic_forward_reduced():
    from harness.app.registry import load_scene

    scene = load_scene("synthetic-forward", options={"n_views": 8, "width": 320, "height": 240})
    res = run_on_scene(SfM.create("default"), scene)
    assert res.registered.all()
    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
    assert m["ate_rel"] < 0.02
    # rot_err_deg of forward-facing views is dominated by the centre-based alignment (near-coplanar centres,
    # COLMAP gets 0.1-0.8 deg here too); relative rotations between views do not depend on it
    assert _mean_relative_rotation_error_deg(res.world_from_cam, scene.world_from_cam) < 0.1


def _mean_relative_rotation_error_deg(est, ref):
    from harness.core.geometry import rotation_angle_between

    errs = []
    for i in range(len(est)):
        for j in range(i + 1, len(est)):
            rel_e = est[i, :3, :3].T @ est[j, :3, :3]
            rel_r = ref[i, :3, :3].T @ ref[j, :3, :3]
            errs.append(np.degrees(rotation_angle_between(rel_e, rel_r)))
    return float(np.mean(errs))


@pytest.mark.real_data
def test_sfm_unityhall_registers_all_views():
    from harness.app.registry import load_scene

    root = require_data("rbe549/unityhall").parent.parent
    scene = load_scene("unityhall", root)
    res = run_on_scene(SfM.create("default"), scene)
    assert res.registered.all()
    assert res.stats["mean_reproj_error_px"] < 1.0


def test_sfm_recording_layout(tmp_path):
    from harness.app.recording import Recorder, read_rrd_rows

    scene = _matches_scene(n_views=4, noise=0.5, outlier_frac=0.2, seed=3, n_points=300)
    path = tmp_path / "sfm.rrd"
    with Recorder(path, method="sfm") as rec:
        res = run_on_scene(SfM.create("default", n_log_pairs=2), scene, rec)
    assert res.registered.all()
    rows = read_rrd_rows(path)
    names = set(rows)
    # matches before / after RANSAC, linear vs nonlinear triangulation, cameras along `frame`, curves
    assert any(e.startswith("matches/") and e.endswith("/raw") for e in names)
    assert any(e.startswith("matches/") and e.endswith("/ransac") for e in names)
    assert any(e.endswith("init_points_linear") for e in names) and any(e.endswith("init_points_nonlinear") for e in names)
    # the method's own frame (raw/sfm): its cameras as one row per logged estimate (recording.py), at least once per
    # registration step along `frame` (the initial pair, then each of the other two views)
    assert rows["raw/sfm/cameras"].get("frame", 0) >= 3 and rows["raw/sfm/points"].get("frame", 0) >= 3
    assert any(e.startswith("metrics/") and "reproj_error_px" in e for e in names)
    assert any(e.startswith("metrics/") and "ba_cost" in e for e in names)


def test_threaded_matching_and_verification_equal_sequential():
    """Threads only change the speed: matches, inlier masks and F are identical for 1 and 2 workers."""
    from harness.app.registry import load_scene
    from methods.sfm.features import Correspondences, match_all_pairs, sift_features, verify_all

    scene = load_scene("synthetic-orbit", options={"n_views": 5, "width": 256, "height": 192})
    corr = sift_features(scene.images, 2000)
    outs = []
    for workers in (1, 2):
        raw = match_all_pairs(corr, 0.8, True, workers=workers)
        pairs_corr = Correspondences(corr.keypoints, corr.colors, descriptors=corr.descriptors)
        verify_all(pairs_corr, raw, scene.K, "usac_magsac", 1.0, 15, np.random.default_rng(0), workers=workers)
        outs.append((raw, pairs_corr.pairs))
    (raw1, v1), (raw2, v2) = outs
    assert raw1.keys() == raw2.keys() and len(raw1) == 10
    for key in raw1:
        np.testing.assert_array_equal(raw1[key][0], raw2[key][0])
        np.testing.assert_array_equal(raw1[key][1], raw2[key][1])
        np.testing.assert_array_equal(v1[key].inliers, v2[key].inliers)
        assert v1[key].kind == v2[key].kind
        if v1[key].F is not None:
            np.testing.assert_array_equal(v1[key].F, v2[key].F)


@pytest.mark.parametrize("key,value", [("ba_solver", "scipyy"), ("front_end", "surf"), ("verify", "ransac"),
                                       ("init_pose", "eight_point"), ("pnp", "p4p"), ("ba_loss", "l2"),
                                       ("ba_jacobian", "numeric")])
def test_sfm_unknown_string_option_is_refused_before_running(key, value):
    # an unknown ba_solver used to run scipy without a word; every string option now has its choices
    from harness.core.errors import HarnessError

    with pytest.raises(HarnessError, match=key):
        SfM.create("default", **{key: value})


@pytest.mark.parametrize("preset", list(SfM.presets))
def test_sfm_reads_no_reference(preset):
    assert SfM.reference_needs(SfM.resolve(preset)) == frozenset()


def test_sfm_local_bundle_adjustment_keeps_the_answer():
    """ba_local_size > 0: local BAs run between the global passes (counted), and the noise-free answer stays exact."""
    scene = _matches_scene(n_views=8)
    res = run_on_scene(SfM.create("default", ba_local_size=3, ba_every_until=2, ba_growth=2.0), scene)
    assert res.registered.all() and res.stats["n_local_ba"] > 0
    m = evaluate_poses(res.world_from_cam, scene.world_from_cam, res.registered)
    assert m["ate_rel"] < 1e-6 and m["rot_err_deg"] < 1e-5
