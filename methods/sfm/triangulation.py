"""Triangulation: linear (DLT, multi-view, vectorised) and nonlinear (reprojection error, least_squares),
plus the triangulation angle used to drop points with no depth information.

Conventions: P (V, 3, 4) projection matrices K [R | t] of cam_from_world; uv (V, N, 2) pixels; points
(N, 3) in the world frame. Seed note (002): the DLT minimises an algebraic (L2 in the SVD sense) error of
A X = 0, not an "L1 distance"; the nonlinear step then minimises the geometric reprojection error.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares


def triangulate_linear(P: np.ndarray, uv: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
    """Multi-view DLT triangulation (Hartley & Zisserman 12.2), all points at once.

    P: (V, 3, 4); uv: (V, N, 2); visible: optional (V, N) bool (observations to use; >= 2 per point).
    Each P is divided by its Frobenius norm so that views weigh alike. Returns points (N, 3); points at infinity come back as NaN.
    """
    P = np.asarray(P, np.float64)
    uv = np.asarray(uv, np.float64)
    P = P / np.linalg.norm(P, axis=(1, 2), keepdims=True)
    # rows u P3 - P1 and v P3 - P2 for each view: (N, V, 2, 4)
    r1 = uv[..., 0:1] * P[:, None, 2, :] - P[:, None, 0, :]
    r2 = uv[..., 1:2] * P[:, None, 2, :] - P[:, None, 1, :]
    A = np.stack([r1, r2], 2)  # (V, N, 2, 4)
    if visible is not None:
        A = A * np.asarray(visible, bool)[:, :, None, None]
    A = np.moveaxis(A, 1, 0).reshape(uv.shape[1], -1, 4)  # (N, 2V, 4)
    # SVD, not eigh of A^T A: the normal equations square the condition number (pixels ~ 1e3)
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    Xh = Vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    X[np.abs(Xh[:, 3]) < 1e-12] = np.nan
    return X


def reprojection_residuals(P: np.ndarray, uv: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Pixel residuals projected - observed, (V, N, 2), for P (V, 3, 4), uv (V, N, 2), X (N, 3)."""
    Xh = np.concatenate([X, np.ones((len(X), 1))], 1)
    p = np.einsum("vij,nj->vni", P, Xh)
    return p[..., :2] / p[..., 2:3] - uv


def triangulate_nonlinear(
    P: np.ndarray, uv: np.ndarray, X0: np.ndarray, visible: np.ndarray | None = None,
    loss: str = "linear", f_scale: float = 1.0, max_nfev: int = 50,
) -> np.ndarray:
    """Refine points X0 (N, 3) by minimising the reprojection error over the views where visible (V, N),
    with scipy least_squares and an analytic, block-diagonal sparse Jacobian (points are independent).
    Points that are not finite in X0 are returned unchanged."""
    P = np.asarray(P, np.float64)
    uv = np.asarray(uv, np.float64)
    V, N = uv.shape[:2]
    vis = np.ones((V, N), bool) if visible is None else np.asarray(visible, bool)
    X0 = np.asarray(X0, np.float64)
    ok = np.all(np.isfinite(X0), 1) & (vis.sum(0) >= 2)
    out = X0.copy()
    if not np.any(ok):
        return out
    v_idx, n_idx = np.nonzero(vis[:, ok])
    pts = np.flatnonzero(ok)
    uv_obs = uv[v_idx, pts[n_idx]]
    Pv = P[v_idx]
    m = len(v_idx)
    rows = np.repeat(np.arange(2 * m), 3)
    cols = (3 * n_idx[:, None, None] + np.arange(3)[None, None, :]).repeat(2, 1).reshape(-1)

    def project(x):
        Xh = np.concatenate([x.reshape(-1, 3)[n_idx], np.ones((m, 1))], 1)
        p = np.einsum("mij,mj->mi", Pv, Xh)
        return p

    def fun(x):
        p = project(x)
        return (p[:, :2] / p[:, 2:3] - uv_obs).ravel()

    def jac(x):
        p = project(x)
        w = p[:, 2:3]
        q = p[:, :2] / w
        # d(p_k / w)/dX = (P_k - q_k P_3) / w  (k = 0, 1)
        J = (Pv[:, :2, :3] - q[:, :, None] * Pv[:, 2:3, :3]) / w[:, :, None]
        return sp.csr_matrix((J.ravel(), (rows, cols)), shape=(2 * m, 3 * len(pts)))

    res = least_squares(fun, X0[ok].ravel(), jac=jac, method="trf", loss=loss, f_scale=f_scale,
                        x_scale="jac", max_nfev=max_nfev, tr_solver="lsmr")
    out[ok] = res.x.reshape(-1, 3)
    return out


