"""The pipeline shared by the flow-based relative-pose methods (transnet, flow-essential).

pairs -> dense flow per pair (methods/flow.py) -> relative pose per pair (the method's estimator) -> absolute poses by
sequential chaining or a windowed pose graph (methods/posegraph.py) -> MethodResult, with per-pair evaluation against
the reference poses when the scene has them, flow EPE when it has depth, and recording of every pair.

Conventions: a pair (i, j) with i < j carries `i_from_j` (4, 4), the pose of camera j in camera i's frame
(`world_from_cam[j] = world_from_cam[i] @ i_from_j`). Its translation is in units of the median scene depth seen by
camera i (both methods use that unit, so relative translations from different pairs are comparable and the chain
has a consistent, if approximate, scale; see `translation_unit` in the module docs of each method).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import invert_pose, rotation_angle, rotation_angle_between
from harness.core.method import MethodResult, StageTimer
from harness.core.metrics import translation_direction_error_deg
from methods.flow.dense import FLOW_DEFAULTS, dense_flow, endpoint_error, flow_config, gray_image
from methods.flow.posegraph import chain_poses, pose_graph, window_edges

CHAIN_DEFAULTS: dict = {
    "chain": "sequential",  # "sequential": the seed's chaining from one pose; "graph": windowed pose graph
    "window": 4,  # graph: every pair (i, j) with 0 < j - i <= window is an edge
    # graph: a non-consecutive pair is dropped when fewer than this fraction of its flow correspondences lie within
    # 4 px of the epipolar lines of the best rigid motion (an essential-matrix RANSAC fit, methods.flow.essential):
    # the flow itself failed there (periodic texture, displacement too large for DIS), whatever the estimator says.
    # Consecutive pairs are always kept, so the graph stays connected like the chain. 0: keep every pair.
    "min_support": 0.8,
    # graph: loop-closure candidates beyond the window. Every image is compared with all others on a small
    # thumbnail (zero-mean normalised cross-correlation, `loop_candidates`); its `loops` most similar images more
    # than `window` apart that look at least as alike as the scene's typical consecutive pair are flowed and
    # estimated like any edge, and kept only if they pass the same `min_support` check. Closes orbits (the last
    # view meets the first), which no window reaches. 0: no loop candidates.
    "loops": 2,
    # graph: how the centres are solved once the rotations are averaged. "vectors": c_j - c_i = R_i t_ij as given
    # (lengths trusted as much as directions); "directions": directions trusted, lengths only a weak prior of
    # weight `length_prior` (methods.flow.posegraph.solve_translations_directions), for estimators whose directions are
    # much better than their lengths (flow-essential: ~1 degree vs ~10 % from the median-depth unit).
    "translations": "vectors",
    "length_prior": 0.02,
    "anchor": "reference",  # first camera's pose: "reference" (the scene's first reference pose) or "identity"
    "flow_epe": True,  # measure flow end-point error against ground-truth flow where the scene has depth
    **FLOW_DEFAULTS,
}


@dataclass
class PairEstimate:
    """Relative poses for E pairs: i_from_j (E, 4, 4) (NaN rows: failed), weights (E,) for the graph, extras."""

    i_from_j: np.ndarray
    weights: np.ndarray
    stats: dict = field(default_factory=dict)
    support: np.ndarray | None = None  # (E,) epipolar support of each pair's flow, if the estimator computed it


def check_chain_config(config: dict) -> None:
    if config["chain"] not in ("sequential", "graph"):
        raise HarnessError(f"chain: '{config['chain']}' is not one of sequential, graph")
    if config["anchor"] not in ("reference", "identity"):
        raise HarnessError(f"anchor: '{config['anchor']}' is not one of reference, identity")
    if int(config["window"]) < 1:
        raise HarnessError(f"window: {config['window']} must be >= 1")
    if config["translations"] not in ("vectors", "directions"):
        raise HarnessError(f"translations: '{config['translations']}' is not one of vectors, directions")
    if int(config["loops"]) < 0:
        raise HarnessError(f"loops: {config['loops']} must be >= 0")
    try:
        flow_config(config)
    except ValueError as exc:
        raise HarnessError(str(exc)) from None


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


def flow_support(pairs, flows, K: np.ndarray) -> np.ndarray:
    """(E,) epipolar support of each pair's flow (see CHAIN_DEFAULTS["min_support"]); 0 where no fit exists."""
    from methods.flow.essential import relative_pose_from_flow

    return np.array([relative_pose_from_flow(f, K[i], K[j], scale="unit")[3] for (i, j), f in zip(pairs, flows)])


