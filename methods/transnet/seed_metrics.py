"""The seed's validation metrics (seed 000, Form 5-1: fern translation loss 0.0086, rotation loss 0.0597), made exact.

What the seed says, and how it is read here (pure numpy):
- "all the pose matrices would be mapped inside the unit sphere after centralized and normalizing operations":
  centres minus their mean, divided by the largest distance from the mean (vague: NeRF's LLFF loader instead
  recentres on an average pose and scales by the near bound; the seed does not say which, nor whether it is per
  scene; we use per scene mean/max-radius).
- rotation target "calculated with the following formula (8)" (the formula is missing from the text): we use the
  relative rotation R_ij = R_i^T R_j. MSE over the 9 entries does not depend on this choice (transposing both, or
  conjugating both by the OpenGL/OpenCV axis flip, leaves every squared difference unchanged).
- "Then with a single subtraction, we get the translation vector": c_j - c_i in world coordinates. That is not a
  relative pose (it depends on the world frame, which flow cannot see); we use R_i^T (c_j - c_i), the same vector in
  camera i's frame. Its squared error equals the world-frame one whenever the prediction is rotated the same way, so
  the numbers are comparable.
- "Translation loss" / "Rotation loss" = MSE (mean over components and pairs) of t (3) and R (9) in those units.
- Which pairs: not said ("thousands of training image pairs" from 8 scenes with augmentation; validation per scene).
  We report consecutive pairs and all ordered pairs with 0 < |i - j| <= 3 (see the bench).
A rough reading of 0.0597: for small angles ||R_a - R_b||_F^2 ~= 2 theta^2, so rotation MSE 0.0597 is a typical
relative-rotation error of about sqrt(9 * 0.0597 / 2) = 0.52 rad = 30 degrees, far more than fern's consecutive
relative rotations (1-6 degrees); predicting the identity does better (the bench prints that baseline).
"""

from __future__ import annotations

import numpy as np

from harness.core.geometry import invert_pose


def seed_normalised_poses(world_from_cam: np.ndarray) -> np.ndarray:
    """(N, 4, 4) poses with centres moved to zero mean and scaled into the unit sphere (rotations unchanged)."""
    out = np.array(world_from_cam, dtype=np.float64, copy=True)
    c = out[:, :3, 3]
    c = c - c.mean(0)
    out[:, :3, 3] = c / np.max(np.linalg.norm(c, axis=1))
    return out


def nerf_llff_normalised_poses(world_from_cam: np.ndarray, bounds: np.ndarray, bd_factor: float = 0.75) -> np.ndarray:
    """The other reading of the seed's normalisation: NeRF's LLFF loader scales the scene by 1 / (bd_factor x the
    smallest near bound) (and recentres; recentring moves no relative pose). bounds: (N, 2) near/far."""
    out = np.array(world_from_cam, dtype=np.float64, copy=True)
    out[:, :3, 3] = (out[:, :3, 3] - out[:, :3, 3].mean(0)) / (bd_factor * float(np.min(bounds)))
    return out


def seed_pair_targets(world_from_cam_norm: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """i_from_j (E, 4, 4) of each pair in the normalised frame: R_i^T R_j and R_i^T (c_j - c_i)."""
    return np.stack([invert_pose(world_from_cam_norm[i]) @ world_from_cam_norm[j] for i, j in pairs])


def seed_losses(pred_i_from_j: np.ndarray, ref_i_from_j: np.ndarray) -> dict[str, float]:
    """{"translation_mse", "rotation_mse"}: mean squared error over the 3 translation / 9 rotation entries."""
    p, r = np.asarray(pred_i_from_j), np.asarray(ref_i_from_j)
    return {"translation_mse": float(np.mean((p[:, :3, 3] - r[:, :3, 3]) ** 2)),
            "rotation_mse": float(np.mean((p[:, :3, :3] - r[:, :3, :3]) ** 2))}


def fit_translation_scale(pred_t: np.ndarray, ref_t: np.ndarray) -> float:
    """Least-squares s minimising ||s pred_t - ref_t||^2 over (E, 3) vectors (an oracle scale, for reference)."""
    den = float(np.sum(pred_t * pred_t))
    return float(np.sum(pred_t * ref_t) / den) if den > 0 else 0.0
