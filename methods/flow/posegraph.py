"""Pose chaining and pose-graph optimisation from relative poses: rotation averaging, then translations.

Pure numpy/scipy, no I/O. Conventions:
- Absolute poses are `world_from_cam` (N, 4, 4) (OpenCV camera axes); `R_i` below is its rotation block, `c_i` its
  centre.
- An edge (i, j) carries the relative pose `i_from_j` (4, 4): the pose of camera j expressed in camera i's frame,
  so `world_from_cam[j] = world_from_cam[i] @ i_from_j`; its rotation is `R_ij = R_i^T R_j` and its translation
  `t_ij = R_i^T (c_j - c_i)` (the centre of j in camera i's frame).
- Translations are taken as given (with their magnitudes); a method whose relative translations are only known up to
  scale must give them a scale first (see methods/flow/essential.py and methods/transnet/method.py).

The graph solve is the usual two-step global approach (as in GLOMAP/Theia): robust rotation averaging (linear chordal
initialisation, then Gauss-Newton on the geodesic residuals with Cauchy IRLS weights), and then a linear least-squares
solve of the centres with the rotations fixed, `c_j - c_i = R_i t_ij`, again with IRLS weights. One camera anchors
the gauge (its pose is kept as given).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from harness.core.geometry import make_pose, project_rotation, so3_exp, so3_log


def chain_poses(anchor_world_from_cam: np.ndarray, i_from_j_steps: np.ndarray) -> np.ndarray:
    """Sequential chaining: world_from_cam[0] = anchor, world_from_cam[k+1] = world_from_cam[k] @ steps[k].

    anchor_world_from_cam: (4, 4); i_from_j_steps: (N-1, 4, 4) relative poses k_from_(k+1). Returns (N, 4, 4).
    """
    steps = np.asarray(i_from_j_steps, dtype=np.float64)
    out = np.empty((len(steps) + 1, 4, 4))
    out[0] = anchor_world_from_cam
    for k, step in enumerate(steps):
        out[k + 1] = out[k] @ step
    return out


def _connected_from(n: int, edges: np.ndarray, anchor: int) -> np.ndarray:
    adj: list[list[int]] = [[] for _ in range(n)]
    for i, j in edges:
        adj[i].append(j)
        adj[j].append(i)
    seen = np.zeros(n, bool)
    seen[anchor] = True
    queue = deque([anchor])
    while queue:
        a = queue.popleft()
        for b in adj[a]:
            if not seen[b]:
                seen[b] = True
                queue.append(b)
    return seen


def _cauchy_weights(residual_norm: np.ndarray, scale: float) -> np.ndarray:
    return 1.0 / (1.0 + (residual_norm / scale) ** 2)


def average_rotations(
    n: int,
    edges: np.ndarray,
    R_ij: np.ndarray,
    weights: np.ndarray | None = None,
    anchor: int = 0,
    anchor_R: np.ndarray | None = None,
    iterations: int = 20,
    robust_scale_rad: float = np.deg2rad(5.0),
) -> tuple[np.ndarray, np.ndarray]:
    """Absolute rotations R (N, 3, 3) (world_from_cam rotation blocks) from relative ones, R_j ~= R_i @ R_ij.

    edges: (E, 2) int pairs (i, j); R_ij: (E, 3, 3) rotations of i_from_j; weights: (E,) >= 0 (default 1).
    anchor: the camera whose rotation is fixed to anchor_R (default identity).
    Returns (R, connected): rotations of cameras not connected to the anchor are NaN and connected[k] is False.
    Noise-free, consistent input is recovered exactly (the chordal initialisation is then already exact).
    """
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    R_ij = np.asarray(R_ij, dtype=np.float64).reshape(-1, 3, 3)
    w_edge = np.ones(len(edges)) if weights is None else np.asarray(weights, np.float64)
    anchor_R = np.eye(3) if anchor_R is None else np.asarray(anchor_R, np.float64)
    connected = _connected_from(n, edges, anchor)
    R = np.full((n, 3, 3), np.nan)
    R[anchor] = anchor_R
    keep = connected[edges[:, 0]] & connected[edges[:, 1]] & (w_edge > 0)
    edges, R_ij, w_edge = edges[keep], R_ij[keep], w_edge[keep]
    free = [k for k in range(n) if connected[k] and k != anchor]
    if not free:
        return R, connected
    col = {k: c for c, k in enumerate(free)}
    m = len(free)

    # Chordal initialisation. Each row x (1, 3) of the absolute rotations satisfies x_j = x_i R_ij, i.e.
    # R_ij^T x_i^T - x_j^T = 0: one sparse linear system shared by the three rows.
    rows, cols, vals = [], [], []
    rhs = np.zeros((3 * len(edges), 3))
    for e, ((i, j), Rij, we) in enumerate(zip(edges, R_ij, w_edge)):
        s = np.sqrt(we)
        for a in range(3):
            r = 3 * e + a
            # equation component a: sum_b R_ij[b, a] x_i[b] - x_j[a] = 0
            for b in range(3):
                if i in col:
                    rows.append(r), cols.append(3 * col[i] + b), vals.append(s * Rij[b, a])
                else:
                    rhs[r] -= s * Rij[b, a] * anchor_R[:, b]
            if j in col:
                rows.append(r), cols.append(3 * col[j] + a), vals.append(-s)
            else:
                rhs[r] += s * anchor_R[:, a]
    A = sp.csr_matrix((vals, (rows, cols)), shape=(3 * len(edges), 3 * m))
    AtA = (A.T @ A).tocsc()
    sol = spla.spsolve(AtA, A.T @ rhs)  # (3m, 3): column c holds row c of every R
    sol = np.asarray(sol).reshape(m, 3, 3)  # [k, b, c] = R_k[c, b]
    for k, c in col.items():
        R[k] = project_rotation(np.swapaxes(sol[c], 0, 1))

    # Gauss-Newton on r_ij = log(R_ij^T R_i^T R_j) with right perturbations R_k <- R_k exp(d_k);
    # to first order r_ij ~= r0 + d_j - (R_i^T R_j)^T d_i.
    for _ in range(iterations):
        Q = np.swapaxes(R[edges[:, 0]], 1, 2) @ R[edges[:, 1]]
        r0 = so3_log(np.swapaxes(R_ij, 1, 2) @ Q)
        w = w_edge * _cauchy_weights(np.linalg.norm(r0, axis=1), robust_scale_rad)
        rows, cols, vals = [], [], []
        for e, (i, j) in enumerate(edges):
            s = np.sqrt(w[e])
            if j in col:
                for a in range(3):
                    rows.append(3 * e + a), cols.append(3 * col[j] + a), vals.append(s)
            if i in col:
                QT = Q[e].T
                for a in range(3):
                    for b in range(3):
                        rows.append(3 * e + a), cols.append(3 * col[i] + b), vals.append(-s * QT[a, b])
        J = sp.csr_matrix((vals, (rows, cols)), shape=(3 * len(edges), 3 * m))
        b_vec = -(np.sqrt(w)[:, None] * r0).ravel()
        JtJ = (J.T @ J).tocsc() + sp.identity(3 * m, format="csc") * 1e-9
        delta = np.asarray(spla.spsolve(JtJ, J.T @ b_vec)).reshape(m, 3)
        for k, c in col.items():
            R[k] = R[k] @ so3_exp(delta[c])
        if np.max(np.abs(delta)) < 1e-10:
            break
    return R, connected


def _centre_problem(R: np.ndarray, edges, t_ij, weights, anchor: int, anchor_centre, extra_keep=None):
    """The shared set-up of the centre solves: inputs as arrays, edges kept only where both rotations are finite,
    the weight is > 0 (and `extra_keep`, (E,) bool) and the edge is connected to the anchor.

    Returns (edges (E', 2), t_ij (E', 3), w_edge (E',), kept (E,) bool, anchor_centre (3,), c (N, 3) NaN but the
    anchor, col {camera: unknown index} of the free connected cameras, empty when there is nothing to solve).
    """
    n = len(R)
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    t_ij = np.asarray(t_ij, np.float64).reshape(-1, 3)
    w_edge = np.ones(len(edges)) if weights is None else np.asarray(weights, np.float64)
    anchor_centre = np.zeros(3) if anchor_centre is None else np.asarray(anchor_centre, np.float64)
    ok_rot = np.isfinite(R).all(axis=(1, 2))
    kept = ok_rot[edges[:, 0]] & ok_rot[edges[:, 1]] & (w_edge > 0)
    if extra_keep is not None:
        kept &= extra_keep
    connected = _connected_from(n, edges[kept], anchor)
    kept &= connected[edges[:, 0]]
    c = np.full((n, 3), np.nan)
    c[anchor] = anchor_centre
    free = [k for k in range(n) if connected[k] and k != anchor]
    col = {k: q for q, k in enumerate(free)}
    return edges[kept], t_ij[kept], w_edge[kept], kept, anchor_centre, c, col


def solve_translations(
    R: np.ndarray,
    edges: np.ndarray,
    t_ij: np.ndarray,
    weights: np.ndarray | None = None,
    anchor: int = 0,
    anchor_centre: np.ndarray | None = None,
    iterations: int = 5,
    robust_scale: float | None = None,
) -> np.ndarray:
    """Camera centres c (N, 3) from rotations R (N, 3, 3) and relative translations: c_j - c_i = R_i t_ij.

    edges: (E, 2); t_ij: (E, 3) centre of j in camera i's frame; weights (E,) >= 0. The anchor's centre is fixed.
    IRLS with Cauchy weights of scale `robust_scale` (default: 3x the median residual of the unweighted solve).
    Cameras with NaN rotation or no edge path to the anchor get NaN centres.
    """
    edges, t_ij, w_edge, _, anchor_centre, c, col = _centre_problem(R, edges, t_ij, weights, anchor, anchor_centre)
    if not col:
        return c
    m = len(col)
    d = np.einsum("eab,eb->ea", R[edges[:, 0]], t_ij)  # world-frame displacement c_j - c_i
    rows, cols, vals = [], [], []
    base = np.zeros((len(edges), 3))
    for e, (i, j) in enumerate(edges):
        if j in col:
            rows.append(e), cols.append(col[j]), vals.append(1.0)
        else:
            base[e] -= anchor_centre
        if i in col:
            rows.append(e), cols.append(col[i]), vals.append(-1.0)
        else:
            base[e] += anchor_centre
    A = sp.csr_matrix((vals, (rows, cols)), shape=(len(edges), m))
    rhs = d + base
    w = w_edge.copy()
    x = None
    for it in range(max(1, iterations)):
        W = sp.diags(w)
        x = np.asarray(spla.spsolve((A.T @ W @ A).tocsc() + sp.identity(m, format="csc") * 1e-12, A.T @ (W @ rhs)))
        x = x.reshape(m, 3)
        res = np.linalg.norm(A @ x - rhs, axis=1)
        scale = robust_scale if robust_scale is not None else max(3.0 * float(np.median(res)), 1e-9)
        w = w_edge * _cauchy_weights(res, scale)
    for k, q in col.items():
        c[k] = x[q]
    return c


def solve_translations_directions(
    R: np.ndarray,
    edges: np.ndarray,
    t_ij: np.ndarray,
    length_prior_weight: float = 0.02,
    weights: np.ndarray | None = None,
    anchor: int = 0,
    anchor_centre: np.ndarray | None = None,
    iterations: int = 5,
) -> np.ndarray:
    """Camera centres c (N, 3) from rotations and relative translations trusted for their *direction* first.

    Linear least squares over the centres and one length s_e per edge:
        c_j - c_i - s_e R_i t_ij / |t_ij| = 0            (3 rows per edge, weight w_e)
        length_prior_weight * (s_e - |t_ij|)^2            (the given length as a weak prior)
    Where the directions of a window of edges pin the shape (triangles of non-collinear centres), the lengths follow
    from them and the noisy given lengths barely matter; on (nearly) collinear stretches, where directions cannot
    fix the spacing, the length prior does. Cauchy IRLS on the direction rows (scale 3x their median residual).
    The weight is relative: direction residuals are in length units, so 0.02 trusts a direction about 7x more
    than a length (directions good to ~1 degree, lengths to ~10 %, as for flow-essential).
    """
    lengths = np.linalg.norm(np.asarray(t_ij, np.float64).reshape(-1, 3), axis=1)
    edges, t_ij, w_edge, kept, anchor_centre, c, col = _centre_problem(R, edges, t_ij, weights, anchor,
                                                                       anchor_centre, extra_keep=lengths > 1e-12)
    if not col:
        return c
    lengths = lengths[kept]
    m, E = len(col), len(edges)
    d = np.einsum("eab,eb->ea", R[edges[:, 0]], t_ij / lengths[:, None])
    rows, cols, vals = [], [], []
    rhs = np.zeros(3 * E + E)
    for e, (i, j) in enumerate(edges):
        for a in range(3):
            r = 3 * e + a
            if j in col:
                rows.append(r), cols.append(3 * col[j] + a), vals.append(1.0)
            else:
                rhs[r] -= anchor_centre[a]
            if i in col:
                rows.append(r), cols.append(3 * col[i] + a), vals.append(-1.0)
            else:
                rhs[r] += anchor_centre[a]
            rows.append(r), cols.append(3 * m + e), vals.append(-d[e, a])
        rows.append(3 * E + e), cols.append(3 * m + e), vals.append(1.0)
        rhs[3 * E + e] = lengths[e]
    A = sp.csr_matrix((vals, (rows, cols)), shape=(4 * E, 3 * m + E))
    w = w_edge.copy()
    x = None
    for _ in range(max(1, iterations)):
        row_w = np.concatenate([np.repeat(w, 3), length_prior_weight * w_edge])
        W = sp.diags(row_w)
        x = np.asarray(spla.spsolve((A.T @ W @ A).tocsc() + sp.identity(3 * m + E, format="csc") * 1e-12,
                                    A.T @ (W @ rhs)))
        res = np.linalg.norm((A @ x - rhs)[: 3 * E].reshape(E, 3), axis=1)
        w = w_edge * _cauchy_weights(res, max(3.0 * float(np.median(res)), 1e-9))
    xc = x[: 3 * m].reshape(m, 3)
    for k, q in col.items():
        c[k] = xc[q]
    return c


def pose_graph(
    n: int,
    edges: np.ndarray,
    i_from_j: np.ndarray,
    weights: np.ndarray | None = None,
    anchor: int = 0,
    anchor_world_from_cam: np.ndarray | None = None,
    robust_rot_deg: float = 5.0,
    length_prior_weight: float | None = None,
    translation_weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """world_from_cam (N, 4, 4) and registered (N,) bool from relative poses i_from_j (E, 4, 4) on edges (E, 2).

    Rotation averaging first (`average_rotations`), then centres (`solve_translations`); the anchor keeps
    `anchor_world_from_cam` (default identity). Unconnected cameras are NaN and not registered.
    length_prior_weight: None trusts the relative translations as vectors (`solve_translations`); a number trusts
    their directions and uses their lengths as a prior of that weight (`solve_translations_directions`).
    weights (E,) weight the edges in the rotation averaging, and in the centre solve unless translation_weights (E,)
    are given (an edge's rotation and translation may be known to different accuracies).
    """
    edges = np.asarray(edges, dtype=int).reshape(-1, 2)
    i_from_j = np.asarray(i_from_j, np.float64).reshape(-1, 4, 4)
    anchor_pose = np.eye(4) if anchor_world_from_cam is None else np.asarray(anchor_world_from_cam, np.float64)
    R, connected = average_rotations(n, edges, i_from_j[:, :3, :3], weights, anchor, anchor_pose[:3, :3],
                                     robust_scale_rad=np.deg2rad(robust_rot_deg))
    w_trans = weights if translation_weights is None else translation_weights
    if length_prior_weight is None:
        c = solve_translations(R, edges, i_from_j[:, :3, 3], w_trans, anchor, anchor_pose[:3, 3])
    else:
        c = solve_translations_directions(R, edges, i_from_j[:, :3, 3], length_prior_weight, w_trans, anchor,
                                          anchor_pose[:3, 3])
    registered = connected & np.isfinite(c).all(1)
    out = np.full((n, 4, 4), np.nan)
    out[registered] = make_pose(R[registered], c[registered])
    return out, registered


def window_edges(n: int, window: int) -> np.ndarray:
    """All pairs (i, j) with 0 < j - i <= window, (E, 2) int, ordered by i then j."""
    return np.array([(i, j) for i in range(n) for j in range(i + 1, min(n, i + window + 1))], dtype=int).reshape(-1, 2)
