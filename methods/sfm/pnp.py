"""Camera resection (PnP): linear 6-point DLT, DLT inside RANSAC, nonlinear refinement with a quaternion,
and an OpenCV solvePnPRansac option (SQPnP, EPnP, ...).

Conventions: points X (N, 3) world, uv (N, 2) pixels, K (3, 3); poses returned as cam_from_world (4, 4)
(x_cam = R X + t). Seed note (002): PnP "for n >= 3" holds for the P3P solvers; the linear DLT used here
(and in the seed) needs n >= 6 points not all on a plane.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from harness.core.geometry import hat, make_pose, project_rotation, quat_wxyz_from_rotation, rotation_from_quat_wxyz
from methods.sfm.errors import DegenerateError
from methods.sfm.ransac import ransac

# smallest / largest principal extent of the 3D points below which they count as planar for the DLT
_PLANAR_TOL = 1e-3


def _normalise_points3d(X: np.ndarray) -> tuple[np.ndarray, float]:
    mu = X.mean(0)
    s = np.sqrt(3.0) / max(np.mean(np.linalg.norm(X - mu, axis=1)), 1e-12)
    return mu, s


def _dlt_rows(Xn: np.ndarray, xn: np.ndarray) -> np.ndarray:
    """(..., N, 3) normalised points, (..., N, 2) normalised image coords -> design (..., 2N, 12)."""
    Xh = np.concatenate([Xn, np.ones(Xn.shape[:-1] + (1,))], -1)
    z = np.zeros_like(Xh)
    r1 = np.concatenate([Xh, z, -xn[..., 0:1] * Xh], -1)
    r2 = np.concatenate([z, Xh, -xn[..., 1:2] * Xh], -1)
    return np.concatenate([r1, r2], -2)


def _pose_from_dlt(M: np.ndarray, mu: np.ndarray, s: float) -> np.ndarray:
    """DLT solutions M (B, 3, 4) for x ~ M [s (X - mu); 1] -> proper cam_from_world (B, 4, 4)."""
    A = M[:, :, :3] * s
    b = M[:, :, 3] - np.einsum("bij,j->bi", A, mu)
    sign = np.sign(np.linalg.det(A))
    sign[sign == 0] = 1.0
    A = A * sign[:, None, None]
    b = b * sign[:, None]
    U, S, Vt = np.linalg.svd(A)
    R = project_rotation(A)
    lam = 1.0 / np.maximum(S.mean(1), 1e-300)
    return make_pose(R, b * lam[:, None])


def normalised_coords(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) -> normalised image coordinates K^-1 [u, v, 1] (N, 2)."""
    Kinv = np.linalg.inv(K)
    return uv @ Kinv[:2, :2].T + Kinv[:2, 2]


