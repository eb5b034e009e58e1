"""Two-view epipolar geometry: normalised 8-point F, RANSAC F (Sampson distance), homography check,
E from F, the four (R, C) candidates and the cheirality check.

Conventions: pixel coordinates uv (N, 2), pixel-centre convention. F satisfies
[u_b, v_b, 1] F [u_a, v_a, 1]^T = 0 (as `harness.core.geometry.fundamental_from_poses`). Relative poses are
`b_from_a` (camera a at the origin): x_b = R x_a + t with t = -R C, C the centre of camera b in a's frame.

Seed notes (shared/seeds 001, 002), corrected here:
- 001 keeps "the F with the least residual error"; RANSAC keeps the F with the most inliers (002 is right).
  Here: most inliers, ties broken by the mean inlier Sampson error.
- 002 attributes singular values of E != (1, 1, 0) to "noise in K"; they come from noise in F (and an
  inexact K). Either way E is projected onto (1, 1, 0).
- 002's four candidates read C1..C4 = U(:,3) and R1 = R2. u3 (the left null vector of E) is the
  translation t of b_from_a, not the centre C: the candidates are R in {U W V^T, U W^T V^T}, t = +-u3,
  C = -R^T t (using C = u3 directly gives a wrong centre whenever R u3 != u3); where det(R) = -1, R and t
  change sign together.
- 002's cheirality condition r3 (X - C) > 0 must hold for both cameras (X_z > 0 in camera a as well).
- Neither seed treats degenerate input: all points on a plane or a pure rotation make the 8-point
  system rank 6 (a 3-parameter family of F); it is detected here and raised as DegenerateError.
"""

from __future__ import annotations

import numpy as np

from harness.core.geometry import hat, make_pose
from methods.sfm.errors import DegenerateError
from methods.sfm.ransac import ransac

# sigma_7 / sigma_1 of the normalised 8-point design matrix below which the null space is >= 2-dimensional
_RANK_TOL = 1e-9


def homogeneous(uv: np.ndarray) -> np.ndarray:
    """(..., 2) -> (..., 3) by appending ones."""
    uv = np.asarray(uv, dtype=np.float64)
    return np.concatenate([uv, np.ones(uv.shape[:-1] + (1,))], -1)


def hartley_normalisation(uv: np.ndarray) -> np.ndarray:
    """(3, 3) similarity T moving the centroid of uv (N, 2) to 0 and the mean distance to sqrt(2)."""
    mu = uv.mean(0)
    d = np.mean(np.linalg.norm(uv - mu, axis=1))
    s = np.sqrt(2.0) / max(d, 1e-12)
    return np.array([[s, 0.0, -s * mu[0]], [0.0, s, -s * mu[1]], [0.0, 0.0, 1.0]])


