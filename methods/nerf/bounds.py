"""Near/far depth bounds for space=ndc from the initial poses alone (no reference depths). Pure numpy, no I/O.

Two sources of 3D points, both in the initial poses' frame (so the bounds come out in that frame's arbitrary scale):
- the init run's sparse points (an sfm run's MethodResult.points, or "points" in the .npz beside its results JSON);
- dense flow between image pairs with a wide baseline, triangulated with the initial poses (any init with parallax,
  e.g. transnet's chain, which has no points).
The depths of those points in every camera that sees them give robust percentiles; margins widen them, because the
NDC sampler draws nothing in front of `near` and nothing behind `far`.

Conventions: world_from_cam (N, 4, 4) OpenCV; K (N, 3, 3) pixels of the images given; points (M, 3) world frame.
"""

from __future__ import annotations

import numpy as np

from harness.core.geometry import camera_centres, invert_pose, project, projection_matrix


def point_depths(points: np.ndarray, world_from_cam: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                 usable: np.ndarray | None = None) -> np.ndarray:
    """Depths (z in the camera frame) of points (M, 3) in every usable camera (N,) whose image (size_wh) they
    fall inside with z > 0; concatenated over cameras, (L,). Non-finite points are dropped."""
    points = np.asarray(points, np.float64)
    points = points[np.isfinite(points).all(1)]
    w, h = size_wh
    usable = np.ones(len(world_from_cam), bool) if usable is None else np.asarray(usable, bool)
    out = []
    for i in np.flatnonzero(usable):
        uv, z = project(K[i], invert_pose(world_from_cam[i]), points)
        inside = (z > 0) & np.isfinite(uv).all(1) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= w - 0.5) \
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= h - 0.5)
        out.append(z[inside])
    return np.concatenate(out) if out else np.zeros(0)


