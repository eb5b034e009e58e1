"""Tests for the flow family's bottom layers (methods/flow/dense.py, twoview.py) on known warps and motions, and
for the family's layering (the generic chain imports no estimator)."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from harness.core.geometry import invert_pose, make_pose, rotation_angle_between, so3_exp
from methods.flow.dense import (dense_flow, endpoint_error, flow_config, flow_correspondences,
                                forward_backward_consistent, resize_flow)
from methods.flow.twoview import EpipolarSupportCheck, relative_pose_from_flow


def _texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    noise = rng.random((h // 4, w // 4, 3)).astype(np.float32)
    img = cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    return np.clip(img * 255, 0, 255).astype(np.uint8)


def _affine_pair(h=120, w=160):
    """Image a and b = a warped by a small affine map; returns (a, b, true flow a->b, valid)."""
    a = _texture(h, w)
    A = np.array([[1.01, 0.02, 2.5], [-0.015, 0.995, -1.5]])  # b(x') = a(x) with x' = A [x, 1]
    b = cv2.warpAffine(a, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    xb = A[0, 0] * xs + A[0, 1] * ys + A[0, 2]
    yb = A[1, 0] * xs + A[1, 1] * ys + A[1, 2]
    flow = np.stack([xb - xs, yb - ys], -1).astype(np.float32)
    valid = (xb > 8) & (xb < w - 9) & (yb > 8) & (yb < h - 9) & (xs > 8) & (xs < w - 9) & (ys > 8) & (ys < h - 9)
    return a, b, flow, valid


@pytest.mark.parametrize("algorithm", ["dis", "farneback"])
def test_flow_recovers_known_affine_motion(algorithm):
    a, b, flow_true, valid = _affine_pair()
    flow = dense_flow(a, b, {"flow_algorithm": algorithm, "flow_max_side": 0})
    assert flow.shape == (120, 160, 2) and flow.dtype == np.float32
    stats = endpoint_error(flow, flow_true, valid)
    assert stats["epe_median"] < 0.3, stats
    assert stats["epe_mean"] < 0.6, stats


def test_flow_downscaled_keeps_pixel_units():
    a, b, flow_true, valid = _affine_pair(240, 320)
    flow = dense_flow(a, b, {"flow_max_side": 160})
    assert flow.shape == (240, 320, 2)
    assert endpoint_error(flow, flow_true, valid)["epe_median"] < 0.6


def test_flow_is_deterministic():
    a, b, _, _ = _affine_pair()
    assert np.array_equal(dense_flow(a, b), dense_flow(a, b))


def test_flow_config_rejects_bad_values():
    with pytest.raises(ValueError, match="flow_algorithm"):
        flow_config({"flow_algorithm": "raft"})
    with pytest.raises(ValueError, match="flow_dis_preset"):
        flow_config({"flow_dis_preset": "slow"})


def test_resize_flow_scales_vectors():
    flow = np.zeros((40, 60, 2), np.float32)
    flow[..., 0] = 6.0
    flow[..., 1] = -4.0
    small = resize_flow(flow, (30, 20))
    assert small.shape == (20, 30, 2)
    assert np.allclose(small[..., 0], 3.0) and np.allclose(small[..., 1], -2.0)


def test_correspondences_and_consistency():
    flow = np.zeros((50, 50, 2), np.float32)
    flow[..., 0] = 3.0
    uv_a, uv_b = flow_correspondences(flow, step=5, border=2)
    assert np.allclose(uv_b - uv_a, [3.0, 0.0])
    assert (uv_b[:, 0] <= 47).all()
    ok = forward_backward_consistent(flow, -flow, tol_px=0.1)
    assert ok[:, :46].all() and not ok[:, 48:].any()  # pixels whose flow leaves image b are not consistent
    assert not forward_backward_consistent(flow, flow, tol_px=0.1)[:, :40].any()


def test_endpoint_error_known_value():
    f = np.zeros((4, 4, 2))
    g = np.zeros((4, 4, 2))
    g[..., 0] = 3.0
    g[0, 0] = [4.0, 0.0]
    valid = np.ones((4, 4), bool)
    valid[1, 1] = False
    s = endpoint_error(f, g, valid)
    assert s["n_valid"] == 15
    assert s["epe_median"] == pytest.approx(3.0)
    assert s["outlier_3px"] == pytest.approx(1 / 15)


def _rigid_flow(K: np.ndarray, w: int, h: int, i_from_j: np.ndarray, seed: int = 0) -> np.ndarray:
    """Exact flow i -> j (h, w, 2) of a scene with smoothly varying depth (3 to 6) in camera i."""
    rng = np.random.default_rng(seed)
    depth = cv2.resize(rng.uniform(3.0, 6.0, (4, 5)), (w, h), interpolation=cv2.INTER_CUBIC)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    X = np.stack([xs, ys, np.ones_like(xs)], -1) @ np.linalg.inv(K).T * depth[..., None]
    j_from_i = invert_pose(i_from_j)
    uv = (X @ j_from_i[:3, :3].T + j_from_i[:3, 3]) @ K.T
    return (uv[..., :2] / uv[..., 2:] - np.stack([xs, ys], -1)).astype(np.float32)


def test_two_view_fit_and_epipolar_support_on_exact_and_random_flow():
    """An exact rigid flow: the fit recovers the rotation and the translation direction, and nearly all of the flow
    supports it; a random flow supports no rigid motion, so the edge check scores it low."""
    w, h = 160, 120
    K = np.array([[140.0, 0, 79.5], [0, 140.0, 59.5], [0, 0, 1]])
    i_from_j = make_pose(so3_exp(np.array([0.01, -0.03, 0.02])), np.array([0.3, 0.05, 0.1]))
    flow = _rigid_flow(K, w, h, i_from_j)
    est, n_inliers, inliers, support = relative_pose_from_flow(flow, K, K, scale="unit")
    assert n_inliers > 100 and inliers.shape == (n_inliers, 4)
    assert np.degrees(rotation_angle_between(est[None, :3, :3], i_from_j[None, :3, :3]))[0] < 0.1
    direction = i_from_j[:3, 3] / np.linalg.norm(i_from_j[:3, 3])
    assert np.degrees(np.arccos(np.clip(est[:3, 3] @ direction, -1, 1))) < 1.0
    assert support > 0.95
    noise = np.random.default_rng(1).uniform(-30, 30, flow.shape).astype(np.float32)
    scores = EpipolarSupportCheck()([(0, 1), (0, 1)], [flow, noise], np.stack([K, K]))
    assert scores.shape == (2,) and scores[0] == pytest.approx(support) and scores[1] < 0.5


def test_chain_imports_no_estimator():
    """methods.flow.chain is the generic layer: importing it loads neither estimator (the edge check is injected)."""
    code = ("import sys, methods.flow.chain; "
            "bad = [m for m in sys.modules if m in ('methods.flow.essential', 'methods.flow.twoview') "
            "or m.startswith('methods.transnet')]; print(bad); sys.exit(1 if bad else 0)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stdout + run.stderr
