"""flow-essential: relative poses from the same dense flow as transnet, by essential-matrix RANSAC; same chaining.

Per pair (i, j): correspondences are sampled from the flow on a regular grid (methods.flow.flow_correspondences),
normalised by each camera's K, and E is fitted by cv2.findEssentialMat (RANSAC or MAGSAC++, threshold in pixels
converted by the mean focal), then decomposed by cv2.recoverPose (cheirality test) into j_from_i with a unit-norm
translation. We return i_from_j.

Scale (`scale`): an essential matrix fixes the translation only up to scale, so each pair's translation gets a length
by one of:
  "chain": scale from the chain (methods.flow.chain.depth_consistent_scale): each pair is triangulated at
           unit baseline, and the per-view median depths are linked across pairs (log-depth ratios of the same
           points, least squares over all pairs), so all steps share one unit, the median depth of view 0. This is
           monocular-VO scale propagation; it drifts slowly, and is not metric.
  "depth" (default): correspondences within the epipolar band are triangulated at unit baseline and the
           translation is divided by the median depth of those points in camera i, so |t| is in units of the median scene depth
           seen by camera i (the unit transnet predicts in). The chain then has a consistent scale as long as the
           median depth changes slowly along the sequence (true for forward-facing, orbit and walk trajectories);
           it is not metric, and the run's metrics align with Sim(3) anyway.
  "unit":  every step has length 1 (honest but wrong for uneven spacing; the graph then weights all edges alike).
Pairs with too few inliers or no valid decomposition fail (NaN); the chain steps over them with the identity.
In the graph, non-consecutive pairs whose flow has low epipolar support are dropped (CHAIN_DEFAULTS min_support).
"""

from __future__ import annotations

import cv2
import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import hat, make_pose
from harness.core.method import MethodResult, StageTimer
from methods.flow.dense import flow_correspondences
from methods.flow.chain import CHAIN_DEFAULTS, PairEstimate, depth_consistent_scale, run_flow_chain

_ROBUST = {"ransac": cv2.RANSAC, "magsac": cv2.USAC_MAGSAC}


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

    Returns (i_from_j, n_inliers, inlier correspondences (M, 4) as [u_i, v_i, u_j, v_j], support: the fraction of
    all sampled correspondences within 4 x threshold_px of their epipolar lines). Deterministic after
    cv2.setRNGSeed. Translation length per `scale` (see module docstring).
    """
    fail = np.full((4, 4), np.nan), 0, np.zeros((0, 4)), 0.0
    uv_i, uv_j = flow_correspondences(flow, step=grid_step)
    if len(uv_i) < max(8, min_inliers):
        return fail
    x_i = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), K_i, None).reshape(-1, 2)
    x_j = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), K_j, None).reshape(-1, 2)
    f = 0.25 * (K_i[0, 0] + K_i[1, 1] + K_j[0, 0] + K_j[1, 1])
    E, mask = cv2.findEssentialMat(x_i, x_j, np.eye(3), method=_ROBUST[robust], prob=confidence,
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
    # Support of the fitted pose over ALL sampled correspondences, within a loose band (4x the RANSAC threshold):
    # accurate flow puts ~90 % there; a flow that locked onto wrong matches (periodic texture, motion too large
    # for DIS) leaves a minority. The RANSAC inlier ratio itself is a worse signal: at a 1 px threshold it is
    # low for good small-baseline pairs too.
    E_fit = hat(t) @ R
    xh_i = np.column_stack([x_i, np.ones(len(x_i))])
    xh_j = np.column_stack([x_j, np.ones(len(x_j))])
    line = xh_i @ E_fit.T
    dist_px = np.abs(np.sum(xh_j * line, 1)) / np.maximum(np.hypot(line[:, 0], line[:, 1]), 1e-12) * f
    band = dist_px < 4.0 * threshold_px
    support = float(band.mean())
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


class FlowEssential:
    name = "flow-essential"
    description = "essential matrix by RANSAC on correspondences sampled from dense flow; chained or pose graph"
    presets = {
        "default": {
            **CHAIN_DEFAULTS,
            # graph: trust the pairs' translation directions (~1 degree) over their median-depth lengths (~10 %);
            # held-out synthetic graph/sequential ATE 0.57 mean vs 0.65 with "vectors" (methods/transnet/README.md)
            "translations": "directions",
            "grid_step": 6,  # correspondence grid spacing [px of the image]
            "threshold_px": 1.0,  # RANSAC inlier threshold on the epipolar error [px]
            "robust": "magsac",  # "ransac" | "magsac" (cv2.USAC_MAGSAC)
            "confidence": 0.999,
            "min_inliers": 30,
            "scale": "depth",  # "depth" | "chain" | "unit": how a pair's up-to-scale translation gets a length
            "log_matches": False,  # also log each pair's inlier correspondences (a subsample) as matches
        },
        "graph": {"chain": "graph"},
        "test": {"chain": "graph", "flow_max_side": 128, "flow_epe": False},  # reduced run for tests
    }

    def __init__(self, config: dict, device: str, seed: int) -> None:
        self.config = {**self.presets["default"], **config}
        self.device = device
        self.seed = seed
        if self.config["robust"] not in _ROBUST:
            raise HarnessError(f"robust: '{self.config['robust']}' is not one of {', '.join(_ROBUST)}")
        if self.config["scale"] not in ("chain", "depth", "unit"):
            raise HarnessError(f"scale: '{self.config['scale']}' is not one of chain, depth, unit")

    def run(self, scene, recorder) -> MethodResult:
        cfg = self.config
        timer = StageTimer()
        cv2.setRNGSeed(self.seed)

        def estimate(pairs, flows) -> PairEstimate:
            rel = np.full((len(pairs), 4, 4), np.nan)
            weights = np.zeros(len(pairs))
            supports = np.zeros(len(pairs))
            n_inl = []
            for e, ((i, j), flow) in enumerate(zip(pairs, flows)):
                rel[e], n, matches, ratio = relative_pose_from_flow(
                    flow, scene.K[i], scene.K[j], grid_step=int(cfg["grid_step"]),
                    threshold_px=float(cfg["threshold_px"]), robust=cfg["robust"],
                    confidence=float(cfg["confidence"]), min_inliers=int(cfg["min_inliers"]),
                    scale="unit" if cfg["scale"] == "chain" else cfg["scale"])
                supports[e] = ratio
                weights[e] = 1.0  # (support^2 weights were tried: they made the orbit graph worse)
                n_inl.append(n)
                if cfg["log_matches"] and n:
                    recorder.set_frame(j)
                    sub = matches[:: max(1, len(matches) // 200)]
                    recorder.log_matches(i, j, scene.images[i], scene.images[j], sub[:, :2], sub[:, 2:], None,
                                         stage="essential_inliers")
            w = weights
            stats = {"mean_inliers": float(np.mean(n_inl)) if n_inl else 0.0}
            if cfg["scale"] == "chain":
                rel, scale_stats = depth_consistent_scale(pairs, flows, rel, scene.K)
                stats.update(scale_stats)
            return PairEstimate(rel, w, stats, support=supports)

        return run_flow_chain(scene, recorder, cfg, estimate, timer)
