"""Training pairs for TransformationNet: synthetic scenes generated on the fly (exact relative poses), their flows and
labels, and the seed's augmentations done exactly on the flow field.

Scenes come from the procedural generator (datasets.synthetic), the photographic planes (methods/transnet/photo.py)
or real LLFF captures; a spec's "degrade" key applies a real camera's degradations to its images before the flow
(methods.transnet.photo.degrade_views). The flow is the method's own DIS flow, so the labels are exact and the flow
carries DIS's real errors; each pair keeps its flow's median end-point error against the ground truth where the
scene has depth (`PairPool.flow_epe`), so training can tell pairs whose flow failed.

A sample is (flow (h, w, 2) float32 at the working resolution in working pixels, K_work (3, 3), target i_from_j
(4, 4) with the translation in units of the median z-depth of camera i). The network sees flow / focal.

Augmentations (seed section 4.3: "random rotation and translation along the x and y axes" of the images):
- in-plane rotation and x/y shifts of image j are applied as what they are geometrically, pure camera rotations
  (about the optical axis; a shift of the image is, to first order, a rotation about the camera's y/x axis, not a
  camera translation as the seed's text suggests): image j' = H(image j) with H = K R_aug K^-1, so the flow becomes
  H(x + flow(x)) - x exactly and the label i_from_j' = i_from_j @ [R_aug^T | 0].
- "pure" samples: a view paired with its own rotated copy (zero translation), the seed's augmented pairs.
- horizontal mirroring (not in the seed): flow u negated and columns flipped, pose conjugated by diag(-1, 1, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from harness.core.geometry import invert_pose, make_pose, scale_intrinsics, so3_exp
from methods.flow.dense import dense_flow, resize_flow

AUG_DEFAULTS: dict = {
    "aug_prob": 0.5,  # probability of a rotation augmentation of image j
    "aug_roll_deg": 5.0,  # in-plane rotation, uniform in +-
    "aug_shift_frac": 0.04,  # x/y shift as a fraction of the image width, uniform in +- (as pan/tilt)
    "aug_pure_prob": 0.1,  # probability of a pure-rotation pair (a view and its rotated copy)
    "aug_mirror_prob": 0.5,
}


def work_intrinsics(K: np.ndarray, size_wh: tuple[int, int], work_wh: tuple[int, int]) -> np.ndarray:
    """K (3, 3) of an image of size_wh resampled to work_wh (pixel-centre convention)."""
    return scale_intrinsics(K, work_wh[0] / size_wh[0], work_wh[1] / size_wh[1])


def median_depth_label(world_from_cam_i: np.ndarray, world_from_cam_j: np.ndarray, depth_i: np.ndarray) -> np.ndarray:
    """Target i_from_j (4, 4) with its translation divided by the median finite z-depth of view i."""
    rel = invert_pose(world_from_cam_i) @ world_from_cam_j
    d = depth_i[np.isfinite(depth_i) & (depth_i > 0)]
    rel[:3, 3] /= float(np.median(d))
    return rel


def median_depth_from_flow(flow: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, i_from_j: np.ndarray,
                           step: int = 6) -> float:
    """Median z-depth of view i [units of i_from_j's translation], triangulating grid correspondences of the flow.

    For real scenes without depth maps (LLFF): gives the translation unit from the reference relative pose.
    NaN if fewer than 20 points triangulate in front of both cameras.
    """
    from methods.flow.dense import flow_correspondences

    uv_i, uv_j = flow_correspondences(flow, step=step)
    x_i = cv2.undistortPoints(uv_i.reshape(-1, 1, 2), K_i, None).reshape(-1, 2)
    x_j = cv2.undistortPoints(uv_j.reshape(-1, 1, 2), K_j, None).reshape(-1, 2)
    j_from_i = invert_pose(i_from_j)
    X = cv2.triangulatePoints(np.hstack([np.eye(3), np.zeros((3, 1))]), j_from_i[:3, :], x_i.T, x_j.T)
    X = X[:3] / X[3]
    z_i = X[2]
    z_j = (j_from_i[:3, :3] @ X + j_from_i[:3, 3:])[2]
    ok = np.isfinite(z_i) & (z_i > 0) & (z_j > 0)
    return float(np.median(z_i[ok])) if ok.sum() >= 20 else float("nan")


@dataclass
class PairPool:
    """Precomputed pairs: flows (P, h, w, 2) float32 [working px], K (P, 3, 3), targets (P, 4, 4), scene ids (P,),
    flow_epe (P,) median end-point error [px at the flow resolution] of each pair's flow (NaN: no depth to tell)."""

    flows: np.ndarray
    K: np.ndarray
    targets: np.ndarray
    scene_ids: np.ndarray
    scenes: list = field(default_factory=list)  # provenance: one dict per scene
    flow_epe: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.flows)


def scene_pairs(n_views: int, max_gap: int, both_directions: bool = True) -> list[tuple[int, int]]:
    out = [(i, j) for i in range(n_views) for j in range(i + 1, min(n_views, i + max_gap + 1))]
    return out + [(j, i) for i, j in out] if both_directions else out