def _design_8point(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Rows of x_b^T F x_a = 0 in vec(F) (row-major): xa, xb (..., N, 3) -> (..., N, 9)."""
    return (xb[..., :, None] * xa[..., None, :]).reshape(xa.shape[:-1] + (9,))


def _rank2(F: np.ndarray) -> np.ndarray:
    U, s, Vt = np.linalg.svd(F)
    s[..., 2] = 0.0
    return U @ (s[..., :, None] * Vt)


def fundamental_8point(uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Normalised 8-point algorithm (Hartley 1997): F (3, 3), rank 2, unit Frobenius norm.

    uv_a, uv_b: (N, 2) matches, N >= 8. Raises DegenerateError for N < 8 or when the design matrix has a
    null space of dimension > 1 (all points on a plane, pure rotation, repeated points).
    """
    uv_a = np.asarray(uv_a, dtype=np.float64)
    uv_b = np.asarray(uv_b, dtype=np.float64)
    if len(uv_a) != len(uv_b):
        raise ValueError(f"fundamental_8point: {len(uv_a)} vs {len(uv_b)} points")
    if len(uv_a) < 8:
        raise DegenerateError(f"fundamental_8point: need >= 8 matches, got {len(uv_a)}")
    Ta, Tb = hartley_normalisation(uv_a), hartley_normalisation(uv_b)
    xa = homogeneous(uv_a) @ Ta.T
    xb = homogeneous(uv_b) @ Tb.T
    A = _design_8point(xa, xb)
    if len(A) < 9:  # pad so that the thin SVD still returns all 9 right singular vectors
        A = np.concatenate([A, np.zeros((9 - len(A), 9))])
    # thin SVD: full_matrices=True would build an N x N U
    _, s, Vt = np.linalg.svd(A, full_matrices=False)
    s_full = s
    if s_full[7] < _RANK_TOL * s_full[0]:
        raise DegenerateError(
            "fundamental_8point: design matrix rank < 8 (points on a plane, pure rotation or repeated points)"
        )
    F = _rank2(Vt[-1].reshape(3, 3))
    F = Tb.T @ F @ Ta
    return F / np.linalg.norm(F)


def sampson_distance_sq(F: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Squared Sampson distance [px^2] (first-order geometric error of the match to F).

    F: (3, 3) or (B, 3, 3); uv_a, uv_b: (N, 2). Returns (N,) or (B, N).
    """
    xa = homogeneous(uv_a)
    xb = homogeneous(uv_b)
    Fxa = np.matmul(F, xa.T)  # (..., 3, N) epipolar lines in b
    Ftxb = np.matmul(np.swapaxes(F, -1, -2), xb.T)  # lines in a
    num = np.sum(xb.T * Fxa, -2) ** 2
    den = Fxa[..., 0, :] ** 2 + Fxa[..., 1, :] ** 2 + Ftxb[..., 0, :] ** 2 + Ftxb[..., 1, :] ** 2
    return num / np.maximum(den, 1e-300)


def homography_dlt(uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Normalised DLT homography H (3, 3), uv_b ~ H uv_a, from N >= 4 matches (N, 2)."""
    if len(uv_a) < 4:
        raise DegenerateError(f"homography_dlt: need >= 4 matches, got {len(uv_a)}")
    Ta, Tb = hartley_normalisation(uv_a), hartley_normalisation(uv_b)
    H = _homography_batch((homogeneous(uv_a) @ Ta.T)[None], (homogeneous(uv_b) @ Tb.T)[None])[0]
    H = np.linalg.inv(Tb) @ H @ Ta
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def _homography_batch(xa: np.ndarray, xb: np.ndarray) -> np.ndarray:
    """Batched DLT on normalised homogeneous points (B, n, 3) -> H (B, 3, 3)."""
    B, n, _ = xa.shape
    z = np.zeros((B, n, 3))
    r1 = np.concatenate([z, -xb[..., 2:3] * xa, xb[..., 1:2] * xa], -1)
    r2 = np.concatenate([xb[..., 2:3] * xa, z, -xb[..., 0:1] * xa], -1)
    A = np.concatenate([r1, r2], 1)
    _, _, Vt = np.linalg.svd(A, full_matrices=A.shape[1] < 9)  # thin SVD unless the sample is minimal
    return Vt[:, -1].reshape(B, 3, 3)


def homography_transfer_error_sq(H: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Squared transfer error |uv_b - H(uv_a)|^2 [px^2]; H (B, 3, 3) -> (B, N)."""
    p = np.matmul(H, homogeneous(uv_a).T)  # (B, 3, N): batched matmul, far faster than einsum here
    with np.errstate(divide="ignore", invalid="ignore"):
        du = p[:, 0] / p[:, 2] - uv_b[:, 0]
        dv = p[:, 1] / p[:, 2] - uv_b[:, 1]
    e = du * du + dv * dv
    return np.where(np.isfinite(e), e, np.inf)


def ransac_homography(
    uv_a: np.ndarray, uv_b: np.ndarray, threshold_px: float, rng: np.random.Generator,
    confidence: float = 0.999, max_iters: int = 2000,
) -> tuple[np.ndarray | None, np.ndarray]:
    """RANSAC 4-point homography (transfer error). Returns (H or None, inlier mask (N,))."""
    uv_a = np.asarray(uv_a, np.float64)
    uv_b = np.asarray(uv_b, np.float64)
    n = len(uv_a)
    if n < 4:
        return None, np.zeros(n, bool)
    Ta, Tb = hartley_normalisation(uv_a), hartley_normalisation(uv_b)
    xa = homogeneous(uv_a) @ Ta.T
    xb = homogeneous(uv_b) @ Tb.T
    Tb_inv = np.linalg.inv(Tb)

    def fit(idx):
        Hn = _homography_batch(xa[idx], xb[idx])
        H = Tb_inv @ Hn @ Ta
        return H, np.all(np.isfinite(H), axis=(1, 2))

    H, mask, _ = ransac(n, 4, fit, lambda H: homography_transfer_error_sq(H, uv_a, uv_b),
                        threshold_px**2, rng, confidence, max_iters)
    return H, mask


def ransac_fundamental(
    uv_a: np.ndarray,
    uv_b: np.ndarray,
    threshold_px: float = 1.0,
    rng: np.random.Generator | None = None,
    confidence: float = 0.999,
    max_iters: int = 10000,
    max_h_ratio: float | None = 0.9,
) -> tuple[np.ndarray, np.ndarray]:
    """Normalised 8-point F inside RANSAC, inliers by Sampson distance < threshold_px.

    The iteration count adapts to the best inlier ratio w: log(1 - confidence) / log(1 - w^8). The
    winner is re-estimated on all its inliers (8-point again) and the inliers recomputed.
    uv_a, uv_b: (N, 2). Returns F (3, 3) and inliers (N,) bool.

    Raises DegenerateError if N < 8, if no sample gives a model with 8 inliers, or (max_h_ratio not None)
    if a homography explains at least max_h_ratio of the F inliers: a planar scene or a pure rotation,
    where F is not determined by the data.
    """
    rng = np.random.default_rng(0) if rng is None else rng
    uv_a = np.asarray(uv_a, np.float64)
    uv_b = np.asarray(uv_b, np.float64)
    n = len(uv_a)
    if n < 8:
        raise DegenerateError(f"ransac_fundamental: need >= 8 matches, got {n}")
    Ta, Tb = hartley_normalisation(uv_a), hartley_normalisation(uv_b)
    xa = homogeneous(uv_a) @ Ta.T
    xb = homogeneous(uv_b) @ Tb.T

    def fit(idx):
        A = _design_8point(xa[idx], xb[idx])  # (B, 8, 9)
        _, s, Vt = np.linalg.svd(A, full_matrices=True)
        F = _rank2(Vt[:, -1].reshape(-1, 3, 3))
        F = Tb.T @ F @ Ta
        # reject rank-deficient (degenerate) samples instead of scoring an arbitrary null vector
        return F, s[:, 7] > 1e-9 * s[:, 0]

    F, mask, _ = ransac(n, 8, fit, lambda F: sampson_distance_sq(F, uv_a, uv_b), threshold_px**2, rng,
                        confidence, max_iters)
    if F is None or mask.sum() < 8:
        raise DegenerateError(f"ransac_fundamental: no F with >= 8 inliers among {n} matches")
    for _ in range(2):  # refit on inliers; the inlier set may grow once
        try:
            F_ref = fundamental_8point(uv_a[mask], uv_b[mask])
        except DegenerateError:
            break
        mask_ref = sampson_distance_sq(F_ref, uv_a, uv_b) < threshold_px**2
        if mask_ref.sum() < mask.sum():
            break
        F, mask = F_ref, mask_ref
    if max_h_ratio is not None:
        ratio = homography_inlier_ratio(uv_a[mask], uv_b[mask], threshold_px, rng)
        if ratio >= max_h_ratio:
            raise DegenerateError(
                f"ransac_fundamental: a homography explains {ratio:.0%} of the F inliers (planar scene or pure rotation)"
            )
    return F / np.linalg.norm(F), mask


def homography_inlier_ratio(uv_a, uv_b, threshold_px: float, rng: np.random.Generator, max_iters: int = 256) -> float:
    """Fraction of the matches a RANSAC homography explains (near 1: plane or pure rotation).

    Only ratios near 1 matter, and then a random 4-sample is all-inlier with probability >= 0.9^4, so a
    few hundred samples suffice (more would only refine ratios that are low anyway)."""
    if len(uv_a) < 4:
        return 1.0
    _, mask = ransac_homography(uv_a, uv_b, threshold_px, rng, max_iters=max_iters)
    return float(mask.mean())


def essential_from_fundamental(F: np.ndarray, K_a: np.ndarray, K_b: np.ndarray) -> np.ndarray:
    """E = K_b^T F K_a projected onto the essential manifold (singular values (1, 1, 0))."""
    E = np.asarray(K_b).T @ F @ np.asarray(K_a)
    U, _, Vt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Vt


_W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def pose_candidates_from_essential(E: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The four (R, C) decompositions of E (Hartley & Zisserman 9.6.2).

    Returns R (4, 3, 3) and C (4, 3): camera b has cam_from_world [R | -R C] with camera a at the origin
    (b_from_a = [R | t], t = -R C = +-u3), |C| = 1. det(R) = +1 is enforced by flipping the sign of E's
    factorisation (R and t together).
    """
    U, _, Vt = np.linalg.svd(E)
    u3 = U[:, 2]
    Rs, Cs = [], []
    for R0 in (U @ _W @ Vt, U @ _W.T @ Vt):
        for t0 in (u3, -u3):
            R, t = R0, t0
            if np.linalg.det(R) < 0:
                R, t = -R, -t
            Rs.append(R)
            Cs.append(-R.T @ t)
    return np.stack(Rs), np.stack(Cs)


def b_from_a_from_RC(R: np.ndarray, C: np.ndarray) -> np.ndarray:
    """(4, 4) b_from_a = [R | -R C]."""
    return make_pose(R, -R @ C)


def essential_from_b_from_a(b_from_a: np.ndarray) -> np.ndarray:
    """E = [t]x R of a relative pose (4, 4)."""
    return hat(b_from_a[:3, 3]) @ b_from_a[:3, :3]


def disambiguate_pose(
    E: np.ndarray, uv_a: np.ndarray, uv_b: np.ndarray, K_a: np.ndarray, K_b: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cheirality check: triangulate (linear DLT) with each of the four candidates and keep the one with
    the most points in front of both cameras (z_a > 0 and r3 (X - C) > 0).

    Returns b_from_a (4, 4), points (N, 3) in camera a's frame (from the chosen candidate), and the mask
    (N,) of points in front of both cameras. Raises DegenerateError when no candidate has any point in
    front, or the best one does not clearly beat the runner-up (e.g. no baseline).
    """
    from methods.sfm.triangulation import triangulate_linear

    Rs, Cs = pose_candidates_from_essential(E)
    P_a = np.asarray(K_a) @ np.eye(3, 4)
    best = None
    counts = []
    for R, C in zip(Rs, Cs):
        T = b_from_a_from_RC(R, C)
        P_b = np.asarray(K_b) @ T[:3]
        X = triangulate_linear(np.stack([P_a, P_b]), np.stack([uv_a, uv_b]))
        front = (X[:, 2] > 0) & ((X - C) @ R[2] > 0)
        counts.append(int(front.sum()))
        if best is None or counts[-1] > best[0]:
            best = (counts[-1], T, X, front)
    order = sorted(counts, reverse=True)
    if order[0] == 0:
        raise DegenerateError("disambiguate_pose: no candidate puts any point in front of both cameras")
    if order[1] > 0.5 * order[0] and order[0] < 0.99 * len(uv_a):
        raise DegenerateError(f"disambiguate_pose: ambiguous cheirality ({order[0]} vs {order[1]} points in front)")
    return best[1], best[2], best[3]
