"""Two-view geometry on a dense flow field: the relative pose by essential-matrix RANSAC, and the epipolar support.

The bottom of the flow family: flow-essential's estimator is `relative_pose_from_flow`, and `EpipolarSupportCheck`
is the graph edge check that an estimator may hand to the chain (transnet does; methods.flow.chain never imports an
estimator). Both rest on one measure, `epipolar_support`.

Conventions: flow (H, W, 2) from image i to image j [px] (methods.flow.dense); K_i, K_j (3, 3) pixels; a pair's
relative pose is i_from_j (4, 4), the pose of camera j in camera i's frame (OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from harness.core.geometry import hat, make_pose
from methods.flow.dense import flow_correspondences

ROBUST_METHODS = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}
# the support band is this many RANSAC thresholds wide (4 px at the default 1 px threshold)
SUPPORT_BAND_THRESHOLDS = 4.0


def epipolar_support(x_i: np.ndarray, x_j: np.ndarray, j_from_i: np.ndarray, focal_px: float,
                     band_px: float) -> tuple[float, np.ndarray]:
    """How much of a pair's flow a rigid motion explains: the fraction of correspondences within band_px of their
    epipolar lines.

    x_i, x_j: (M, 2) normalised image coordinates (K^-1 applied) of all sampled correspondences; j_from_i (4, 4)
    the fitted motion (translation of any non-zero length); focal_px converts the normalised distances to pixels.
    Returns (support in [0, 1], (M,) bool within the band).

    Accurate flow puts ~90 % of its correspondences in a 4 px band; a flow that locked onto wrong matches (periodic
    texture, motion too large for DIS) leaves a minority. The RANSAC inlier ratio itself is a worse signal: at a
    1 px threshold it is low for good small-baseline pairs too.
    """
    E = hat(j_from_i[:3, 3]) @ j_from_i[:3, :3]
    xh_i = np.column_stack([x_i, np.ones(len(x_i))])
    xh_j = np.column_stack([x_j, np.ones(len(x_j))])
    line = xh_i @ E.T
    dist_px = np.abs(np.sum(xh_j * line, 1)) / np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-12) * focal_px
    band = dist_px < band_px
    return float(band.mean()) if len(band) else 0.0, band


def relative_pose_from_flow(
    flow: np.ndarray,
    K_i: np.ndarray,
    K_j: np.ndarray,
    *,
    grid_step: int = 6,
    threshold_px: float = 1.0,
    robust: str = "magsac",
    confidence: float = 0.999,
    min_inliers: int = 30,
    scale: str = "depth",
) -> tuple[np.ndarray, int, np.ndarray, float]:
    """Relative pose i_from_j (4, 4) of a pair from its flow i -> j (H, W, 2), or NaN (4, 4) on failure.

    Correspondences are sampled from the flow on a grid of `grid_step` px, normalised by each camera's K, and E is
    fitted by cv2.findEssentialMat (`robust`: "ransac" or "magsac" (USAC_MAGSAC), threshold in pixels converted by
    the mean focal), then decomposed by cv2.recoverPose (cheirality test). Translation length per `scale`:
    "depth": divided by the median depth in camera i of the band's correspondences triangulated at unit baseline
    (units of the median scene depth seen by camera i); "unit": length 1.
    Returns (i_from_j, n_inliers, inlier correspondences (M, 4) as [u_i, v_i, u_j, v_j], support: the fraction of
    all sampled correspondences within SUPPORT_BAND_THRESHOLDS x threshold_px of their epipolar lines,
    `epipolar_support`). Deterministic: OpenCV's RANSAC and MAGSAC seed their own generator on every call
    (cv2.setRNGSeed does not reach them), so a pair's fit depends on its flow alone.
    """
    fail = np.full((4, 4), np.nan), 0, np.zeros((0, 4)), 0.0
    uv_i, uv_j = flow_correspondences(flow, step=grid_step)
    if len(uv_i) < max(8, min_inliers):
        return fail
    x_i = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), K_i, None).reshape(-1, 2)
    x_j = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), K_j, None).reshape(-1, 2)
    f = 0.25 * (K_i[0, 0] + K_i[1, 1] + K_j[0, 0] + K_j[1, 1])
    E, mask = cv2.findEssentialMat(x_i, x_j, np.eye(3), method=ROBUST_METHODS[robust], prob=confidence,
                                   threshold=threshold_px / f)
    if E is None or E.shape != (3, 3) or mask is None:
        return fail
    inl = mask.ravel().astype(bool)
    if inl.sum() < min_inliers:
        return fail
    n_good, R, t, mask_pose = cv2.recoverPose(E, x_i[inl], x_j[inl], np.eye(3))
    if n_good < min_inliers:
        return fail
    good = np.flatnonzero(inl)[mask_pose.ravel() > 0]
    t = t.ravel() / max(np.linalg.norm(t), 1e-12)
    j_from_i = make_pose(R, t)
    # support of the fitted pose over ALL sampled correspondences, not only the RANSAC inliers
    support, band = epipolar_support(x_i, x_j, j_from_i, f, SUPPORT_BAND_THRESHOLDS * threshold_px)
    if scale == "depth":
        # The depth unit must be the median depth of the whole view, not of the RANSAC inliers: with small
        # baselines the inlier set is biased towards whichever depth layer fits best, which made the step
        # lengths wander by 2-3x. So every grid correspondence within the band is triangulated.
        P_i = np.hstack([np.eye(3), np.zeros((3, 1))])
        X = cv2.triangulatePoints(P_i, j_from_i[:3, :], x_i[band].T, x_j[band].T)
        z = X[2] / X[3]
        z = z[np.isfinite(z) & (z > 0)]
        if len(z) < min_inliers // 2:
            return fail
        j_from_i[:3, 3] /= float(np.median(z))
    i_from_j = np.linalg.inv(j_from_i)
    return i_from_j, int(len(good)), np.column_stack([uv_i[good], uv_j[good]]), support


@dataclass(frozen=True)
class EpipolarSupportCheck:
    """A graph edge check (methods.flow.chain.EdgeCheck): each pair's two-view epipolar support on its own flow.

    Fits the best rigid motion to the pair's flow (`relative_pose_from_flow` with these parameters, unit-length
    translation) and returns the fraction of the flow's correspondences within the support band of its epipolar
    lines; 0 where no fit exists. It judges the flow, not the estimator's pose: a pair whose flow failed (periodic
    texture, displacement too large for DIS) scores low whatever an estimator would make of it. Deterministic (see
    `relative_pose_from_flow`).
    """

    grid_step: int = 6
    threshold_px: float = 1.0
    robust: str = "magsac"
    confidence: float = 0.999
    min_inliers: int = 30

    def __call__(self, pairs, flows, K: np.ndarray, estimate=None) -> np.ndarray:
        """(E,) support of pairs E (i, j) with flows E (H, W, 2) and intrinsics K (N, 3, 3); `estimate` unused."""
        return np.array([relative_pose_from_flow(flow, K[i], K[j], grid_step=self.grid_step,
                                                 threshold_px=self.threshold_px, robust=self.robust,
                                                 confidence=self.confidence, min_inliers=self.min_inliers,
                                                 scale="unit")[3]
                         for (i, j), flow in zip(pairs, flows)], dtype=np.float64).reshape(len(pairs))