def pairs_from_scene(scene, pairs, work_wh, flow_cfg, depth_unit: str = "depth", scene_id: int = 0,
                     max_flow_epe_px: float = 0.0) -> dict:
    """Flows (working res), K_work, targets and flow EPEs of `pairs` in a scene. depth_unit "depth" (scene.depth) or
    "flow".

    max_flow_epe_px > 0 (scenes with depth only): pairs whose flow has a median end-point error above it against
    the ground-truth flow are left out (flow that locked onto periodic texture teaches nothing but noise);
    0 keeps them, with their EPE in "flow_epe" (the trainer then decides).
    """
    from datasets.synthetic import gt_flow
    from methods.flow.dense import endpoint_error

    flows, Ks, targets, epes = [], [], [], []
    for i, j in pairs:
        h, w = scene.images[i].shape[:2]
        flow = dense_flow(scene.images[i], scene.images[j], flow_cfg)
        epe = float("nan")
        if scene.depth is not None:
            gt, valid = gt_flow(scene, i, j)
            epe = endpoint_error(flow, gt, valid)["epe_median"]
            if max_flow_epe_px > 0 and not epe <= max_flow_epe_px:
                continue
        rel = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j]
        if depth_unit == "depth":
            rel = median_depth_label(scene.world_from_cam[i], scene.world_from_cam[j], scene.depth[i])
        else:
            rel[:3, 3] /= median_depth_from_flow(flow, scene.K[i], scene.K[j], rel)
        flows.append(resize_flow(flow, work_wh))
        Ks.append(work_intrinsics(scene.K[i], (w, h), work_wh))
        targets.append(rel)
        epes.append(epe)
    if not flows:
        return {"flows": np.zeros((0, work_wh[1], work_wh[0], 2), np.float32), "K": np.zeros((0, 3, 3)),
                "targets": np.zeros((0, 4, 4)), "scene_ids": np.zeros(0, int), "flow_epe": np.zeros(0)}
    return {"flows": np.stack(flows), "K": np.stack(Ks), "targets": np.stack(targets),
            "scene_ids": np.full(len(flows), scene_id), "flow_epe": np.array(epes)}


def build_pool(specs: list[dict], work_wh, flow_cfg, max_gap: int, load_scene, progress=None,
               gap_by_dataset: dict | None = None, max_flow_epe_px: float = 0.0) -> PairPool:
    """Render every scene spec (dataset name + loader options, optionally "degrade": a seed for
    methods.transnet.photo.degrade_views) and collect its pairs (both directions, gap <= max_gap, or
    gap_by_dataset[dataset]); see `pairs_from_scene` for max_flow_epe_px."""
    parts, prov = [], []
    for sid, spec in enumerate(specs):
        scene = load_scene(spec["dataset"], options=spec.get("options", {}))
        if spec.get("degrade") is not None:
            from methods.transnet.photo import degrade_views

            scene.images = degrade_views(scene.images, np.random.default_rng([int(spec["degrade"]), 17]))
        unit = "depth" if scene.depth is not None else "flow"
        gap = (gap_by_dataset or {}).get(spec["dataset"], max_gap)
        parts.append(pairs_from_scene(scene, scene_pairs(scene.n_images, gap), work_wh, flow_cfg, unit, sid,
                                      max_flow_epe_px))
        prov.append({**spec, "n_views": scene.n_images, "pose_quality": scene.provenance.pose_quality,
                     "translation_unit": "median depth (" + ("depth maps" if unit == "depth" else
                                                             "triangulated from flow with the reference pose") + ")"})
        if progress is not None:
            progress(sid + 1, len(specs))
    keep = [p for p in parts if len(p["targets"]) and np.isfinite(p["targets"]).all(axis=(1, 2)).any()]
    cat = {k: np.concatenate([p[k] for p in keep]) for k in keep[0]}
    ok = np.isfinite(cat["targets"]).reshape(len(cat["targets"]), -1).all(1)
    return PairPool(cat["flows"][ok], cat["K"][ok], cat["targets"][ok], cat["scene_ids"][ok], prov,
                    cat["flow_epe"][ok])


# Bump when what a pool holds for the same specs changes (invalidates cached pools).
POOL_VERSION = 1