def _ground_truth_flow(scene, i: int, j: int):
    if scene.depth is None or scene.world_from_cam is None:
        return None
    from datasets.synthetic import gt_flow

    return gt_flow(scene, i, j)


def run_flow_chain(
    scene,
    recorder,
    config: dict,
    estimate: Callable[[list[tuple[int, int]], list[np.ndarray]], PairEstimate],
    timer: StageTimer,
) -> MethodResult:
    """Run the pipeline on `scene` with `estimate(pairs, flows) -> PairEstimate` (flows (H_i, W_i, 2) per pair)."""
    check_chain_config(config)
    n = scene.n_images
    if n < 2:
        return MethodResult(np.eye(4)[None].repeat(n, 0), np.ones(n, bool), time_s=timer.times)
    for i in range(1, n):
        if scene.images[i].shape != scene.images[0].shape:
            raise HarnessError(f"{scene.name}: images differ in size; flow methods need one image size")
    pairs = pairs_for(n, config["chain"], int(config["window"]))
    n_window_pairs = len(pairs)
    if config["chain"] == "graph" and int(config["loops"]) > 0:
        loops = loop_candidates(thumbnail_similarity(scene.images), int(config["window"]), int(config["loops"]))
        pairs = np.concatenate([pairs, loops]) if len(loops) else pairs
    is_loop = np.arange(len(pairs)) >= n_window_pairs
    has_ref = scene.world_from_cam is not None

    flows, epe = [], []
    with timer("flow"):
        for i, j in pairs:
            flows.append(dense_flow(scene.images[i], scene.images[j], config))
    if config["flow_epe"]:
        with timer("flow_epe"):
            for (i, j), flow in zip(pairs, flows):
                gt = _ground_truth_flow(scene, int(i), int(j))
                if gt is not None:
                    epe.append(endpoint_error(flow, gt[0], gt[1]))
    with timer("pose"):
        est = estimate([(int(i), int(j)) for i, j in pairs], flows)

    anchor_pose = scene.world_from_cam[0] if (has_ref and config["anchor"] == "reference") else np.eye(4)
    rel = est.i_from_j.copy()
    n_dropped = 0
    if config["chain"] == "graph" and float(config["min_support"]) > 0:
        with timer("edge_check"):
            support = est.support if est.support is not None else flow_support(pairs, flows, scene.K)
        drop = (pairs[:, 1] - pairs[:, 0] > 1) & ~(support >= float(config["min_support"]))
        rel[drop] = np.nan
        n_dropped = int(drop.sum())
    ok = np.isfinite(rel).reshape(len(rel), -1).all(1)
    with timer("chain"):
        if config["chain"] == "sequential":
            # a failed pair keeps the chain going with the identity step (a counted failure, not a break)
            steps = np.where(ok[:, None, None], rel, np.eye(4))
            world_from_cam = chain_poses(anchor_pose, steps)
            registered = np.ones(n, bool)
        else:
            prior = float(config["length_prior"]) if config["translations"] == "directions" else None
            world_from_cam, registered = pose_graph(n, pairs[ok], rel[ok], est.weights[ok], anchor=0,
                                                    anchor_world_from_cam=anchor_pose, length_prior_weight=prior)

    stats: dict = {"n_pairs": int(len(pairs)), "n_pairs_failed": int((~ok).sum()),
                   "n_pairs_dropped_support": n_dropped, "n_loop_candidates": int(is_loop.sum()),
                   "n_loop_edges": int((is_loop & ok).sum()), **est.stats}
    if epe:
        stats["flow_epe_mean_px"] = float(np.mean([e["epe_mean"] for e in epe]))
        stats["flow_epe_median_px"] = float(np.median([e["epe_median"] for e in epe]))
        stats["flow_outlier_3px"] = float(np.mean([e["outlier_3px"] for e in epe]))
    rot_err = tdir_err = None
    if has_ref:
        ref_rel = np.stack([invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j] for i, j in pairs])
        rot_err = np.full(len(pairs), np.nan)
        tdir_err = np.full(len(pairs), np.nan)
        # per-pair errors of what the estimator gave (also on pairs the support check dropped from the graph)
        raw = est.i_from_j
        ok_raw = np.isfinite(raw).reshape(len(raw), -1).all(1)
        rot_err[ok_raw] = np.degrees(rotation_angle_between(raw[ok_raw, :3, :3], ref_rel[ok_raw, :3, :3]))
        tdir_err[ok_raw] = translation_direction_error_deg(raw[ok_raw, :3, 3], ref_rel[ok_raw, :3, 3])
        consecutive = pairs[:, 1] == pairs[:, 0] + 1
        if (is_loop & ok).any():
            # the loop edges the graph used: a wrong closure shows up here as a large error
            stats["loop_rot_err_deg_max"] = float(np.nanmax(rot_err[is_loop & ok]))
        for tag, sel in (("", ok_raw), ("_consecutive", ok_raw & consecutive)):
            if sel.any():
                stats[f"pair_rot_err_deg_mean{tag}"] = float(np.nanmean(rot_err[sel]))
                stats[f"pair_rot_err_deg_median{tag}"] = float(np.nanmedian(rot_err[sel]))
                stats[f"pair_tdir_err_deg_mean{tag}"] = float(np.nanmean(tdir_err[sel]))
                stats[f"pair_tdir_err_deg_median{tag}"] = float(np.nanmedian(tdir_err[sel]))
        stats["pair_ref_rot_deg_mean"] = float(np.degrees(rotation_angle(ref_rel[:, :3, :3])).mean())

    _record(recorder, scene, pairs, flows, rel, ok, world_from_cam, registered, rot_err, tdir_err, epe)
    return MethodResult(world_from_cam, registered, stats=stats, time_s=timer.times)