def bounds_from_depths(depths: np.ndarray, lo_percentile: float = 1.0, hi_percentile: float = 99.0,
                       near_margin: float = 0.8, far_margin: float = 1.25) -> tuple[float, float]:
    """(near, far) = (near_margin x the lo percentile, far_margin x the hi percentile) of positive finite depths (L,).

    Percentiles, not min/max: a few mistriangulated points (near-zero parallax, bad flow) would otherwise set them.
    Raises ValueError with fewer than 10 usable depths.
    """
    d = np.asarray(depths, np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if len(d) < 10:
        raise ValueError(f"only {len(d)} positive depths to bound")
    near = near_margin * float(np.percentile(d, lo_percentile))
    far = far_margin * float(np.percentile(d, hi_percentile))
    return near, max(far, 1.01 * near)


def wide_baseline_pairs(world_from_cam: np.ndarray, usable: np.ndarray, n_pairs: int = 8) -> list[tuple[int, int]]:
    """Up to n_pairs (i, j): i spread evenly over the usable cameras, j the usable camera farthest from i
    (the most parallax, which forward-facing captures with a small baseline need). Duplicates removed."""
    idx = np.flatnonzero(np.asarray(usable, bool))
    if len(idx) < 2:
        return []
    centres = camera_centres(world_from_cam[idx])
    picks = np.unique(np.round(np.linspace(0, len(idx) - 1, min(n_pairs, len(idx)))).astype(int))
    pairs = set()
    for a in picks:
        b = int(np.argmax(np.linalg.norm(centres - centres[a], axis=1)))
        if b != a:
            pairs.add((int(idx[min(a, b)]), int(idx[max(a, b)])))
    return sorted(pairs)


def triangulate_pair(uv_a: np.ndarray, uv_b: np.ndarray, K_a: np.ndarray, world_from_cam_a: np.ndarray,
                     K_b: np.ndarray, world_from_cam_b: np.ndarray, max_reproj_px: float = 2.0,
                     min_angle_deg: float = 0.5) -> np.ndarray:
    """Points (M', 3) triangulated (DLT) from correspondences uv_a, uv_b (M, 2) with the given poses, kept where
    both depths are positive, both reprojection errors are below max_reproj_px and the rays meet at an angle of at
    least min_angle_deg (smaller angles give depths dominated by noise)."""
    from methods.sfm.triangulation import reprojection_residuals, triangulate_linear

    P = np.stack([projection_matrix(K_a, invert_pose(world_from_cam_a)),
                  projection_matrix(K_b, invert_pose(world_from_cam_b))])
    uv = np.stack([uv_a, uv_b]).astype(np.float64)
    X = triangulate_linear(P, uv)
    ok = np.isfinite(X).all(1)
    X, uv = X[ok], uv[:, ok]
    res = np.linalg.norm(reprojection_residuals(P, uv, X), axis=-1).max(0)
    za = project(K_a, invert_pose(world_from_cam_a), X)[1]
    zb = project(K_b, invert_pose(world_from_cam_b), X)[1]
    ray_a = X - world_from_cam_a[:3, 3]
    ray_b = X - world_from_cam_b[:3, 3]
    cos = np.einsum("ni,ni->n", ray_a, ray_b) / np.maximum(
        np.linalg.norm(ray_a, axis=1) * np.linalg.norm(ray_b, axis=1), 1e-300)
    angle = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    keep = (za > 0) & (zb > 0) & (res < max_reproj_px) & (angle >= min_angle_deg)
    return X[keep]


def flow_points(images: list[np.ndarray], K: np.ndarray, world_from_cam: np.ndarray, usable: np.ndarray,
                n_pairs: int = 8, flow_max_side: int = 256, step: int = 4, max_reproj_px: float = 2.0,
                min_angle_deg: float = 0.5) -> np.ndarray:
    """Points (M, 3) from dense flow (methods.flow, DIS) on wide-baseline pairs, triangulated with the given poses.

    images: list of (H, W, 3) uint8 at the resolution of K. The flow runs at flow_max_side; max_reproj_px is in
    pixels of that resolution (so the check does not tighten with image size). Deterministic.
    """
    from methods.flow.dense import dense_flow, flow_correspondences

    h, w = images[0].shape[:2]
    f = min(1.0, flow_max_side / max(h, w)) if flow_max_side > 0 else 1.0
    tol = max_reproj_px / f
    out = [np.zeros((0, 3))]
    for i, j in wide_baseline_pairs(world_from_cam, usable, n_pairs):
        flow = dense_flow(images[i], images[j], {"flow_max_side": flow_max_side})
        uv_i, uv_j = flow_correspondences(flow, step=max(1, round(step / f)))
        if len(uv_i):
            out.append(triangulate_pair(uv_i, uv_j, K[i], world_from_cam[i], K[j], world_from_cam[j], tol,
                                        min_angle_deg))
    return np.concatenate(out)


def ndc_extent(world_from_cam: np.ndarray, K: np.ndarray, size_wh: tuple[int, int], ref_world_from_cam: np.ndarray,
               near: float, far: float) -> float:
    """How far (>= 1) the cameras' frusta reach past the reference camera's in NDC x, y: the max |x|, |y| of the
    NDC coordinates (reference camera, rays.ndc_from_points) of every camera's image corners at depths near and far.

    world_from_cam: (N, 4, 4), K: (N, 3, 3), size_wh of those K's images. A grid field clamps coordinates beyond
    [-1, 1] to its border, so without this the other cameras' outer pixels render stretched border texture that
    pulls their poses; dividing NDC x, y by the extent keeps every training ray inside the field.
    """
    w, h = size_wh
    corners = np.array([[-0.5, -0.5, 1.0], [w - 0.5, -0.5, 1.0], [-0.5, h - 0.5, 1.0], [w - 0.5, h - 0.5, 1.0]])
    ref_from_world = invert_pose(ref_world_from_cam)
    K_ref = K[0]
    extent = 1.0
    for T, Ki in zip(world_from_cam, K):
        dirs = corners @ np.linalg.inv(Ki).T  # (4, 3), unit camera depth
        for depth in (near, far if np.isfinite(far) else 1e6 * near):  # far = inf: the direction's limit
            p_world = dirs * depth @ T[:3, :3].T + T[:3, 3]
            p_ref = p_world @ ref_from_world[:3, :3].T + ref_from_world[:3, 3]
            z = np.maximum(p_ref[:, 2], 1e-9)
            x = np.abs(p_ref[:, 0] / z * 2.0 * K_ref[0, 0] / w)
            y = np.abs(p_ref[:, 1] / z * 2.0 * K_ref[1, 1] / h)
            extent = max(extent, float(x.max()), float(y.max()))
    return extent
