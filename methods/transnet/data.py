"""Training pairs for TransformationNet: synthetic scenes generated on the fly (exact relative poses), their flows and
labels, and the seed's augmentations done exactly on the flow field.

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
    """Precomputed pairs: flows (P, h, w, 2) float32 [working px], K (P, 3, 3), targets (P, 4, 4), scene ids (P,)."""

    flows: np.ndarray
    K: np.ndarray
    targets: np.ndarray
    scene_ids: np.ndarray
    scenes: list = field(default_factory=list)  # provenance: one dict per scene

    def __len__(self) -> int:
        return len(self.flows)


def scene_pairs(n_views: int, max_gap: int, both_directions: bool = True) -> list[tuple[int, int]]:
    out = [(i, j) for i in range(n_views) for j in range(i + 1, min(n_views, i + max_gap + 1))]
    return out + [(j, i) for i, j in out] if both_directions else out


def pairs_from_scene(scene, pairs, work_wh, flow_cfg, depth_unit: str = "depth", scene_id: int = 0,
                     max_flow_epe_px: float = 0.0) -> dict:
    """Flows (working res), K_work and targets of `pairs` in a scene. depth_unit "depth" (scene.depth) or "flow".

    max_flow_epe_px > 0 (scenes with depth only): pairs whose flow has a median end-point error above it against
    the ground-truth flow are left out (flow that locked onto periodic texture teaches nothing but noise).
    """
    flows, Ks, targets = [], [], []
    for i, j in pairs:
        h, w = scene.images[i].shape[:2]
        flow = dense_flow(scene.images[i], scene.images[j], flow_cfg)
        if max_flow_epe_px > 0 and scene.depth is not None:
            from datasets.synthetic import gt_flow
            from methods.flow.dense import endpoint_error

            gt, valid = gt_flow(scene, i, j)
            if not endpoint_error(flow, gt, valid)["epe_median"] <= max_flow_epe_px:
                continue
        rel = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[j]
        if depth_unit == "depth":
            rel = median_depth_label(scene.world_from_cam[i], scene.world_from_cam[j], scene.depth[i])
        else:
            rel[:3, 3] /= median_depth_from_flow(flow, scene.K[i], scene.K[j], rel)
        flows.append(resize_flow(flow, work_wh))
        Ks.append(work_intrinsics(scene.K[i], (w, h), work_wh))
        targets.append(rel)
    if not flows:
        return {"flows": np.zeros((0, work_wh[1], work_wh[0], 2), np.float32), "K": np.zeros((0, 3, 3)),
                "targets": np.zeros((0, 4, 4)), "scene_ids": np.zeros(0, int)}
    return {"flows": np.stack(flows), "K": np.stack(Ks), "targets": np.stack(targets),
            "scene_ids": np.full(len(flows), scene_id)}


def build_pool(specs: list[dict], work_wh, flow_cfg, max_gap: int, load_scene, progress=None,
               gap_by_dataset: dict | None = None, max_flow_epe_px: float = 0.0) -> PairPool:
    """Render every scene spec (dataset name + loader options) and collect its pairs (both directions, gap <= max_gap,
    or gap_by_dataset[dataset]); see `pairs_from_scene` for max_flow_epe_px."""
    parts, prov = [], []
    for sid, spec in enumerate(specs):
        scene = load_scene(spec["dataset"], options=spec.get("options", {}))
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
    return PairPool(cat["flows"][ok], cat["K"][ok], cat["targets"][ok], cat["scene_ids"][ok], prov)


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
