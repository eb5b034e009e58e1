"""Sparse bundle adjustment over all cameras and points, three solvers of one problem: scipy least_squares
(analytic sparse Jacobian), this project's Levenberg-Marquardt with the Schur complement, and COLMAP's bundle
adjuster through pycolmap (the comparator).

Convention: cameras as cam_from_world (C, 4, 4), points (P, 3) world, observations as parallel arrays
obs_cam (M,), obs_point (M,), obs_uv (M, 2) pixels, K (C, 3, 3). The rotation of camera c is updated as
R_c = exp(delta_c) R0_c with delta_c in the parameter vector (no singularities, delta stays small), the
translation t_c directly. The Jacobian's sparsity is the visibility matrix: observation m touches the
6 parameters of camera obs_cam[m] and the 3 of point obs_point[m] only.

Gauge: the cameras in `fixed` are held constant (the first registered camera); the overall scale stays
free, which the trust region handles (seed 002 does not mention the gauge at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

from harness.core.geometry import _so3_left_jacobian, hat, make_pose, so3_exp


@dataclass
class BundleResult:
    cam_from_world: np.ndarray  # (C, 4, 4)
    points: np.ndarray  # (P, 3)
    initial_cost: float  # 0.5 * sum of robust-loss residuals, px^2
    final_cost: float
    initial_rmse_px: float
    final_rmse_px: float
    nfev: int


def _project(K: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """K (M, 3, 3), camera-frame points p (M, 3) -> pixels (M, 2), w (M,)."""
    h = np.einsum("mij,mj->mi", K, p)
    return h[:, :2] / h[:, 2:3], h[:, 2]


def reprojection_errors(cam_from_world, points, obs_cam, obs_point, obs_uv, K) -> np.ndarray:
    """Per-observation reprojection error [px] (M,)."""
    p = np.einsum("mij,mj->mi", cam_from_world[obs_cam, :3, :3], points[obs_point]) + cam_from_world[obs_cam, :3, 3]
    uv, _ = _project(K[obs_cam], p)
    return np.linalg.norm(uv - obs_uv, axis=1)


def bundle_adjust(
    cam_from_world: np.ndarray,
    points: np.ndarray,
    obs_cam: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    K: np.ndarray,
    fixed_cams: np.ndarray | list[int] = (0,),
    loss: str = "huber",
    f_scale: float = 1.0,
    max_nfev: int = 50,
    ftol: float = 1e-6,
    use_analytic: bool = True,
) -> BundleResult:
    """Jointly refine cameras and points by minimising the robust reprojection error.

    use_analytic False gives scipy the same sparsity (jac_sparsity = visibility pattern) and lets it take
    finite differences (the seed's approach; slower). Returns a BundleResult.
    """
    cam_from_world = np.asarray(cam_from_world, np.float64)
    points = np.asarray(points, np.float64)
    obs_cam = np.asarray(obs_cam, np.int64)
    obs_point = np.asarray(obs_point, np.int64)
    obs_uv = np.asarray(obs_uv, np.float64)
    C, P, M = len(cam_from_world), len(points), len(obs_cam)
    free = np.ones(C, bool)
    free[np.asarray(list(fixed_cams), np.int64)] = False
    cam_slot = -np.ones(C, np.int64)
    cam_slot[free] = np.arange(free.sum())
    n_cam_par = 6 * int(free.sum())
    R0 = cam_from_world[:, :3, :3]
    t0 = cam_from_world[:, :3, 3]
    Kobs = K[obs_cam]
    slot = cam_slot[obs_cam]
    obs_free = slot >= 0

    def unpack(x):
        cam = x[:n_cam_par].reshape(-1, 6)
        R = R0.copy()
        t = t0.copy()
        dR = so3_exp(cam[:, :3])
        R[free] = dR @ R0[free]
        t[free] = cam[:, 3:]
        return R, t, x[n_cam_par:].reshape(P, 3), cam[:, :3]

    def fun(x):
        R, t, X, _ = unpack(x)
        p = np.einsum("mij,mj->mi", R[obs_cam], X[obs_point]) + t[obs_cam]
        uv, _ = _project(Kobs, p)
        return (uv - obs_uv).ravel()

    # sparsity pattern (rows 2m, 2m+1): camera block (6) where free, point block (3)
    m_free = np.flatnonzero(obs_free)
    cam_cols = n_cam_par and (6 * slot[m_free][:, None] + np.arange(6))
    r_cam = np.repeat(2 * m_free[:, None] + np.arange(2), 6, axis=1)  # (Mf, 12)
    c_cam = np.tile(cam_cols, 2) if n_cam_par else np.zeros((0, 12), np.int64)
    pt_cols = n_cam_par + 3 * obs_point[:, None] + np.arange(3)
    r_pt = np.repeat(2 * np.arange(M)[:, None] + np.arange(2), 3, axis=1)  # (M, 6)
    c_pt = np.tile(pt_cols, 2)
    rows = np.concatenate([r_cam.ravel(), r_pt.ravel()])
    cols = np.concatenate([c_cam.ravel(), c_pt.ravel()])
    shape = (2 * M, n_cam_par + 3 * P)

    def jac(x):
        R, t, X, delta = unpack(x)
        p = np.einsum("mij,mj->mi", R[obs_cam], X[obs_point]) + t[obs_cam]
        uv, w = _project(Kobs, p)
        # d uv / d p = (K[:2] - uv K[2]) / w   (2, 3) per observation
        Jp = (Kobs[:, :2, :] - uv[:, :, None] * Kobs[:, 2:3, :]) / w[:, None, None]
        J_X = Jp @ R[obs_cam]  # (M, 2, 3)
        Jf = Jp[m_free]
        # d(exp(d) Y)/d d = -[exp(d) Y]x J_l(d), with exp(d) Y = p - t
        Jl = _so3_left_jacobian(delta)[slot[m_free]]
        J_rot = -Jf @ hat(p[m_free] - t[obs_cam[m_free]]) @ Jl
        J_cam = np.concatenate([J_rot, Jf], 2)  # (Mf, 2, 6)
        # row-major over (row, col) blocks to match rows/cols above
        vals = np.concatenate([J_cam.reshape(-1, 12).ravel(), J_X.reshape(-1, 6).ravel()])
        return sp.csr_matrix((vals, (rows, cols)), shape=shape)

    x0 = np.concatenate([np.concatenate([np.zeros((int(free.sum()), 3)), t0[free]], 1).ravel(), points.ravel()])
    r0 = fun(x0)
    kwargs = dict(method="trf", loss=loss, f_scale=f_scale, x_scale="jac", max_nfev=max_nfev, ftol=ftol,
                  xtol=1e-10, tr_solver="lsmr")
    if use_analytic:
        res = least_squares(fun, x0, jac=jac, **kwargs)
    else:
        sparsity = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=shape)
        res = least_squares(fun, x0, jac_sparsity=sparsity, **kwargs)
    R, t, X, _ = unpack(res.x)
    rho0 = _robust_cost(r0, loss, f_scale)
    return BundleResult(
        cam_from_world=make_pose(R, t), points=X, initial_cost=rho0, final_cost=float(res.cost),
        initial_rmse_px=float(np.sqrt(np.mean(np.sum(r0.reshape(-1, 2) ** 2, 1)))) if M else 0.0,
        final_rmse_px=float(np.sqrt(np.mean(np.sum(res.fun.reshape(-1, 2) ** 2, 1)))) if M else 0.0,
        nfev=int(res.nfev),
    )


def _robust_cost(r: np.ndarray, loss: str, f_scale: float) -> float:
    z = (r / f_scale) ** 2
    if loss == "linear":
        rho = z
    elif loss == "huber":
        rho = np.where(z <= 1, z, 2 * np.sqrt(z) - 1)
    elif loss == "soft_l1":
        rho = 2 * (np.sqrt(1 + z) - 1)
    elif loss == "cauchy":
        rho = np.log1p(z)
    else:
        rho = z
    return float(0.5 * f_scale**2 * np.sum(rho))


def _irls_weights(sq_norm: np.ndarray, loss: str, f_scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-observation robust cost rho (M,) [px^2, scaled like least_squares] and IRLS weight rho'(z)."""
    z = sq_norm / f_scale**2
    if loss == "linear":
        return z, np.ones_like(z)
    if loss == "huber":
        return np.where(z <= 1, z, 2 * np.sqrt(z) - 1), np.where(z <= 1, 1.0, 1.0 / np.sqrt(np.maximum(z, 1e-300)))
    if loss == "soft_l1":
        s = np.sqrt(1 + z)
        return 2 * (s - 1), 1.0 / s
    if loss == "cauchy":
        return np.log1p(z), 1.0 / (1 + z)
    raise ValueError(f"unknown loss {loss!r}")


class _ReducedCameraSystem:
    """Assembles sum_p W_cp V_p^-1 W_c'p^T, the point part of the Schur complement S = U - W V^-1 W^T, in one of
    two ways chosen by cost (both give the same matrix):

    blocks  per point, every pair (o, o') of its observations in free cameras gives the 6x6 block Y_o W_o'^T at
            (camera of o, camera of o'). S is symmetric (Y_o' W_o^T is the transpose), so each pair is formed once
            with the lower camera first and the pairs sorted by block once; a block is then one BLAS product of
            its pairs' Y and W laid side by side (6 x 3n each); sum_p L_p (L_p + 1) / 2 pairs (L_p: the point's
            free observations), gathered in chunks of blocks. Cheap when tracks are short (orbits, rings).
    dense   Y and W as dense (6C, 3P) matrices and one BLAS product: (6C)^2 3P multiply-adds whatever the
            visibility, so it wins only when the tracks are long (forward-facing scenes: each point in half the
            views) and the matrices are small (<= 1e7 entries).
    Measured on this machine: one block entry costs about as much as 25 dense multiply-adds.
    """

    DENSE_MAX_ENTRIES = 10_000_000
    DENSE_FLOPS_PER_BLOCK_ENTRY = 25.0
    CHUNK_BLOCKS = 256
    GEMM_MIN_PAIRS = 48  # mean pairs per block from which a BLAS product per block beats one vectorised reduction

    def __init__(self, cam_slot: np.ndarray, point: np.ndarray, n_cams: int, n_points: int) -> None:
        """cam_slot (Mf,): free-camera slot of each free observation; point (Mf,): its point."""
        self.n = 6 * n_cams
        self.n_cams = n_cams
        counts = np.bincount(point, minlength=n_points).astype(np.int64)
        n_pairs = int(np.sum(counts * (counts + 1) // 2))
        dense_flops = 2.0 * self.n**2 * 3 * n_points
        self.dense = (self.n * 3 * n_points <= self.DENSE_MAX_ENTRIES
                      and dense_flops <= self.DENSE_FLOPS_PER_BLOCK_ENTRY * 36 * n_pairs)
        if self.dense:
            self.rows = (6 * cam_slot[:, None, None] + np.arange(6)[None, :, None]).repeat(3, 2).ravel()
            self.cols = (3 * point[:, None, None] + np.arange(3)[None, None, :]).repeat(6, 1).ravel()
            self.shape = (self.n, 3 * n_points)
            return
        # pairs (o, o') of observations of the same point, o' at or after o in the point's group
        order = np.argsort(point, kind="stable")
        group_start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        rank = np.arange(len(order)) - group_start[point[order]]  # position of each sorted obs in its group
        reps = counts[point[order]] - rank  # partners at or after it
        first = np.repeat(np.arange(len(order)), reps)
        offset = np.arange(len(first)) - np.repeat(np.cumsum(reps) - reps, reps)
        a, b = order[first], order[first + offset]
        # the lower camera first (a point has one observation per camera, so c_a != c_b unless a == b)
        swap = cam_slot[a] > cam_slot[b]
        a, b = np.where(swap, b, a), np.where(swap, a, b)
        block = cam_slot[a] * n_cams + cam_slot[b]
        by_block = np.argsort(block, kind="stable")
        self.pair_a, self.pair_b, block = a[by_block], b[by_block], block[by_block]
        starts = np.flatnonzero(np.concatenate([[True], block[1:] != block[:-1]]))
        self.block_cams = (block[starts] // n_cams, block[starts] % n_cams)
        self.block_bounds = np.concatenate([starts, [len(block)]])  # pairs of block q: bounds[q]:bounds[q + 1]

    def assemble(self, Y: np.ndarray, W: np.ndarray) -> np.ndarray:
        """sum_p W_p V_p^-1 W_p^T as a dense (6C, 6C) matrix from Y = W V^-1 and W, both (Mf, 6, 3)."""
        if self.dense:
            Yd = np.zeros(self.shape)
            Yd[self.rows, self.cols] = Y.ravel()
            Wd = np.zeros(self.shape)
            Wd[self.rows, self.cols] = W.ravel()
            return Yd @ Wd.T
        cu, cv = self.block_cams
        sums = np.empty((len(cu), 6, 6))
        bounds = self.block_bounds
        # observations as (3, 6) row blocks: a gather then lays a block's pairs out as (3n, 6) without a copy
        Yt = np.ascontiguousarray(Y.transpose(0, 2, 1))
        Wt = np.ascontiguousarray(W.transpose(0, 2, 1))
        for k in range(0, len(cu), self.CHUNK_BLOCKS):
            k1 = min(k + self.CHUNK_BLOCKS, len(cu))
            lo, hi = bounds[k], bounds[k1]
            Ya = Yt[self.pair_a[lo:hi]].reshape(-1, 6)
            Wb = Wt[self.pair_b[lo:hi]].reshape(-1, 6)
            if hi - lo >= self.GEMM_MIN_PAIRS * (k1 - k):
                # large blocks (long tracks): one BLAS product (6 x 3n)(3n x 6) per block
                for q in range(k, k1):
                    s0, s1 = 3 * (bounds[q] - lo), 3 * (bounds[q + 1] - lo)
                    sums[q] = Ya[s0:s1].T @ Wb[s0:s1]
            else:
                # small blocks (short tracks): row outer products, summed per block by one reduction
                rows = Ya[:, :, None] * Wb[:, None, :]
                sums[k:k1] = np.add.reduceat(rows, 3 * (bounds[k:k1] - lo), axis=0)
        S = np.zeros((self.n_cams, 6, self.n_cams, 6))
        S[cu, :, cv, :] = sums
        off = cu != cv
        S[cv[off], :, cu[off], :] = sums[off].transpose(0, 2, 1)
        return S.reshape(self.n, self.n)


def bundle_adjust_schur(
    cam_from_world: np.ndarray,
    points: np.ndarray,
    obs_cam: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    K: np.ndarray,
    fixed_cams: np.ndarray | list[int] = (0,),
    loss: str = "soft_l1",
    f_scale: float = 1.0,
    max_iters: int = 50,
    ftol: float = 1e-6,
) -> BundleResult:
    """The same problem as `bundle_adjust`, solved by this project's Levenberg-Marquardt with the Schur
    complement on the camera block (dense (6C, 6C) reduced system assembled by `_ReducedCameraSystem`, 3x3 point
    blocks inverted in batch) and IRLS for the robust loss (weights rho'(|r|^2 / f^2) per observation, the
    residual's two coordinates together). Same parametrisation and gauge as `bundle_adjust`; much faster for
    these problems because it avoids scipy's iterative lsmr on a (2M, 6C + 3P) matrix."""
    cam_from_world = np.asarray(cam_from_world, np.float64)
    X = np.asarray(points, np.float64).copy()
    obs_cam = np.asarray(obs_cam, np.int64)
    obs_point = np.asarray(obs_point, np.int64)
    obs_uv = np.asarray(obs_uv, np.float64)
    C, P, M = len(cam_from_world), len(X), len(obs_cam)
    free = np.ones(C, bool)
    free[np.asarray(list(fixed_cams), np.int64)] = False
    slot = -np.ones(C, np.int64)
    slot[free] = np.arange(free.sum())
    nf = int(free.sum())
    R = cam_from_world[:, :3, :3].copy()
    t = cam_from_world[:, :3, 3].copy()
    Kobs = K[obs_cam]
    oslot = slot[obs_cam]
    f_idx = np.flatnonzero(oslot >= 0)
    f_slot, f_point = oslot[f_idx], obs_point[f_idx]
    # per-observation blocks -> per-point / per-camera sums by one sparse product
    sum_pt = sp.csr_matrix((np.ones(M), (obs_point, np.arange(M))), shape=(P, M))
    sum_pt_f = sp.csr_matrix((np.ones(len(f_idx)), (f_point, np.arange(len(f_idx)))), shape=(P, len(f_idx)))
    sum_cam = sp.csr_matrix((np.ones(len(f_idx)), (f_slot, np.arange(len(f_idx)))), shape=(nf, len(f_idx)))
    reduced = _ReducedCameraSystem(f_slot, f_point, nf, P) if nf else None
    diag6 = np.arange(6)

    def outer2(A, B):
        """sum_k A[:, k, :] outer B[:, k, :] for (M, 2, a), (M, 2, b) -> (M, a, b) (batched A^T B)."""
        return np.matmul(A.transpose(0, 2, 1), B)

    def residuals(R, t, X):
        p = np.einsum("mij,mj->mi", R[obs_cam], X[obs_point]) + t[obs_cam]
        h = np.einsum("mij,mj->mi", Kobs, p)
        uv = h[:, :2] / h[:, 2:3]
        return uv - obs_uv, p, uv, h[:, 2]

    def cost_of(r):
        rho, w = _irls_weights(np.sum(r**2, 1), loss, f_scale)
        return 0.5 * f_scale**2 * float(np.sum(rho)), w

    r, p, uv, wz = residuals(R, t, X)
    cost, w = cost_of(r)
    initial_cost = cost
    initial_rmse = float(np.sqrt(np.mean(np.sum(r**2, 1)))) if M else 0.0
    lam = 1e-3
    it = 0
    eye3 = np.eye(3)
    for it in range(1, max_iters + 1):
        Jp = (Kobs[:, :2, :] - uv[:, :, None] * Kobs[:, 2:3, :]) / wz[:, None, None]  # (M, 2, 3)
        JX = Jp @ R[obs_cam]
        JXw = JX * w[:, None, None]
        wr = w[:, None] * r
        V = (sum_pt @ outer2(JXw, JX).reshape(M, 9)).reshape(P, 3, 3)
        gp = sum_pt @ (JX[:, 0] * wr[:, 0:1] + JX[:, 1] * wr[:, 1:2])
        if nf:
            # left perturbation at delta = 0: d(exp(d) R X)/dd = -[R X]x
            Jpf = Jp[f_idx]
            Jcf = np.concatenate([-Jpf @ hat(p[f_idx] - t[obs_cam[f_idx]]), Jpf], 2)  # (Mf, 2, 6)
            Jcfw = Jcf * w[f_idx, None, None]
            U = (sum_cam @ outer2(Jcfw, Jcf).reshape(-1, 36)).reshape(nf, 6, 6)
            gc = sum_cam @ (Jcf[:, 0] * wr[f_idx, 0:1] + Jcf[:, 1] * wr[f_idx, 1:2])
            Wm = outer2(Jcfw, JX[f_idx])  # (Mf, 6, 3)
            U_diag = U[:, diag6, diag6]
        V_diag = np.einsum("pii->pi", V)
        improved = False
        converged = False
        for _ in range(10):
            Vinv = np.linalg.inv(V + lam * (V_diag[:, :, None] * eye3 + 1e-9 * eye3))
            if nf:
                Vo = Vinv[f_point]
                Y = Wm[:, :, 0, None] * Vo[:, None, 0, :]
                Y += Wm[:, :, 1, None] * Vo[:, None, 1, :]
                Y += Wm[:, :, 2, None] * Vo[:, None, 2, :]  # Y = W V^-1 per observation, (Mf, 6, 3)
                S = -reduced.assemble(Y, Wm)
                blocks = S.reshape(nf, 6, nf, 6)
                idx = np.arange(nf)
                blocks[idx, :, idx, :] += U
                blocks[idx, diag6[:, None], idx, diag6[:, None]] += lam * (U_diag.T + 1e-9)
                rhs = gc.ravel() - (sum_cam @ np.einsum("mij,mj->mi", Y, gp[f_point])).ravel()
                try:
                    dc = -np.linalg.solve(S, rhs).reshape(nf, 6)
                except np.linalg.LinAlgError:
                    lam *= 10
                    continue
                # dp = -V^-1 (gp + W^T dc)
                t_p = gp + sum_pt_f @ np.einsum("mij,mi->mj", Wm, dc[f_slot])
            else:
                dc = np.zeros((0, 6))
                t_p = gp
            dX = -(Vinv * t_p[:, None, :]).sum(2)
            R_new = R.copy()
            t_new = t.copy()
            R_new[free] = so3_exp(dc[:, :3]) @ R[free]
            t_new[free] = t[free] + dc[:, 3:]
            X_new = X + dX
            r_new, p_new, uv_new, wz_new = residuals(R_new, t_new, X_new)
            cost_new, w_new = cost_of(r_new)
            if np.isfinite(cost_new) and cost_new < cost:
                converged = (cost - cost_new) < ftol * cost
                R, t, X = R_new, t_new, X_new
                r, p, uv, wz, w = r_new, p_new, uv_new, wz_new, w_new
                cost = cost_new
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or converged:
            break
    final_rmse = float(np.sqrt(np.mean(np.sum(r**2, 1)))) if M else 0.0
    return BundleResult(make_pose(R, t), X, initial_cost, cost, initial_rmse, final_rmse, it)


# COLMAP's (Ceres') names for the robust losses; Ceres applies them to the squared norm of an observation's
# two-coordinate residual, as bundle_adjust_schur's IRLS weights do.
_COLMAP_LOSSES = {"linear": "TRIVIAL", "huber": "HUBER", "soft_l1": "SOFT_L1", "cauchy": "CAUCHY"}


def bundle_adjust_colmap(
    cam_from_world: np.ndarray,
    points: np.ndarray,
    obs_cam: np.ndarray,
    obs_point: np.ndarray,
    obs_uv: np.ndarray,
    K: np.ndarray,
    fixed_cams: np.ndarray | list[int] = (0,),
    loss: str = "soft_l1",
    f_scale: float = 1.0,
    max_iters: int = 50,
    ftol: float = 1e-6,
) -> BundleResult:
    """The same problem as `bundle_adjust`, solved by COLMAP's bundle adjuster (pycolmap, Ceres LM with its own
    Schur-complement solvers): a comparator for this project's solvers on identical input.

    The problem becomes a pycolmap.Reconstruction: one PINHOLE camera per view with its K held constant (the
    harness pixel convention is kept throughout; PINHOLE's projection is the same formula), one image with a
    trivial frame per camera, one 3D point per row of `points` with its observations as the track. The poses of
    `fixed_cams` are constant (the same gauge as the other solvers: the scale stays free). Costs are reported as
    by the other solvers (0.5 * sum of the robust loss of |r|^2, px^2)."""
    import pycolmap

    cam_from_world = np.asarray(cam_from_world, np.float64)
    points = np.asarray(points, np.float64)
    obs_cam = np.asarray(obs_cam, np.int64)
    obs_point = np.asarray(obs_point, np.int64)
    obs_uv = np.asarray(obs_uv, np.float64)
    C, P, M = len(cam_from_world), len(points), len(obs_cam)
    rec = pycolmap.Reconstruction()
    # each observation's index within its image's keypoint list
    order = np.argsort(obs_cam, kind="stable")
    counts = np.bincount(obs_cam, minlength=C)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    point2d_idx = np.empty(M, np.int64)
    point2d_idx[order] = np.arange(M) - starts[obs_cam[order]]
    for c in range(C):
        k = K[c]
        # the camera's size only bounds where COLMAP expects keypoints; it plays no part in the cost
        width = int(np.ceil(max(2 * k[0, 2] + 1, obs_uv[obs_cam == c, 0].max(initial=0) + 1)))
        height = int(np.ceil(max(2 * k[1, 2] + 1, obs_uv[obs_cam == c, 1].max(initial=0) + 1)))
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            camera_id=c + 1, model="PINHOLE", width=width, height=height,
            params=[k[0, 0], k[1, 1], k[0, 2], k[1, 2]]))
        image = pycolmap.Image(name=f"{c}", keypoints=obs_uv[order[starts[c]: starts[c] + counts[c]]],
                               camera_id=c + 1, image_id=c + 1)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(cam_from_world[c, :3, :4]))
    by_point = np.argsort(obs_point, kind="stable")
    p_counts = np.bincount(obs_point, minlength=P)
    p_starts = np.concatenate([[0], np.cumsum(p_counts)[:-1]])
    point_ids = np.zeros(P, np.int64)
    for p in range(P):
        obs = by_point[p_starts[p]: p_starts[p] + p_counts[p]]
        track = pycolmap.Track()
        for o in obs:
            track.add_element(int(obs_cam[o]) + 1, int(point2d_idx[o]))
        point_ids[p] = rec.add_point3D(points[p], track)
    config = pycolmap.BundleAdjustmentConfig()
    for c in range(C):
        config.add_image(c + 1)
        config.set_constant_cam_intrinsics(c + 1)
    for c in fixed_cams:
        config.set_constant_rig_from_world_pose(int(c) + 1)
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = False
    options.refine_principal_point = False
    options.refine_extra_params = False
    options.print_summary = False
    options.ceres.loss_function_type = getattr(pycolmap.LossFunctionType, _COLMAP_LOSSES[loss])
    options.ceres.loss_function_scale = float(f_scale)
    solver = options.ceres.solver_options
    solver.max_num_iterations = int(max_iters)
    solver.function_tolerance = float(ftol)
    solver.gradient_tolerance = 1e-10  # COLMAP's 1e-4 stops short of the known answers (1e-8 px residuals)
    solver.num_threads = 1  # like the project's solvers; Ceres' result does not depend on it
    r0 = obs_uv - _project(K[obs_cam], np.einsum("mij,mj->mi", cam_from_world[obs_cam, :3, :3], points[obs_point])
                           + cam_from_world[obs_cam, :3, 3])[0]
    summary = pycolmap.create_default_bundle_adjuster(options, config, rec).solve()
    if not summary.is_solution_usable():
        raise RuntimeError(f"COLMAP bundle adjustment: {summary.brief_report()}")
    out_T = np.stack([make_pose(*_rt(rec.image(c + 1).cam_from_world())) for c in range(C)]) if C else cam_from_world
    out_X = np.array([rec.point3D(int(i)).xyz for i in point_ids], np.float64).reshape(P, 3)
    r1 = reprojection_errors(out_T, out_X, obs_cam, obs_point, obs_uv, K)
    cost0, _ = _irls_weights(np.sum(r0**2, 1), loss, f_scale)
    cost1, _ = _irls_weights(r1**2, loss, f_scale)
    return BundleResult(
        out_T, out_X, 0.5 * f_scale**2 * float(np.sum(cost0)), 0.5 * f_scale**2 * float(np.sum(cost1)),
        float(np.sqrt(np.mean(np.sum(r0**2, 1)))) if M else 0.0, float(np.sqrt(np.mean(r1**2))) if M else 0.0,
        _ceres_iterations(summary))


def _ceres_iterations(summary) -> int:
    """LM iterations (successful and rejected steps) of a pycolmap bundle adjustment summary (0 if unknown)."""
    ceres = getattr(summary, "ceres_summary", None)
    return int(ceres.num_successful_steps + ceres.num_unsuccessful_steps) if ceres is not None else 0


def _rt(rigid) -> tuple[np.ndarray, np.ndarray]:
    m = np.asarray(rigid.matrix(), np.float64)
    return m[:, :3], m[:, 3]