def cached_pool(specs: list[dict], work_wh, flow_cfg, max_gap: int, load_scene, progress=None,
                gap_by_dataset: dict | None = None, max_flow_epe_px: float = 0.0, cache: bool = True) -> PairPool:
    """`build_pool`, kept in $HARNESS_CACHE/transnet_pools/<key>.npz (default ~/.cache/pose-harness/...) by a digest
    of everything that makes the pool (specs, working size, flow options, gaps, EPE filter, POOL_VERSION, and the
    scene generators' versions), so retraining with other training options skips rendering and flow. The pool is a
    deterministic function of that key: cached or not, training gets the same arrays."""
    import hashlib
    import json
    import os
    from pathlib import Path

    from datasets.synthetic import GENERATOR_VERSION
    from harness.core.atomic import atomic_write_npz
    from methods.flow.dense import flow_config
    from methods.transnet.photo import PHOTO_VERSION

    if not cache:
        return build_pool(specs, work_wh, flow_cfg, max_gap, load_scene, progress, gap_by_dataset, max_flow_epe_px)
    payload = json.dumps({"specs": specs, "work_wh": list(work_wh), "flow": flow_config(flow_cfg), "max_gap": max_gap,
                          "gaps": gap_by_dataset or {}, "epe": max_flow_epe_px, "pool": POOL_VERSION,
                          "synthetic": GENERATOR_VERSION, "photo": PHOTO_VERSION}, sort_keys=True)
    key = hashlib.sha256(payload.encode()).hexdigest()[:20]
    base = os.environ.get("HARNESS_CACHE")
    path = (Path(base) if base else Path.home() / ".cache" / "pose-harness") / "transnet_pools" / f"{key}.npz"
    if path.is_file():
        try:
            with np.load(path) as f:
                return PairPool(f["flows"], f["K"], f["targets"], f["scene_ids"], json.loads(str(f["scenes"])),
                                f["flow_epe"])
        except Exception:  # a damaged cache file is rebuilt (numpy raises several kinds)
            pass
    pool = build_pool(specs, work_wh, flow_cfg, max_gap, load_scene, progress, gap_by_dataset, max_flow_epe_px)
    try:
        atomic_write_npz(path, flows=pool.flows, K=pool.K, targets=pool.targets, scene_ids=pool.scene_ids,
                         flow_epe=pool.flow_epe, scenes=np.array(json.dumps(pool.scenes)))
    except OSError:
        pass  # an unwritable cache only costs a rebuild next time
    return pool


def _rotation_homography_flow(flow: np.ndarray, K: np.ndarray, R_aug: np.ndarray) -> np.ndarray:
    """Flow to image j' = H(image j), H = K R_aug K^-1: H(x + flow(x)) - x. flow (h, w, 2)."""
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    H = K @ R_aug @ np.linalg.inv(K)
    xb = xs + flow[..., 0]
    yb = ys + flow[..., 1]
    p = np.stack([xb, yb, np.ones_like(xb)], -1) @ H.T
    out = np.stack([p[..., 0] / p[..., 2] - xs, p[..., 1] / p[..., 2] - ys], -1)
    return out.astype(np.float32)


def augment(flow: np.ndarray, K: np.ndarray, target: np.ndarray, rng: np.random.Generator, cfg: dict):
    """One augmented (flow, K, target); see the module docstring. Inputs are not modified."""
    h, w = flow.shape[:2]
    flow, K, target = flow.copy(), K.copy(), target.copy()
    if rng.random() < cfg["aug_pure_prob"]:
        flow = np.zeros_like(flow)
        target = np.eye(4)
        do_rot = True
    else:
        do_rot = rng.random() < cfg["aug_prob"]
    if do_rot:
        roll = np.deg2rad(rng.uniform(-1, 1) * cfg["aug_roll_deg"])
        # a shift of s px is a rotation by about s / f about the y (x shift) or x (y shift) axis
        pan = rng.uniform(-1, 1) * cfg["aug_shift_frac"] * w / K[0, 0]
        tilt = rng.uniform(-1, 1) * cfg["aug_shift_frac"] * w / K[1, 1]
        R_aug = so3_exp(np.array([-tilt, pan, roll]))
        flow = _rotation_homography_flow(flow, K, R_aug)
        target = target @ make_pose(R_aug.T, np.zeros(3))
    if rng.random() < cfg["aug_mirror_prob"]:
        flow = flow[:, ::-1].copy()
        flow[..., 0] *= -1
        K[0, 2] = (w - 1) - K[0, 2]
        Fm = np.diag([-1.0, 1.0, 1.0, 1.0])
        target = Fm @ target @ Fm
    return flow, K, target


def batch_arrays(pool: PairPool, idx: np.ndarray, rng: np.random.Generator | None, cfg: dict | None):
    """Stack samples idx of the pool, augmented when rng is given: flow_norm (B, 2, h, w), K (B, 3, 3), targets."""
    flows, Ks, tg = [], [], []
    for k in idx:
        f, K, t = pool.flows[k], pool.K[k], pool.targets[k]
        if rng is not None:
            f, K, t = augment(f, K, t, rng, cfg)
        flows.append(flow_normalised(f, K))
        Ks.append(K)
        tg.append(t)
    return np.stack(flows).astype(np.float32), np.stack(Ks).astype(np.float32), np.stack(tg)


def flow_normalised(flow: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(h, w, 2) flow [px] -> (2, h, w) flow / focal (so it no longer depends on the focal length)."""
    return np.stack([flow[..., 0] / K[0, 0], flow[..., 1] / K[1, 1]], 0)