def triangulation_angles(centres: np.ndarray, X: np.ndarray, visible: np.ndarray | None = None) -> np.ndarray:
    """Largest angle [degrees] at each point between the rays to the cameras that see it.

    centres: (V, 3) camera centres; X: (N, 3); visible: (V, N). Returns (N,).
    """
    rays = X[None, :, :] - centres[:, None, :]
    rays = rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    V = len(centres)
    vis = np.ones((V, len(X)), bool) if visible is None else np.asarray(visible, bool)
    best = np.zeros(len(X))
    for a in range(V):
        for b in range(a + 1, V):
            both = vis[a] & vis[b]
            if not np.any(both):
                continue
            c = np.clip(np.sum(rays[a, both] * rays[b, both], -1), -1.0, 1.0)
            best[both] = np.maximum(best[both], np.degrees(np.arccos(c)))
    return best


def triangulate_linear_grouped(P_obs: np.ndarray, uv_obs: np.ndarray, group: np.ndarray, n_groups: int) -> np.ndarray:
    """Multi-view DLT for points with different numbers of views, all at once.

    P_obs: (M, 3, 4) projection matrix of each observation, uv_obs: (M, 2), group: (M,) point index in
    [0, n_groups). Missing views are zero rows of the padded system (they do not change its null vector).
    Returns (n_groups, 3); points with < 2 observations or at infinity are NaN.
    """
    P_obs = P_obs / np.linalg.norm(P_obs, axis=(1, 2), keepdims=True)
    order = np.argsort(group, kind="stable")
    g = group[order]
    counts = np.bincount(g, minlength=n_groups)
    start = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(g)) - start[g]
    vmax = int(counts.max()) if len(counts) else 0
    A = np.zeros((n_groups, 2 * max(vmax, 2), 4))
    Po = P_obs[order]
    uv = uv_obs[order]
    A[g, 2 * rank] = uv[:, 0:1] * Po[:, 2] - Po[:, 0]
    A[g, 2 * rank + 1] = uv[:, 1:2] * Po[:, 2] - Po[:, 1]
    _, _, Vt = np.linalg.svd(A, full_matrices=False)
    Xh = Vt[:, -1, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    X[(np.abs(Xh[:, 3]) < 1e-12) | (counts < 2)] = np.nan
    return X


def max_ray_angles_grouped(centres_obs: np.ndarray, X: np.ndarray, group: np.ndarray) -> np.ndarray:
    """Largest angle [degrees] between the viewing rays of each point; centres_obs (M, 3) the centre of the
    camera of each observation, X (G, 3), group (M,). Uses the two rays farthest apart from the mean ray
    (exact for 2 views, a tight lower bound otherwise)."""
    rays = X[group] - centres_obs
    rays /= np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-300)
    G = len(X)
    mean = np.zeros((G, 3))
    np.add.at(mean, group, rays)
    mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-300)
    cos_to_mean = np.sum(rays * mean[group], 1)
    # ray with the smallest cos to the mean, then the largest angle from that ray
    far = np.full(G, 2.0)
    np.minimum.at(far, group, cos_to_mean)
    is_far = cos_to_mean == far[group]
    far_ray = np.zeros((G, 3))
    far_ray[group[is_far]] = rays[is_far]
    c = np.full(G, 1.0)
    np.minimum.at(c, group, np.sum(rays * far_ray[group], 1))
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))
