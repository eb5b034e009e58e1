"""flow-essential: relative poses from the same dense flow as transnet, by essential-matrix RANSAC; same chaining.

Per pair (i, j): correspondences are sampled from the flow on a regular grid (methods.flow.dense.flow_correspondences),
normalised by each camera's K, and E is fitted by cv2.findEssentialMat (RANSAC or MAGSAC++, threshold in pixels
converted by the mean focal), then decomposed by cv2.recoverPose (cheirality test) into j_from_i with a unit-norm
translation (methods.flow.twoview.relative_pose_from_flow). We return i_from_j.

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
The run is deterministic and the seed changes nothing: OpenCV's RANSAC and MAGSAC seed their own generator per call.
Graph edge check (ChainOptions min_support): the epipolar support of each pair's flow under the same two-view fit that
gave its pose (methods.flow.twoview.epipolar_support, measured during the estimate and read back by
methods.flow.chain.support_from_estimate), so no second RANSAC runs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.core.method import Method, MethodResult, StageTimer
from harness.core.options import option
from harness.core.probe import NullProbe
from harness.core.recorder import NullRecorder
from methods.flow.chain import (ChainOptions, PairEstimate, chain_reference_needs, depth_consistent_scale,
                                run_flow_chain, support_from_estimate)
from methods.flow.twoview import ROBUST_METHODS, relative_pose_from_flow


@dataclass(frozen=True)
class FlowEssentialOptions(ChainOptions):
    """flow-essential's options: the chain's, and the two-view fit's."""

    # graph: trust the pairs' translation directions (~1 degree) over their median-depth lengths (~10 %);
    # held-out synthetic graph/sequential ATE 0.57 mean vs 0.65 with "vectors" (methods/transnet/README.md)
    translations: str = option("directions", "graph: how the centres are solved once the rotations are averaged: "
                               "vectors (c_j - c_i = R_i t_ij as given) or directions (lengths only a weak prior)",
                               choices=("vectors", "directions"))
    # the two-view fit predicts no uncertainty of its own, so its graph weights every kept edge alike
    edge_weights: str = option("auto", "graph: uniform (every kept edge alike), or auto (the same here: this "
                               "estimator predicts no uncertainty)", choices=("auto", "uniform"))
    grid_step: int = option(6, "correspondence grid spacing [px of the image]", minimum=1)
    threshold_px: float = option(1.0, "RANSAC inlier threshold on the epipolar error [px]", minimum=1e-6)
    robust: str = option("magsac", "robust estimator: ransac (cv2.RANSAC) or magsac (cv2.USAC_MAGSAC)",
                         choices=tuple(ROBUST_METHODS))
    confidence: float = option(0.999, "RANSAC confidence", minimum=0.0, maximum=1.0)
    min_inliers: int = option(30, "fewest inliers (and cheirality-passing points) for a pair to count", minimum=1)
    scale: str = option("depth", "how a pair's up-to-scale translation gets a length: depth, chain or unit "
                        "(see the module docstring)", choices=("depth", "chain", "unit"))
    log_matches: bool = option(False, "also log each pair's inlier correspondences (a subsample) as matches")


class FlowEssential(Method):
    name = "flow-essential"
    description = "essential matrix by RANSAC on correspondences sampled from dense flow; chained or pose graph"
    Options = FlowEssentialOptions
    presets = {
        "default": {},
        "graph": {"chain": "graph"},
        "test": {"chain": "graph", "flow_max_side": 128, "flow_epe": False},  # reduced run for tests
    }
    min_images = 2

    @classmethod
    def reference_needs(cls, options: FlowEssentialOptions) -> frozenset[str]:
        return chain_reference_needs(options)

    def run(self, inputs, recorder=None, probe=None) -> MethodResult:
        recorder = recorder or NullRecorder(self.name)
        probe = probe or NullProbe()
        opts = self.options
        timer = StageTimer()

        def estimate(pairs, flows) -> PairEstimate:
            rel = np.full((len(pairs), 4, 4), np.nan)
            weights = np.zeros(len(pairs))
            supports = np.zeros(len(pairs))
            n_inl = []
            for e, ((i, j), flow) in enumerate(zip(pairs, flows)):
                rel[e], n, matches, supports[e] = relative_pose_from_flow(
                    flow, inputs.K[i], inputs.K[j], grid_step=opts.grid_step, threshold_px=opts.threshold_px,
                    robust=opts.robust, confidence=opts.confidence, min_inliers=opts.min_inliers,
                    scale="unit" if opts.scale == "chain" else opts.scale)
                weights[e] = 1.0  # (support^2 weights were tried: they made the orbit graph worse)
                n_inl.append(n)
                if opts.log_matches and n:
                    from methods.sfm.visual import log_matches

                    recorder.set_frame(j)
                    sub = matches[:: max(1, len(matches) // 200)]
                    log_matches(recorder, i, j, inputs.images[i], inputs.images[j], sub[:, :2], sub[:, 2:], None,
                                stage="essential_inliers")
            stats = {"mean_inliers": float(np.mean(n_inl)) if n_inl else 0.0}
            if opts.scale == "chain":
                rel, scale_stats = depth_consistent_scale(pairs, flows, rel, inputs.K)
                stats.update(scale_stats)
            return PairEstimate(rel, weights, stats, support=supports)

        return run_flow_chain(inputs, recorder, probe, opts, estimate, timer, edge_check=support_from_estimate)
