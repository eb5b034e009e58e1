"""The pipeline shared by the flow-based relative-pose methods (transnet, flow-essential): a chain or pose graph.

pairs -> dense flow per pair (methods.flow.dense) -> relative pose per pair (the estimator the method passes in) ->
the graph's edge check (also passed in, see `EdgeCheck`) -> absolute poses by sequential chaining or a windowed pose
graph (methods.flow.posegraph) -> MethodResult. Every pair's flow and estimate go to the run's probe (flow EPE,
relative-pose errors, scored against a reference this module never sees), and to the recording.

This module is generic: it knows no estimator and imports none (methods.flow.twoview, methods.flow.essential and
methods.transnet sit beside or above it). What an estimator gives it:
    estimate(pairs, flows) -> PairEstimate      the pairs' relative poses
    edge_check(pairs, flows, K, estimate) -> (E,) support in [0, 1] per pair, for chain=graph (see ChainOptions
                                                 min_support): e.g. methods.flow.twoview.EpipolarSupportCheck, or
                                                 `support_from_estimate` when the estimator's own fit measured it.

Edge weights in the graph (`edge_weights`): an estimator that predicts its own uncertainty (PairEstimate.log_var,
transnet's uncertainty head) gets each edge weighted by the inverse of its predicted variance, inflated where the
edge check's support is low (`uncertainty_edge_weights`); and a non-consecutive edge that disagrees with the chain's
composition over its span by more than `gate` predicted sigmas is dropped (`chain_consistency_gate`). With calibrated
variances the weighted graph is the least-squares combination of the chain's edges and more, so extra edges only
add information; an edge the network got badly wrong while claiming confidence disagrees with the chain and is
gated; where the network claims too little uncertainty everywhere, the gate drops edges and the graph falls back
towards the chain.

Conventions: a pair (i, j) with i < j carries `i_from_j` (4, 4), the pose of camera j in camera i's frame
(`world_from_cam[j] = world_from_cam[i] @ i_from_j`). Its translation is in units of the median scene depth seen by
camera i (both methods use that unit, so relative translations from different pairs are comparable and the chain
has a consistent, if approximate, scale; see `translation_unit` in the module docs of each method).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import invert_pose, rotation_angle, rotation_angle_between
from harness.core.metrics import translation_direction_error_deg
from harness.core.method import MethodResult, StageTimer
from harness.core.options import option
from harness.core.scene import Inputs
from methods.flow.dense import FlowOptions, dense_flow, gray_image
from methods.flow.posegraph import chain_poses, pose_graph, window_edges
from methods.flow.visual import log_flow, log_pair


# the `chain` option's text and values, for estimators that give it another default (transnet: graph)
CHAIN_HELP = "sequential: the seed's chaining from one pose; graph: windowed pose graph"
CHAIN_CHOICES = ("sequential", "graph")


@dataclass(frozen=True)
class ChainOptions(FlowOptions):
    """Options of the chain / pose graph, shared by the flow methods (their Options subclass this)."""

    chain: str = option("sequential", CHAIN_HELP, choices=CHAIN_CHOICES)
    window: int = option(4, "graph: every pair (i, j) with 0 < j - i <= window is an edge", minimum=1)
    # A non-consecutive pair is dropped when its edge check (passed in by the estimator, see the module docstring)
    # gives it a support below this: with the two-view epipolar support, the fraction of its flow correspondences
    # within 4 px of the epipolar lines of the best rigid motion, low where the flow itself failed (periodic
    # texture, displacement too large for DIS) whatever the estimator says. Consecutive pairs are always kept, so
    # the graph stays connected like the chain.
    min_support: float = option(0.8, "graph: drop a non-consecutive pair whose edge-check support is below this "
                                "(0: keep every pair)", minimum=0.0, maximum=1.0)
    # Every image is compared with all others on a small thumbnail (zero-mean normalised cross-correlation,
    # `loop_candidates`); its `loops` most similar images more than `window` apart that look at least as alike as
    # the scene's typical consecutive pair are flowed and estimated like any edge, and kept only if they pass the
    # same edge check. Closes orbits (the last view meets the first), which no window reaches.
    loops: int = option(2, "graph: loop-closure candidates per image beyond the window (0: none)", minimum=0)
    # "directions" (methods.flow.posegraph.solve_translations_directions) is for estimators whose directions are
    # much better than their lengths (flow-essential: ~1 degree vs ~10 % from the median-depth unit).
    translations: str = option("vectors", "graph: how the centres are solved once the rotations are averaged: "
                               "vectors (c_j - c_i = R_i t_ij as given) or directions (lengths only a weak prior)",
                               choices=("vectors", "directions"))
    length_prior: float = option(0.02, "graph, translations=directions: weight of the length prior", minimum=0.0)
    edge_weights: str = option("auto", "graph: uncertainty (each edge by the estimator's predicted variance and its "
                               "flow support, with the chain-consistency gate), uniform (every kept edge alike), or "
                               "auto (uncertainty where the estimator predicts it)",
                               choices=("auto", "uncertainty", "uniform"))
    gate: float = option(3.0, "graph, uncertainty weights: drop a non-consecutive edge whose rotation or translation "
                         "direction disagrees with the chain's composition over its span by more than this many "
                         "predicted sigmas (0: no gate)", minimum=0.0)
    anchor: str = option("identity", "first camera's pose: identity, or reference (the scene's first reference "
                         "pose, the seed's one known pose; reads the reference)", choices=("identity", "reference"))
    flow_epe: bool = option(True, "hand every pair's flow to the run's probe, which scores its end-point error "
                            "where the scene has depth (evaluation, timed apart from the method)")


def chain_reference_needs(options: ChainOptions) -> frozenset[str]:
    """The reference the chain reads with these options: the first pose for anchor=reference, else none."""
    return frozenset({"first_pose"}) if options.anchor == "reference" else frozenset()


@dataclass
class PairEstimate:
    """Relative poses for E pairs: i_from_j (E, 4, 4) (NaN rows: failed), weights (E,) for the graph, extras.

    support: (E,) the epipolar support each pair's flow had in the estimator's own two-view fit, where its fit
    measures one (flow-essential); read only by the edge check `support_from_estimate`.
    log_var: (E, 2) the estimator's own prediction of log(expected squared error [rad^2]) of each pair's rotation
    and translation direction (transnet's uncertainty head), or None; read by the graph's uncertainty weights.
    """

    i_from_j: np.ndarray
    weights: np.ndarray
    stats: dict = field(default_factory=dict)
    support: np.ndarray | None = None
    log_var: np.ndarray | None = None


# The graph's edge check: (pairs E (i, j), flows E (H, W, 2), K (N, 3, 3), the estimate) -> (E,) support in [0, 1].
EdgeCheck = Callable[[list[tuple[int, int]], list[np.ndarray], np.ndarray, PairEstimate], np.ndarray]


def support_from_estimate(pairs, flows, K: np.ndarray, estimate: PairEstimate) -> np.ndarray:
    """Edge check for an estimator whose own two-view fit already measured each pair's support (PairEstimate.support)."""
    if estimate.support is None:
        raise ValueError("support_from_estimate: the estimator gave no support")
    return np.asarray(estimate.support, dtype=np.float64)


# support below this is treated as this when it inflates a variance (a consecutive edge is kept whatever its support)
MIN_SUPPORT_FACTOR = 0.1


def edge_variances(log_var: np.ndarray, support: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(var_rot, var_dir) (E,) [rad^2]: the predicted variances exp(log_var), divided by support^2 (support in [0, 1]
    from the edge check, floored at MIN_SUPPORT_FACTOR; None: 1), so a flow only partly explained by a rigid motion
    makes the pose from it count less."""
    var = np.exp(np.asarray(log_var, np.float64).reshape(-1, 2))
    factor = 1.0 if support is None else np.maximum(np.asarray(support, np.float64), MIN_SUPPORT_FACTOR) ** 2
    return var[:, 0] / factor, var[:, 1] / factor


def uncertainty_edge_weights(rel: np.ndarray, var_rot: np.ndarray, var_dir: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rotation weights, translation weights) (E,) for `pose_graph`, each normalised to median 1 over finite edges.

    Rotation: 1 / var_rot. Translation: the centre equation c_j - c_i = R_i t_ij has a residual of about
    |t_ij| x (direction error), and the length is no better known than the direction, so 1 / (|t_ij|^2 var_dir):
    longer edges, whose absolute error is larger, count less.
    """
    length2 = np.sum(np.asarray(rel, np.float64)[:, :3, 3] ** 2, axis=1)
    w_rot = 1.0 / np.maximum(var_rot, 1e-12)
    w_trans = 1.0 / np.maximum(length2 * var_dir, 1e-18)

    def normalised(w):
        ok = np.isfinite(w) & (w > 0)
        return np.where(ok, w / np.median(w[ok]), 0.0) if ok.any() else np.ones_like(w)

    return normalised(w_rot), normalised(w_trans)


def chain_consistency_gate(pairs: np.ndarray, rel: np.ndarray, var_rot: np.ndarray, var_dir: np.ndarray,
                           gate: float) -> np.ndarray:
    """(E,) bool: non-consecutive edges (i, j) that disagree with the chain's composition over their span.

    The chain's relative pose over (i, j) is the product of the consecutive steps k_from_(k+1), k = i..j-1. The
    edge and the composition are compared by the angle between their rotations and between their translation
    directions; each disagreement is tested against `gate` x its predicted sigma, the sum of the edge's variance and
    the chain's over the span (rotation: the steps' rotation variances add; direction: each step's direction
    variance weighted by (|t_k| / |t_span|)^2, plus the steps' rotation variances, which turn later steps). Edges
    spanning a failed consecutive pair (NaN) are not gated. Consecutive edges never are.
    """
    pairs = np.asarray(pairs, int).reshape(-1, 2)
    out = np.zeros(len(pairs), bool)
    if gate <= 0:
        return out
    step_of = {(int(i), int(j)): e for e, (i, j) in enumerate(pairs) if j == i + 1}
    for e, (i, j) in enumerate(pairs):
        if j - i < 2 or not np.isfinite(rel[e]).all():
            continue
        steps = [step_of.get((k, k + 1)) for k in range(i, j)]
        if any(s is None or not np.isfinite(rel[s]).all() for s in steps):
            continue
        composed = np.eye(4)
        for s in steps:
            composed = composed @ rel[s]
        span = np.linalg.norm(composed[:3, 3])
        rot_var = var_rot[e] + sum(var_rot[s] for s in steps)
        dir_var = var_dir[e] + sum((np.linalg.norm(rel[s][:3, 3]) / max(span, 1e-12)) ** 2 * var_dir[s]
                                   + var_rot[s] for s in steps)
        d_rot = float(rotation_angle_between(rel[e][None, :3, :3], composed[None, :3, :3])[0])
        d_dir = float(np.radians(translation_direction_error_deg(rel[e][None, :3, 3], composed[None, :3, 3])[0]))
        out[e] = d_rot ** 2 > gate ** 2 * rot_var or (np.isfinite(d_dir) and d_dir ** 2 > gate ** 2 * dir_var)
    return out


def pairs_for(n: int, chain: str, window: int) -> np.ndarray:
    """(E, 2) pairs: consecutive ones for the sequential chain, all within `window` for the graph."""
    return window_edges(n, 1 if chain == "sequential" else window)


def thumbnail_similarity(images: list[np.ndarray], size_wh: tuple[int, int] = (32, 24)) -> np.ndarray:
    """(N, N) zero-mean normalised cross-correlation of the images' gray thumbnails (area-downsampled to size_wh).

    A cheap global appearance descriptor (in the spirit of place-recognition retrieval, without a learned one):
    views of the same place from nearby poses correlate highly, views of different places hardly.
    """
    import cv2

    desc = []
    for image in images:
        t = cv2.resize(gray_image(image), size_wh, interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        t -= t.mean()
        desc.append(t / max(np.linalg.norm(t), 1e-12))
    desc = np.stack(desc)
    return desc @ desc.T


def loop_candidates(similarity: np.ndarray, window: int, per_image: int) -> np.ndarray:
    """(L, 2) pairs (i, j), i < j, j - i > window: candidate loop closures by appearance.

    similarity: (N, N) from `thumbnail_similarity`. For every image, its `per_image` most similar images more than
    `window` apart whose similarity is at least the 25th percentile of the consecutive pairs' (so they look as alike
    as neighbours typically do). Candidates still have to pass the geometric check of the caller.
    """
    n = len(similarity)
    if per_image <= 0 or n < window + 2:
        return np.zeros((0, 2), int)
    floor = float(np.percentile(np.diag(similarity, 1), 25))
    out = set()
    for i in range(n):
        far = np.flatnonzero(np.abs(np.arange(n) - i) > window)
        far = far[similarity[i, far] >= floor]
        for j in far[np.argsort(-similarity[i, far], kind="stable")[:per_image]]:
            out.add((min(i, int(j)), max(i, int(j))))
    return np.array(sorted(out), dtype=int).reshape(-1, 2)


def run_flow_chain(
    inputs: Inputs,
    recorder,
    probe,
    options: ChainOptions,
    estimate: Callable[[list[tuple[int, int]], list[np.ndarray]], PairEstimate],
    timer: StageTimer,
    edge_check: EdgeCheck | None = None,
) -> MethodResult:
    """Run the pipeline on `inputs` with `estimate(pairs, flows) -> PairEstimate` (flows (H_i, W_i, 2) per pair).

    edge_check: the graph's support check (see the module docstring); required for chain=graph with
    min_support > 0, unused otherwise. recorder: a RecorderLike; probe: a ProbeLike (each pair's flow if
    `flow_epe`, and each estimated relative pose, dropped ones included). Reads the reference only for
    anchor=reference (`chain_reference_needs`).
    """
    n = inputs.n_images
    for i in range(1, n):
        if inputs.images[i].shape != inputs.images[0].shape:
            raise HarnessError(f"{inputs.name}: images differ in size; flow methods need one image size")
    check_edges = options.chain == "graph" and options.min_support > 0
    if check_edges and edge_check is None:
        raise ValueError("run_flow_chain: chain=graph with min_support > 0 needs the estimator's edge_check")
    anchor_pose = inputs.reference.first_pose() if options.anchor == "reference" else np.eye(4)
    pairs = pairs_for(n, options.chain, options.window)
    n_window_pairs = len(pairs)
    if options.chain == "graph" and options.loops > 0:
        loops = loop_candidates(thumbnail_similarity(inputs.images), options.window, options.loops)
        pairs = np.concatenate([pairs, loops]) if len(loops) else pairs
    is_loop = np.arange(len(pairs)) >= n_window_pairs
    pair_list = [(int(i), int(j)) for i, j in pairs]

    with timer("flow"):
        flows = [dense_flow(inputs.images[i], inputs.images[j], options) for i, j in pair_list]
    with timer("pose"):
        est = estimate(pair_list, flows)

    rel = est.i_from_j.copy()
    n_dropped = n_gated = 0
    support = None
    if check_edges:
        with timer("edge_check"):
            support = np.asarray(edge_check(pair_list, flows, inputs.K, est), dtype=np.float64)
        drop = (pairs[:, 1] - pairs[:, 0] > 1) & ~(support >= options.min_support)
        rel[drop] = np.nan
        n_dropped = int(drop.sum())
    weighting = options.edge_weights
    if weighting == "auto":
        weighting = "uncertainty" if est.log_var is not None else "uniform"
    if options.chain == "graph" and weighting == "uncertainty" and est.log_var is None:
        raise HarnessError("edge_weights=uncertainty: this estimator predicts no uncertainty (use uniform or auto)")
    rot_weights, trans_weights = est.weights, None
    if options.chain == "graph" and weighting == "uncertainty":
        var_rot, var_dir = edge_variances(est.log_var, support)
        gated = chain_consistency_gate(pairs, rel, var_rot, var_dir, options.gate)
        rel[gated] = np.nan
        n_gated = int(gated.sum())
        w_rot, w_trans = uncertainty_edge_weights(rel, var_rot, var_dir)
        rot_weights, trans_weights = est.weights * w_rot, est.weights * w_trans
    ok = np.isfinite(rel).reshape(len(rel), -1).all(1)
    with timer("chain"):
        if options.chain == "sequential":
            # a failed pair keeps the chain going with the identity step (a counted failure, not a break)
            steps = np.where(ok[:, None, None], rel, np.eye(4))
            world_from_cam = chain_poses(anchor_pose, steps)
            registered = np.ones(n, bool)
        else:
            prior = options.length_prior if options.translations == "directions" else None
            world_from_cam, registered = pose_graph(
                n, pairs[ok], rel[ok], rot_weights[ok], anchor=0, anchor_world_from_cam=anchor_pose,
                length_prior_weight=prior, translation_weights=None if trans_weights is None else trans_weights[ok])

    stats: dict = {"n_pairs": int(len(pairs)), "n_pairs_failed": int((~ok).sum()),
                   "n_pairs_dropped_support": n_dropped, "n_pairs_gated": n_gated,
                   "edge_weights": weighting if options.chain == "graph" else "none (sequential)",
                   "n_loop_candidates": int(is_loop.sum()),
                   "n_loop_edges": int((is_loop & ok).sum()), **est.stats}
    _record(recorder, probe, inputs, options, pair_list, flows, est.i_from_j, rel, ok, world_from_cam, registered)
    return MethodResult(world_from_cam, registered, stats=stats, time_s=timer.times)


def _record(recorder, probe, inputs: Inputs, options: ChainOptions, pairs, flows, estimated, rel, ok,
            world_from_cam, registered) -> None:
    """Each pair at frame j: its flow, its estimate (to the probe, as the estimator gave it, dropped pairs included)
    and, for consecutive pairs, the relative pose the chain used (pair/ view); the trajectory growing along `frame`."""
    n = inputs.n_images
    sizes = inputs.sizes()
    by_frame: dict[int, list[int]] = {}
    for e, (_, j) in enumerate(pairs):
        by_frame.setdefault(j, []).append(e)
    for k in range(n):
        recorder.set_frame(k)
        for e in by_frame.get(k, []):
            i, j = pairs[e]
            log_flow(recorder, i, j, flows[e], image=inputs.images[i])
            if options.flow_epe:
                probe.flow(i, j, flows[e])
            probe.relative_pose(i, j, estimated[e])
            msg = f"pair {i}->{j}: "
            if ok[e]:
                pred_rot_deg = float(np.degrees(rotation_angle(rel[e][:3, :3])))
                msg += f"pred rot {pred_rot_deg:.2f} deg, t_ij {np.array2string(rel[e][:3, 3], precision=3)}"
                if j == i + 1:
                    recorder.log_scalar("pair/pred_rot_deg", pred_rot_deg)
            else:
                msg += "failed" if not np.isfinite(estimated[e]).all() else "dropped by the edge check"
            if j == i + 1:
                log_pair(recorder, i, j, rel[e] if ok[e] else None, inputs.K[i], inputs.K[j], sizes[j])
            recorder.log_text(msg)
        upto = registered & (np.arange(n) <= k)
        recorder.log_cameras(world_from_cam, inputs.K, sizes, upto)


def _pair_depths(flow: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, i_from_j: np.ndarray, grid_step: int,
                 max_reproj_px: float) -> tuple[float, float, int]:
    """Triangulate a flow's grid correspondences with the pair's pose at unit baseline.

    Returns (median z in camera i, median log(z_j / z_i), number of points used); NaN when fewer than 20 points
    lie in front of both cameras and reproject within max_reproj_px.
    """
    import cv2

    from methods.flow.dense import flow_correspondences

    uv_i, uv_j = flow_correspondences(flow, step=grid_step)
    if len(uv_i) < 20:
        return float("nan"), float("nan"), 0
    x_i = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), K_i, None).reshape(-1, 2)
    x_j = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), K_j, None).reshape(-1, 2)
    j_from_i = invert_pose(i_from_j)
    t = j_from_i[:3, 3]
    if not np.isfinite(t).all() or np.linalg.norm(t) < 1e-12:
        return float("nan"), float("nan"), 0
    j_from_i = j_from_i.copy()
    j_from_i[:3, 3] = t / np.linalg.norm(t)
    X = cv2.triangulatePoints(np.hstack([np.eye(3), np.zeros((3, 1))]), j_from_i[:3, :], x_i.T, x_j.T)
    X = (X[:3] / X[3]).T
    Xj = X @ j_from_i[:3, :3].T + j_from_i[:3, 3]
    z_i, z_j = X[:, 2], Xj[:, 2]
    f = 0.5 * (K_i[0, 0] + K_j[0, 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        err = np.maximum(np.linalg.norm(X[:, :2] / z_i[:, None] - x_i, axis=1),
                         np.linalg.norm(Xj[:, :2] / z_j[:, None] - x_j, axis=1)) * f
        ok = np.isfinite(err) & (z_i > 0) & (z_j > 0) & (err < max_reproj_px)
    if ok.sum() < 20:
        return float("nan"), float("nan"), int(ok.sum())
    return float(np.median(z_i[ok])), float(np.median(np.log(z_j[ok] / z_i[ok]))), int(ok.sum())


def depth_consistent_scale(pairs, flows, i_from_j: np.ndarray, K: np.ndarray, grid_step: int = 8,
                           max_reproj_px: float = 2.0) -> tuple[np.ndarray, dict]:
    """Give up-to-scale relative translations one consistent scale along the sequence ("scale from the chain").

    For each pair (i, j) the flow's correspondences are triangulated with the pair's rotation and translation
    direction at unit baseline: a_ij = median depth in camera i [baselines] and r_ij = median log(z_j / z_i) of the
    same points. With D_k the (unknown) median scene depth of view k, the baseline is |t_ij| = D_i / a_ij and
    log D_j - log D_i = r_ij; the log D are solved by least squares over all pairs with log D_0 = 0 (so the unit is
    the median depth of view 0), the classic monocular-VO scale propagation. Views that no pair reaches keep D = 1.
    pairs: E (i, j); flows: E (H, W, 2); i_from_j (E, 4, 4); K (N, 3, 3). Returns (rescaled i_from_j, stats).
    Pairs whose triangulation fails keep their given translation.
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    rel = np.array(i_from_j, dtype=np.float64, copy=True)
    n = int(np.max(pairs)) + 1 if len(pairs) else 0
    a = np.full(len(pairs), np.nan)
    r = np.full(len(pairs), np.nan)
    for e, ((i, j), flow) in enumerate(zip(pairs, flows)):
        if np.isfinite(rel[e]).all():
            a[e], r[e], _ = _pair_depths(flow, K[i], K[j], rel[e], grid_step, max_reproj_px)
    good = np.isfinite(a) & np.isfinite(r) & (a > 0)
    log_d = np.zeros(n)
    if good.any() and n > 1:
        rows, cols, vals, rhs = [], [], [], []
        for q, e in enumerate(np.flatnonzero(good)):
            i, j = pairs[e]
            for node, sign in ((j, 1.0), (i, -1.0)):
                if node != 0:
                    rows.append(q), cols.append(node - 1), vals.append(sign)
            rhs.append(r[e])
        A = sp.csr_matrix((vals, (rows, cols)), shape=(len(rhs), n - 1))
        # a tiny ridge keeps unreached views at log D = 0 instead of making the system singular
        sol = spla.spsolve((A.T @ A + 1e-6 * sp.identity(n - 1)).tocsc(), A.T @ np.array(rhs))
        log_d[1:] = np.asarray(sol)
    for e in np.flatnonzero(good):
        i = pairs[e][0]
        t = rel[e, :3, 3]
        rel[e, :3, 3] = t / np.linalg.norm(t) * np.exp(log_d[i]) / a[e]
    return rel, {"scale_pairs_triangulated": int(good.sum()), "scale_depth_range": float(np.exp(np.ptp(log_d)))}
