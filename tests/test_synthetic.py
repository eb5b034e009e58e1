"""Tests of the synthetic scene generator: determinism, conventions, render consistency, GT flow, cache, SIFT."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from datasets import raycast, synthetic
from harness.app.config import resolve_loader_options
from harness.core.errors import HarnessError
from harness.core.geometry import (
    fundamental_from_poses,
    intrinsics_matrix,
    invert_pose,
    is_rotation,
    make_pose,
    project,
    symmetric_epipolar_distance,
)

SMALL = dict(n_views=12, width=128, height=96, n_points=400)


@pytest.fixture(autouse=True)
def _cache_in_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("HARNESS_CACHE", str(tmp_path / "cache"))


@pytest.fixture(scope="module", params=synthetic.TRAJECTORIES)
def small_scene(request):
    return synthetic.load(request.param, cache=False, **SMALL)


def _options(**kw):
    return synthetic._coerce_options("forward", {**synthetic.DEFAULT_OPTIONS, **kw})


def test_deterministic_by_seed():
    a = synthetic.load("orbit", cache=False, n_views=2, width=64, height=48, seed=3)
    b = synthetic.load("orbit", cache=False, n_views=2, width=64, height=48, seed=3)
    c = synthetic.load("orbit", cache=False, n_views=2, width=64, height=48, seed=4)
    for x, y in zip(a.images, b.images):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.world_from_cam, b.world_from_cam)
    assert not np.array_equal(a.images[0], c.images[0])
    assert not np.allclose(a.world_from_cam, c.world_from_cam)


def test_shapes_dtypes_and_provenance(small_scene):
    s = small_scene
    n, h, w = SMALL["n_views"], SMALL["height"], SMALL["width"]
    assert s.image_names == [f"view_{i:03d}.png" for i in range(n)]
    assert all(im.shape == (h, w, 3) and im.dtype == np.uint8 for im in s.images)
    assert s.K.shape == (n, 3, 3) and s.world_from_cam.shape == (n, 4, 4)
    assert s.depth.shape == (n, h, w) and s.depth.dtype == np.float32
    assert s.points.shape == (SMALL["n_points"], 3)
    # the room closes every background: every pixel hits a surface
    assert np.all(np.isfinite(s.depth)) and np.all(s.depth > 0)
    assert s.provenance.format == "synthetic" and s.provenance.pose_quality == "exact"
    assert s.provenance.params["n_views"] == n
    # images are textured, not flat
    assert all(im.std() > 20 for im in s.images)


def test_poses_are_rigid_and_distinct(small_scene):
    T = small_scene.world_from_cam
    assert is_rotation(T[:, :3, :3], atol=1e-9)
    np.testing.assert_array_equal(T[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(T), 1)))
    centres = T[:, :3, 3]
    gaps = np.linalg.norm(np.diff(centres, axis=0), axis=1)
    assert np.all(gaps > 1e-3)


def test_reference_points_consistent_with_depth_maps(small_scene):
    """Points are on visible surfaces: projected into any view, the depth map there is never farther than the
    point (no see-through, 1% tolerance) and, where visible, equals its z to < 1%."""
    s = small_scene
    h, w = s.depth.shape[1:]
    n_visible = 0
    # at silhouettes the nearest pixel may show the background: compare with the nearest depth in 3 x 3
    near = [cv2.erode(d, np.ones((3, 3), np.uint8)) for d in s.depth]
    for i in range(s.n_images):
        uv, z = project(s.K[i], invert_pose(s.world_from_cam[i]), s.points)
        px = np.round(uv).astype(int)
        inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] < w) & (px[:, 1] >= 0) & (px[:, 1] < h)
        d = s.depth[i][px[inside, 1], px[inside, 0]]
        zi = z[inside]
        see_through = near[i][px[inside, 1], px[inside, 0]] > zi * 1.01
        assert see_through.mean() < 0.01, f"view {i}: {see_through.mean():.3f} of points behind the depth map"
        n_visible += int((np.abs(d - zi) < 0.01 * zi).sum())
    assert n_visible > 0.5 * len(s.points)


def test_exact_rays_hit_reference_points():
    """Casting a ray through a point's projection hits that point (to 1e-4 relative) unless something nearer
    occludes it, and never something farther: the pixel/ray convention matches the projection."""
    options = _options(**SMALL)
    _, prims, K, poses = synthetic.scene_geometry("forward", options)
    scene = synthetic.load("forward", cache=False, **SMALL)
    for i in range(len(poses)):
        uv, z = project(K[i], invert_pose(poses[i]), scene.points)
        front = z > 0
        origin, dirs = raycast.pixel_rays(K[i], poses[i], uv[front])
        t, _ = raycast.cast_rays(origin, dirs, prims)
        assert np.all(t <= z[front] * (1 + 1e-4))
        unoccluded = t >= z[front] * (1 - 1e-4)
        np.testing.assert_allclose(t[unoccluded], z[front][unoccluded], rtol=1e-4)
        assert unoccluded.mean() > 0.3


def test_flow_from_depth_known_answer():
    """Fronto-parallel plane at z = 4, camera j moved by +0.2 along x: flow = -f * 0.2 / 4 everywhere."""
    K = intrinsics_matrix(100.0, 100.0, 31.5, 23.5)
    depth = np.full((48, 64), 4.0, np.float32)
    w_i = np.eye(4)
    w_j = make_pose(np.eye(3), [0.2, 0.0, 0.0])
    flow, valid = raycast.flow_from_depth(depth, K, w_i, K, w_j, depth)
    np.testing.assert_allclose(flow[..., 0], -100.0 * 0.2 / 4.0, atol=1e-4)
    np.testing.assert_allclose(flow[..., 1], 0.0, atol=1e-4)
    # pixels that move out of image j (columns 0..4 land at u <= -0.5) are invalid, the rest valid
    assert not valid[:, :5].any() and valid[:, 5:].all()


def test_flow_identity_is_zero(small_scene):
    flow, valid = synthetic.gt_flow(small_scene, 1, 1)
    assert flow.shape == small_scene.depth.shape[1:] + (2,) and flow.dtype == np.float32
    np.testing.assert_allclose(flow, 0.0, atol=1e-3)
    assert valid.all()


def test_flow_warp_matches_image(small_scene):
    """Warping image j by the GT flow into view i reproduces image i on valid pixels.

    Tolerance over valid pixels: median absolute error < 4 and mean < 8 grey levels (of 255). The residual
    comes from resampling high-frequency texture (worst on the floor seen at grazing angles in the orbit) and
    antialiased edges; measured at 128 x 96: medians 1.0-2.7, means 2.4-5.5; with zero flow: means 17-46.
    """
    s = small_scene
    h, w = s.depth.shape[1:]
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    for i, j in [(0, 1), (1, 2)]:
        flow, valid = synthetic.gt_flow(s, i, j)
        assert valid.mean() > 0.3
        warped = cv2.remap(s.images[j], uu + flow[..., 0], vv + flow[..., 1], cv2.INTER_LINEAR)
        err = np.abs(warped.astype(np.float32) - s.images[i].astype(np.float32)).mean(-1)
        assert np.median(err[valid]) < 4.0, f"{s.name} {i}->{j}: median abs error {np.median(err[valid]):.2f}"
        assert err[valid].mean() < 8.0, f"{s.name} {i}->{j}: mean abs error {err[valid].mean():.2f}"
        # the zero flow is much worse: the test can fail
        zero_err = np.abs(s.images[j].astype(np.float32) - s.images[i].astype(np.float32)).mean(-1)
        assert zero_err[valid].mean() > 2 * err[valid].mean()


def test_cache_hit_returns_same_arrays(tmp_path, monkeypatch):
    opts = dict(n_views=2, width=48, height=32, n_points=50)
    first = synthetic.load("walk", **opts)
    files = list((tmp_path / "cache" / "synthetic").glob("*.npz"))
    assert len(files) == 1 and not list(files[0].parent.glob("*.tmp*"))

    def fail(*args, **kwargs):
        raise AssertionError("cache miss: generate called")

    monkeypatch.setattr(synthetic, "generate", fail)
    second = synthetic.load("walk", **opts)
    for a, b in zip(first.images, second.images):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(first.depth, second.depth)
    np.testing.assert_array_equal(first.world_from_cam, second.world_from_cam)
    np.testing.assert_array_equal(first.points, second.points)
    # another option is another key
    with pytest.raises(AssertionError, match="cache miss"):
        synthetic.load("walk", **{**opts, "seed": 1})


def test_option_coercion_and_errors():
    s = synthetic.load("forward", n_views="3", width="48", height="32", cache="false", pose_noise="0.5",
                       n_points="10", supersample="1")
    assert s.n_images == 3 and s.images[0].shape == (32, 48, 3)
    p = s.provenance.params
    assert p["pose_noise"] == 0.5 and isinstance(p["pose_noise"], float) and p["cache"] is False
    # the CLI path: --set dataset.key=value strings checked against the loader signature
    opts = resolve_loader_options("synthetic-forward", synthetic.load, {"trajectory": "forward"},
                                  {"n_views": "5", "fov": "50", "cache": "no"})
    assert opts == {"trajectory": "forward", "n_views": 5, "fov": 50.0, "cache": False}
    with pytest.raises(HarnessError, match="n_views"):
        resolve_loader_options("synthetic-forward", synthetic.load, {"trajectory": "forward"}, {"n_views": "many"})
    with pytest.raises(HarnessError, match="trajectory"):
        synthetic.load("spiral", cache=False)
    with pytest.raises(HarnessError, match="n_views"):
        synthetic.load("forward", n_views=1, cache=False)


def test_pose_noise_jitters_trajectory_only():
    base = _options(n_views=5, width=64, height=48)
    _, _, _, clean = synthetic.scene_geometry("walk", base)
    _, _, _, jittered = synthetic.scene_geometry("walk", {**base, "pose_noise": 1.0})
    assert is_rotation(jittered[:, :3, :3], atol=1e-9)
    assert 1e-3 < np.abs(jittered - clean).max() < 0.5


@pytest.mark.parametrize("trajectory", synthetic.TRAJECTORIES)
def test_sift_matches_agree_with_gt_poses(trajectory):
    """At 504 x 378, neighbouring views give >= 300 ratio-test SIFT matches whose median symmetric epipolar
    distance w.r.t. the exact poses is < 0.5 px (renderer and pose conventions agree)."""
    options = _options(n_points=10)
    pairs = [(0, 1), (9, 10)]
    arrays = synthetic.generate(trajectory, options, views=[v for p in pairs for v in p])
    cv2.setRNGSeed(0)
    sift = cv2.SIFT_create()
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    for k, (i, j) in enumerate(pairs):
        a, b = 2 * k, 2 * k + 1
        kp_a, desc_a = sift.detectAndCompute(cv2.cvtColor(arrays["images"][a], cv2.COLOR_RGB2GRAY), None)
        kp_b, desc_b = sift.detectAndCompute(cv2.cvtColor(arrays["images"][b], cv2.COLOR_RGB2GRAY), None)
        good = [m for m, n in matcher.knnMatch(desc_a, desc_b, k=2) if m.distance < 0.8 * n.distance]
        uv_a = np.array([kp_a[m.queryIdx].pt for m in good])
        uv_b = np.array([kp_b[m.trainIdx].pt for m in good])
        F = fundamental_from_poses(arrays["K"][a], arrays["world_from_cam"][a], arrays["K"][b], arrays["world_from_cam"][b])
        err = symmetric_epipolar_distance(F, uv_a, uv_b)
        print(f"{trajectory} {i}-{j}: {len(good)} matches, median epipolar error {np.median(err):.3f} px")
        assert len(good) >= 300
        assert np.median(err) < 0.5