def pnp_linear(X: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Linear PnP (DLT on normalised coordinates, then the nearest rotation): cam_from_world (4, 4).

    X (N, 3), uv (N, 2), N >= 6. Raises DegenerateError for N < 6 or (near) planar points.
    """
    X = np.asarray(X, np.float64)
    uv = np.asarray(uv, np.float64)
    if len(X) < 6:
        raise DegenerateError(f"pnp_linear: need >= 6 points, got {len(X)}")
    ev = np.linalg.eigvalsh(np.cov((X - X.mean(0)).T))
    if ev[0] < (_PLANAR_TOL**2) * ev[2]:
        raise DegenerateError("pnp_linear: the 3D points are (nearly) coplanar; the 6-point DLT is degenerate")
    mu, s = _normalise_points3d(X)
    A = _dlt_rows(s * (X - mu), normalised_coords(uv, K))
    _, sv, Vt = np.linalg.svd(A, full_matrices=False)  # 2N >= 12 rows: the thin SVD has all 12 vectors
    if sv[10] < 1e-9 * sv[0]:
        raise DegenerateError("pnp_linear: design matrix rank < 11")
    return _pose_from_dlt(Vt[-1].reshape(1, 3, 4), mu, s)[0]


def reprojection_error_sq(cam_from_world: np.ndarray, X: np.ndarray, uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Squared reprojection errors [px^2]; cam_from_world (B, 4, 4) -> (B, N); points behind: inf."""
    p = np.einsum("bij,nj->bni", cam_from_world[:, :3, :3], X) + cam_from_world[:, None, :3, 3]
    z = p[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        q = p[..., :2] / z[..., None]
    pix = q @ K[:2, :2].T + K[:2, 2]
    e = np.sum((pix - uv) ** 2, -1)
    return np.where((z > 0) & np.isfinite(e), e, np.inf)


def pnp_ransac_linear(
    X: np.ndarray, uv: np.ndarray, K: np.ndarray, threshold_px: float = 4.0,
    rng: np.random.Generator | None = None, confidence: float = 0.999, max_iters: int = 5000,
) -> tuple[np.ndarray, np.ndarray]:
    """Linear 6-point PnP inside RANSAC (reprojection error < threshold_px, adaptive iteration count),
    then re-estimated on all inliers. Returns cam_from_world (4, 4) and inliers (N,) bool.
    Raises DegenerateError for N < 6, coplanar points or when no model gets 6 inliers."""
    rng = np.random.default_rng(0) if rng is None else rng
    X = np.asarray(X, np.float64)
    uv = np.asarray(uv, np.float64)
    n = len(X)
    if n < 6:
        raise DegenerateError(f"pnp_ransac_linear: need >= 6 points, got {n}")
    ev = np.linalg.eigvalsh(np.cov((X - X.mean(0)).T))
    if ev[0] < (_PLANAR_TOL**2) * ev[2]:
        raise DegenerateError("pnp_ransac_linear: the 3D points are (nearly) coplanar; the 6-point DLT is degenerate")
    mu, s = _normalise_points3d(X)
    Xn = s * (X - mu)
    xn = normalised_coords(uv, K)

    def fit(idx):
        A = _dlt_rows(Xn[idx], xn[idx])  # (B, 12, 12)
        _, sv, Vt = np.linalg.svd(A)
        T = _pose_from_dlt(Vt[:, -1].reshape(-1, 3, 4), mu, s)
        return T, (sv[:, 10] > 1e-9 * sv[:, 0]) & np.all(np.isfinite(T), axis=(1, 2))

    T, mask, _ = ransac(n, 6, fit, lambda T: reprojection_error_sq(T, X, uv, K), threshold_px**2, rng,
                        confidence, max_iters)
    if T is None or mask.sum() < 6:
        raise DegenerateError(f"pnp_ransac_linear: no pose with >= 6 inliers among {n} points")
    try:
        T2 = pnp_linear(X[mask], uv[mask], K)
        m2 = reprojection_error_sq(T2[None], X, uv, K)[0] < threshold_px**2
        if m2.sum() >= mask.sum():
            T, mask = T2, m2
    except DegenerateError:
        pass
    return T, mask


def pnp_nonlinear(
    X: np.ndarray, uv: np.ndarray, K: np.ndarray, cam_from_world0: np.ndarray,
    loss: str = "huber", f_scale: float = 2.0, max_nfev: int = 100,
) -> np.ndarray:
    """Refine cam_from_world (4, 4) by minimising the reprojection error, rotation as a quaternion
    (wxyz, normalised inside the residual so any 4-vector is a rotation, as the seed suggests) and the
    translation t. scipy least_squares (trf) with a robust loss. Returns cam_from_world (4, 4)."""
    X = np.asarray(X, np.float64)
    uv = np.asarray(uv, np.float64)
    x0 = np.concatenate([quat_wxyz_from_rotation(cam_from_world0[:3, :3]), cam_from_world0[:3, 3]])

    def fun(x):
        R = rotation_from_quat_wxyz(x[:4])
        p = X @ R.T + x[4:]
        q = p[:, :2] / p[:, 2:3]
        return (q @ K[:2, :2].T + K[:2, 2] - uv).ravel()

    def jac(x):
        # R(q) X = X + 2 w (v x X) + 2 v x (v x X) for the unit quaternion (w, v) = q / |q|; then the chain rule
        # through the normalisation and the pinhole projection (analytic: finite differences cost 7 residual
        # evaluations per step and were the mapper's second-largest cost)
        norm = np.linalg.norm(x[:4])
        qn = x[:4] / norm
        w, v = qn[0], qn[1:]
        p = X @ rotation_from_quat_wxyz(qn).T + x[4:]
        vxX = np.cross(v, X)
        d_w = 2.0 * vxX  # (N, 3)
        eye = np.eye(3)
        vX = X @ v
        # d(RX)/dv = -2 w [X]x + 2 ((v . X) I + v X^T - 2 X v^T), per point (N, 3, 3)
        d_v = (-2.0 * w * hat(X) + 2.0 * (vX[:, None, None] * eye + v[None, :, None] * X[:, None, :]
                                          - 2.0 * X[:, :, None] * v[None, None, :]))
        d_qn = np.concatenate([d_w[:, :, None], d_v], 2)  # (N, 3, 4)
        d_q = d_qn @ ((np.eye(4) - np.outer(qn, qn)) / norm)
        z = p[:, 2]
        Jp = np.zeros((len(X), 2, 3))  # d pixels / d p, K's skew included
        Jp[:, 0, 0] = K[0, 0] / z
        Jp[:, 0, 1] = K[0, 1] / z
        Jp[:, 1, 1] = K[1, 1] / z
        Jp[:, 0, 2] = -(K[0, 0] * p[:, 0] + K[0, 1] * p[:, 1]) / z**2
        Jp[:, 1, 2] = -K[1, 1] * p[:, 1] / z**2
        return np.concatenate([Jp @ d_q, Jp], 2).reshape(-1, 7)

    res = least_squares(fun, x0, jac=jac, method="trf", loss=loss, f_scale=f_scale, x_scale="jac",
                        max_nfev=max_nfev)
    return make_pose(rotation_from_quat_wxyz(res.x[:4]), res.x[4:])


def pnp_ransac_cv2(
    X: np.ndarray, uv: np.ndarray, K: np.ndarray, threshold_px: float = 4.0, confidence: float = 0.999,
    max_iters: int = 1000, flag: str = "sqpnp", order: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV solvePnPRansac with a minimal solver (`flag`: sqpnp, epnp, p3p, ap3p) and LM refinement on the
    inliers. Returns cam_from_world (4, 4) and inliers (N,). Raises DegenerateError when it fails.

    solvePnPRansac samples from a generator with a fixed seed; `order` (a permutation of the N points, e.g. from
    a seeded generator) is the order it sees the points in, which makes its samples depend on that seed."""
    import cv2

    flags = {"sqpnp": cv2.SOLVEPNP_SQPNP, "epnp": cv2.SOLVEPNP_EPNP, "p3p": cv2.SOLVEPNP_P3P,
             "ap3p": cv2.SOLVEPNP_AP3P}[flag]
    n = len(X)
    if n < 6:
        raise DegenerateError(f"pnp_ransac_cv2: need >= 6 points, got {n}")
    order = np.arange(n) if order is None else np.asarray(order)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        np.ascontiguousarray(X[order], np.float64), np.ascontiguousarray(uv[order], np.float64),
        np.asarray(K, np.float64), None, iterationsCount=max_iters, reprojectionError=threshold_px,
        confidence=confidence, flags=flags)
    if not ok or inl is None or len(inl) < 6:
        raise DegenerateError(f"pnp_ransac_cv2: no pose found among {n} points")
    mask = np.zeros(n, bool)
    mask[order[inl.ravel()]] = True
    rvec, tvec = cv2.solvePnPRefineLM(X[mask], uv[mask], np.asarray(K, np.float64), None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    T = make_pose(R, tvec.ravel())
    mask = reprojection_error_sq(T[None], X, uv, K)[0] < threshold_px**2
    return T, mask