def _record(recorder, scene, pairs, flows, rel, ok, world_from_cam, registered, rot_err, tdir_err, epe) -> None:
    """Each pair's flow and relative poses at frame j; the chained trajectory growing along `frame`."""
    n = scene.n_images
    sizes = [scene.image_size(k) for k in range(n)]
    has_ref = scene.world_from_cam is not None
    by_frame: dict[int, list[int]] = {}
    for e, (_, j) in enumerate(pairs):
        by_frame.setdefault(int(j), []).append(e)
    for k in range(n):
        recorder.set_frame(k)
        for e in by_frame.get(k, []):
            i, j = int(pairs[e][0]), int(pairs[e][1])
            recorder.log_flow(i, j, flows[e], image=scene.images[i])
            ref = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j] if has_ref else None
            msg = f"pair {i}->{j}: "
            if ok[e]:
                pred = rel[e]
                msg += (f"pred rot {np.degrees(rotation_angle(pred[:3, :3])):.2f} deg, "
                        f"t_ij {np.array2string(pred[:3, 3], precision=3)}")
                if j == i + 1:
                    recorder.log_scalar("pair/pred_rot_deg", float(np.degrees(rotation_angle(pred[:3, :3]))))
            else:
                msg += "failed"
            if has_ref:
                msg += (f"; ref rot {np.degrees(rotation_angle(ref[:3, :3])):.2f} deg, "
                        f"t_ij {np.array2string(ref[:3, 3], precision=3)}")
                if j == i + 1:
                    recorder.log_scalar("pair/ref_rot_deg", float(np.degrees(rotation_angle(ref[:3, :3]))))
                    if ok[e]:
                        recorder.log_scalar("pair/rot_err_deg", float(rot_err[e]))
                        recorder.log_scalar("pair/tdir_err_deg", float(tdir_err[e]))
            if j == i + 1:
                recorder.log_relative_pose(i, j, rel[e] if ok[e] else None, ref, scene.K[i], scene.K[j], sizes[j])
            recorder.log_text(msg)
        upto = registered & (np.arange(n) <= k)
        recorder.log_cameras(world_from_cam, scene.K, sizes, upto)
    if epe:
        recorder.log_text("flow EPE (mean over pairs) %.3f px" % float(np.mean([x["epe_mean"] for x in epe])))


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
