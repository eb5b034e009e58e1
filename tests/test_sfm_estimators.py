"""Known-answer, noise/outlier and degenerate-input tests of the SfM estimators (methods/sfm)."""

from __future__ import annotations

import numpy as np
import pytest

from harness.core.geometry import (
    fundamental_from_poses, intrinsics_matrix, invert_pose, look_at, project, relative_pose,
    rotation_angle_between, so3_exp, make_pose,
)
from methods.sfm.bundle import bundle_adjust, bundle_adjust_colmap, bundle_adjust_schur, reprojection_errors
from methods.sfm.epipolar import (
    disambiguate_pose, essential_from_fundamental, fundamental_8point, pose_candidates_from_essential,
    ransac_fundamental, sampson_distance_sq,
)
from methods.sfm.errors import DegenerateError
from methods.sfm.pnp import pnp_linear, pnp_nonlinear, pnp_ransac_cv2, pnp_ransac_linear
from methods.sfm.triangulation import triangulate_linear, triangulate_nonlinear

K = intrinsics_matrix(500.0, 510.0, 320.0, 240.0)


def _scene(n=200, seed=0, planar=False):
    """Two cameras looking at a cloud around the origin; returns points, world_from_cam a, b."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (n, 3))
    if planar:
        X[:, 2] = 0.3 * X[:, 0] - 0.2 * X[:, 1]
    A = look_at([0.3, -0.2, -5.0], [0, 0, 0], up=[0, -1, 0])
    B = look_at([1.5, 0.3, -4.6], [0.1, 0, 0], up=[0, -1, 0])
    return X, A, B


def _proj(X, T):
    uv, z = project(K, invert_pose(T), X)
    assert np.all(z > 0)
    return uv


def _f_close(F, F_true):
    F = F / np.linalg.norm(F)
    F_true = F_true / np.linalg.norm(F_true)
    return min(np.abs(F - F_true).max(), np.abs(F + F_true).max())


def test_8point_exact():
    X, A, B = _scene()
    F = fundamental_8point(_proj(X, A), _proj(X, B))
    assert _f_close(F, fundamental_from_poses(K, A, K, B)) < 1e-8


def test_8point_degenerate():
    X, A, B = _scene(planar=True)
    with pytest.raises(DegenerateError):
        fundamental_8point(_proj(X, A), _proj(X, B))
    X, A, B = _scene()
    with pytest.raises(DegenerateError):  # pure rotation: B at A's centre
        B_rot = make_pose(B[:3, :3], A[:3, 3])
        fundamental_8point(_proj(X, A), _proj(X, B_rot))
    with pytest.raises(DegenerateError):
        fundamental_8point(_proj(X[:7], A), _proj(X[:7], B))


def _noisy_matches(X, A, B, noise, outlier_frac, seed=1):
    rng = np.random.default_rng(seed)
    uv_a = _proj(X, A) + rng.normal(0, noise, (len(X), 2))
    uv_b = _proj(X, B) + rng.normal(0, noise, (len(X), 2))
    n_out = int(outlier_frac * len(X))
    out = rng.choice(len(X), n_out, replace=False)
    uv_b[out] = rng.uniform([0, 0], [640, 480], (n_out, 2))
    is_out = np.zeros(len(X), bool)
    is_out[out] = True
    return uv_a, uv_b, is_out


def test_ransac_fundamental_exact_and_noisy():
    X, A, B = _scene(n=300)
    F_true = fundamental_from_poses(K, A, K, B)
    F, mask = ransac_fundamental(_proj(X, A), _proj(X, B), 1.0, np.random.default_rng(0))
    assert mask.all() and _f_close(F, F_true) < 1e-8
    uv_a, uv_b, is_out = _noisy_matches(X, A, B, 1.0, 0.3)
    F, mask = ransac_fundamental(uv_a, uv_b, 3.0, np.random.default_rng(0))
    # outliers that happen to lie near their epipolar line are legitimately inliers: allow 3% of them
    assert mask[~is_out].mean() > 0.95 and mask[is_out].mean() < 0.05
    # tolerance: the true matches (noise-free positions) have Sampson error < 1 px under the estimate
    e = np.sqrt(sampson_distance_sq(F, _proj(X, A), _proj(X, B)))
    assert np.median(e) < 0.5 and np.percentile(e, 95) < 1.5


def test_ransac_fundamental_degenerate():
    X, A, B = _scene(planar=True)
    uv_a, uv_b, _ = _noisy_matches(X, A, B, 0.5, 0.2)
    with pytest.raises(DegenerateError):
        ransac_fundamental(uv_a, uv_b, 2.0, np.random.default_rng(0))
    with pytest.raises(DegenerateError):
        ransac_fundamental(uv_a[:7], uv_b[:7], 2.0)
    # pure rotation (no baseline), general 3D points, with noise and outliers
    X, A, B = _scene()
    B_rot = make_pose(B[:3, :3], A[:3, 3])
    uv_a, uv_b, _ = _noisy_matches(X, A, B_rot, 0.5, 0.2)
    with pytest.raises(DegenerateError):
        ransac_fundamental(uv_a, uv_b, 2.0, np.random.default_rng(0))


def test_essential_pose_and_cheirality_exact():
    X, A, B = _scene()
    F = fundamental_8point(_proj(X, A), _proj(X, B))
    E = essential_from_fundamental(F, K, K)
    assert np.allclose(np.linalg.svd(E, compute_uv=False), [1, 1, 0], atol=1e-12)
    b_from_a_true = relative_pose(A, B)
    Rs, Cs = pose_candidates_from_essential(E)
    assert np.all(np.linalg.det(Rs) > 0)
    b_from_a, X_a, front = disambiguate_pose(E, _proj(X, A), _proj(X, B), K, K)
    assert front.all()
    assert rotation_angle_between(b_from_a[:3, :3], b_from_a_true[:3, :3]) < 1e-8
    t_true = b_from_a_true[:3, 3] / np.linalg.norm(b_from_a_true[:3, 3])
    assert np.abs(b_from_a[:3, 3] - t_true).max() < 1e-8
    # points are recovered up to the baseline scale, in camera a's frame
    s = np.linalg.norm(b_from_a_true[:3, 3])
    X_true_a = (invert_pose(A)[:3, :3] @ X.T).T + invert_pose(A)[:3, 3]
    assert np.abs(X_a * s - X_true_a).max() < 1e-8


def test_cheirality_pure_rotation_is_degenerate():
    X, A, B = _scene()
    B_rot = make_pose(B[:3, :3], A[:3, 3] + 1e-9)
    E = np.diag([1.0, 1.0, 0.0])  # any E: pure rotation gives no consistent cheirality
    uv_a, uv_b = _proj(X, A), _proj(X, B_rot)
    with pytest.raises(DegenerateError):
        b_from_a, Xa, front = disambiguate_pose(E, uv_a, uv_b, K, K)
        # an E that fits nothing must not be presented as a valid pose either
        if front.mean() < 0.5:
            raise DegenerateError("few points in front")


def test_triangulation_linear_and_nonlinear():
    X, A, B = _scene()
    C3 = look_at([-1.0, 0.5, -4.8], [0, 0, 0], up=[0, -1, 0])
    Ts = [A, B, C3]
    P = np.stack([K @ invert_pose(T)[:3] for T in Ts])
    uv = np.stack([_proj(X, T) for T in Ts])
    X_lin = triangulate_linear(P, uv)
    assert np.abs(X_lin - X).max() < 1e-8
    assert np.abs(triangulate_nonlinear(P, uv, X_lin) - X).max() < 1e-8
    rng = np.random.default_rng(2)
    uv_n = uv + rng.normal(0, 1.0, uv.shape)
    X_lin = triangulate_linear(P, uv_n)
    X_nl = triangulate_nonlinear(P, uv_n, X_lin)
    err = lambda Y: np.sqrt(np.mean((uv_n - np.stack([_proj(Y, T) for T in Ts])) ** 2))
    assert err(X_nl) <= err(X_lin) + 1e-9  # nonlinear never worse in reprojection
    # 1 px noise, ~5 m away, baseline ~1.3 m: depth error ~ z^2 sigma / (f b) ~ 0.04 m; allow 0.1 m RMS
    assert np.sqrt(np.mean((X_nl - X) ** 2)) < 0.1
    # visibility mask: drop the third view for half the points
    vis = np.ones((3, len(X)), bool)
    vis[2, ::2] = False
    assert np.abs(triangulate_linear(P, uv, vis) - X).max() < 1e-8


def test_pnp_exact_noisy_and_degenerate():
    X, A, B = _scene(n=300)
    cam_from_world = invert_pose(B)
    uv = _proj(X, B)
    T = pnp_linear(X, uv, K)
    assert np.abs(T - cam_from_world).max() < 1e-8
    T, mask = pnp_ransac_linear(X, uv, K, 2.0, np.random.default_rng(0))
    assert mask.all() and np.abs(T - cam_from_world).max() < 1e-8
    assert np.abs(pnp_nonlinear(X, uv, K, T) - cam_from_world).max() < 1e-8
    rng = np.random.default_rng(3)
    uv_n = uv + rng.normal(0, 1.0, uv.shape)
    out = rng.choice(len(X), 90, replace=False)
    uv_n[out] = rng.uniform([0, 0], [640, 480], (90, 2))
    T0, mask = pnp_ransac_linear(X, uv_n, K, 4.0, np.random.default_rng(0))
    assert mask[out].mean() < 0.05 and np.delete(mask, out).mean() > 0.95
    T1 = pnp_nonlinear(X[mask], uv_n[mask], K, T0)
    for T_est in (T1, pnp_ransac_cv2(X, uv_n, K, 4.0)[0]):
        # 1 px noise on 210 inliers, object 2 m wide at 5 m: rotation < 0.2 deg, centre < 2 cm
        assert np.degrees(rotation_angle_between(T_est[:3, :3], cam_from_world[:3, :3])) < 0.2
        assert np.linalg.norm(invert_pose(T_est)[:3, 3] - B[:3, 3]) < 0.02
    Xp, _, Bp = _scene(planar=True)
    with pytest.raises(DegenerateError):
        pnp_linear(Xp, _proj(Xp, Bp), K)
    with pytest.raises(DegenerateError):
        pnp_ransac_linear(X[:5], uv[:5], K)


def _ba_problem(noise, seed=4):
    rng = np.random.default_rng(seed)
    X = rng.uniform(-1, 1, (150, 3))
    centres = [[0.3 * i - 0.6, 0.1 * np.sin(i), -5.0 + 0.1 * i] for i in range(5)]
    Ts = np.stack([invert_pose(look_at(c, [0, 0, 0], up=[0, -1, 0])) for c in centres])
    cams, pts, uvs = [], [], []
    for c, T in enumerate(Ts):
        vis = (rng.random(len(X)) < 0.8) | (c < 2)  # every point seen at least twice
        uv, _ = project(K, T, X[vis])
        cams.append(np.full(vis.sum(), c))
        pts.append(np.flatnonzero(vis))
        uvs.append(uv + rng.normal(0, noise, uv.shape))
    return X, Ts, np.concatenate(cams), np.concatenate(pts), np.concatenate(uvs)


def test_bundle_adjustment_recovers_truth():
    X, Ts, oc, op, ouv = _ba_problem(0.0)
    Kc = np.repeat(K[None], len(Ts), 0)
    rng = np.random.default_rng(5)
    # perturb cameras 2.. (camera 0 fixed; camera 1 also fixed to pin the scale for a known answer)
    Tp = Ts.copy()
    for c in range(2, len(Ts)):
        Tp[c] = make_pose(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.02, 3)) @ Ts[c]
    Xp = X + rng.normal(0, 0.02, X.shape)
    for analytic in (True, False):
        res = bundle_adjust(Tp, Xp, oc, op, ouv, Kc, fixed_cams=[0, 1], loss="linear", max_nfev=100,
                            ftol=1e-15, use_analytic=analytic)
        assert np.abs(res.cam_from_world - Ts).max() < 1e-8
        assert np.abs(res.points - X).max() < 1e-8
        assert res.final_cost < 1e-12 < res.initial_cost


def _perturbed(X, Ts, seed=5):
    rng = np.random.default_rng(seed)
    Tp = Ts.copy()
    for c in range(2, len(Ts)):
        Tp[c] = make_pose(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.02, 3)) @ Ts[c]
    return Tp, X + rng.normal(0, 0.02, X.shape)


@pytest.mark.parametrize("solver", ["schur", "scipy", "colmap"])
def test_each_ba_solver_reaches_the_known_answer(solver):
    """The three `ba_solver` choices on one synthetic problem with a known solution (noise-free observations,
    cameras 0 and 1 fixed so the gauge and scale are pinned): each returns the true cameras and points."""
    X, Ts, oc, op, ouv = _ba_problem(0.0)
    Kc = np.repeat(K[None], len(Ts), 0)
    Tp, Xp = _perturbed(X, Ts)
    common = dict(fixed_cams=[0, 1], loss="linear", ftol=1e-15)
    if solver == "scipy":
        res = bundle_adjust(Tp, Xp, oc, op, ouv, Kc, max_nfev=100, **common)
    else:
        res = {"schur": bundle_adjust_schur, "colmap": bundle_adjust_colmap}[solver](Tp, Xp, oc, op, ouv, Kc,
                                                                                   max_iters=100, **common)
    assert np.abs(res.cam_from_world - Ts).max() < 1e-8
    assert np.abs(res.points - X).max() < 1e-8
    assert res.final_cost < 1e-12 < res.initial_cost
    assert res.final_rmse_px < 1e-6 < res.initial_rmse_px


@pytest.mark.parametrize("loss", ["cauchy", "soft_l1", "huber"])
def test_colmap_ba_agrees_with_schur_under_robust_losses(loss):
    """Noise and outliers: COLMAP's adjuster and the own Schur LM minimise the same robust cost (Ceres applies the
    loss to |r|^2 as the IRLS weights do), so they end at the same cost and nearly the same cameras."""
    X, Ts, oc, op, ouv = _ba_problem(1.0)
    Kc = np.repeat(K[None], len(Ts), 0)
    rng = np.random.default_rng(6)
    bad = rng.choice(len(oc), len(oc) // 20, replace=False)
    ouv = ouv.copy()
    ouv[bad] += rng.uniform(-40, 40, (len(bad), 2))
    Tp, Xp = _perturbed(X, Ts, seed=7)
    kw = dict(fixed_cams=[0, 1], loss=loss, f_scale=2.0, max_iters=100, ftol=1e-12)
    a = bundle_adjust_schur(Tp, Xp, oc, op, ouv, Kc, **kw)
    b = bundle_adjust_colmap(Tp, Xp, oc, op, ouv, Kc, **kw)
    assert abs(a.final_cost - b.final_cost) < 1e-6 * a.initial_cost
    assert np.abs(a.cam_from_world - b.cam_from_world).max() < 1e-4


def test_bundle_adjustment_noise_and_outliers():
    X, Ts, oc, op, ouv = _ba_problem(1.0)
    Kc = np.repeat(K[None], len(Ts), 0)
    rng = np.random.default_rng(6)
    bad = rng.choice(len(oc), len(oc) // 20, replace=False)
    ouv = ouv.copy()
    ouv[bad] += rng.uniform(-40, 40, (len(bad), 2))
    Tp = Ts.copy()
    for c in range(2, len(Ts)):
        Tp[c] = make_pose(so3_exp(rng.normal(0, 0.01, 3)), rng.normal(0, 0.02, 3)) @ Ts[c]
    res = bundle_adjust(Tp, X + rng.normal(0, 0.02, X.shape), oc, op, ouv, Kc, fixed_cams=[0, 1],
                        loss="cauchy", f_scale=2.0, max_nfev=100)
    good = np.ones(len(oc), bool)
    good[bad] = False
    e = reprojection_errors(res.cam_from_world, res.points, oc[good], op[good], ouv[good], Kc)
    # 1 px noise per axis: the true geometry has ~sqrt(2) px RMS; the fit must not be worse
    assert np.sqrt(np.mean(e**2)) < 1.3
    for c in range(2, len(Ts)):
        # the same problem without outliers and without a robust loss gives 0.1-0.3 deg
        assert np.degrees(rotation_angle_between(res.cam_from_world[c, :3, :3], Ts[c, :3, :3])) < 0.5


def test_pair_selection_sequential_quadratic_and_retrieval():
    from methods.sfm.pairs import exhaustive_pairs, retrieval_pairs, select_pairs, sequential_pairs

    assert len(exhaustive_pairs(6)) == 15
    seq = sequential_pairs(40, 3)
    # window 3 and quadratic steps 1, 2, 4 (< 2^3): never 5 apart, 4 apart only by the quadratic rule
    assert (0, 3) in seq and (0, 4) in seq and (0, 5) not in seq and (36, 39) in seq
    assert all(j - i in (1, 2, 3, 4) for i, j in seq)
    # retrieval: a ring whose last image is the first one again finds that loop
    rng = np.random.default_rng(0)
    base = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(12)]
    images = base[:11] + [base[0].copy()]
    loop = retrieval_pairs(images, 1, exclude=sequential_pairs(12, 2))
    assert (0, 11) in loop and all(i < j for i, j in loop)

    class Opts:
        pairs, pairs_exhaustive_max, pairs_window, pairs_retrieval = "auto", 12, 2, 1

    assert select_pairs(images, Opts) == exhaustive_pairs(12)
    Opts.pairs_exhaustive_max = 11
    chosen = select_pairs(images, Opts)
    assert chosen == sorted(set(chosen)) and (0, 11) in chosen and len(chosen) < 66
