"""The `sfm` method: classical incremental Structure-from-Motion written in this project.

Presets:
  default  SIFT (or the scene's given matches) + cv2 USAC_MAGSAC essential-matrix verification and
           initial pose (5-point), PnP by cv2.solvePnPRansac (SQPnP) + LM, own sparse bundle adjustment
           (Levenberg-Marquardt with the Schur complement).
  seed     the seed-faithful path (shared/seeds 001, 002): own normalised 8-point F in RANSAC (Sampson),
           E from F with singular values (1, 1, 0), four (R, C) candidates + cheirality, linear +
           nonlinear triangulation, own linear PnP in RANSAC + nonlinear PnP (quaternion), BA by scipy least_squares
           with the visibility pattern as the Jacobian's sparsity.

Where the seeds are vague or wrong (estimator-level notes sit in epipolar.py, triangulation.py, pnp.py,
bundle.py):
- Both run bundle adjustment once, after all views are registered (001: "once all five camera poses ...").
  That only works for 5-6 views with good PnP; here BA runs as the model grows (every view up to
  `ba_every_until`, then whenever the model grew by `ba_growth`) and at the end, with a robust loss and
  outlier filtering (reprojection error > `max_reproj_px`, triangulation angle < `min_tri_angle_deg`),
  none of which the seeds mention.
- 001 calls the visibility matrix "of diagonal form"; it is block-sparse (each point touches the cameras
  that see it), which is what the sparse Jacobian / Schur complement exploit.
- Neither seed says how the initial pair or the next view is chosen (the course data are ordered 1..N):
  here the initial pair maximises points x min(1, median triangulation angle / target) among the pairs
  with most inliers, and the next view is the one with the most 2D-3D matches.
- Neither says how pairwise matches become multi-view tracks: the given matches are linked by identical
  pixel positions (features.py), SIFT matches by keypoint id, through connected components.
"""

from __future__ import annotations

import numpy as np

from harness.core.geometry import invert_pose
from harness.core.method import MethodResult, StageTimer
from methods.sfm.features import (
    correspondences_from_scene_matches, match_all_pairs, sift_features, verify_all,
)
from methods.sfm.incremental import IncrementalMapper

_DEFAULT = {
    "front_end": "auto",  # auto (given matches if the scene has them, else SIFT) | sift | matches
    "n_features": 8000,  # SIFT features per image
    "sift_contrast": 0.02,  # cv2 SIFT contrastThreshold (lower: more, weaker features)
    "root_sift": True,
    "ratio": 0.8,  # Lowe ratio test
    "mutual": True,  # cross-check matches
    "verify": "usac_magsac",  # two-view verification: usac_magsac | ransac_e (cv2, 5-point) | ransac_f (own 8-point)
    "verify_threshold_px": 1.0,  # RANSAC inlier threshold (Sampson / epipolar distance) [px]
    "min_pair_inliers": 15,  # verified pair needs this many inliers
    "max_h_ratio": 0.9,  # pair is "planar" (no initial pair) if a homography explains this share of inliers
    "init_pose": "five_point",  # initial relative pose: five_point (cv2 USAC_MAGSAC E) | from_f (E = K^T F K)
    "init_candidates": 10,  # initial pair: best-scoring of the pairs with most inliers
    "init_min_points": 50,
    "init_angle_target_deg": 8.0,  # pair score = points * min(1, median angle / this)
    "nonlinear_triangulation": True,  # refine the initial pair's points by reprojection error
    "pnp": "sqpnp",  # sqpnp | epnp | ap3p (cv2 solvePnPRansac) | linear (own 6-point DLT RANSAC)
    "pnp_threshold_px": 4.0,
    "pnp_refine": True,  # nonlinear PnP (quaternion) after RANSAC
    "min_pnp_inliers": 20,
    "max_reproj_px": 4.0,  # drop observations above this after triangulation / BA
    "min_tri_angle_deg": 1.5,  # drop points with a smaller triangulation angle
    "ba_loss": "cauchy",  # robust loss: linear | huber | soft_l1 | cauchy
    "ba_f_scale": 1.0,  # robust loss scale [px]
    "ba_solver": "schur",  # schur (own LM, Schur complement, IRLS) | scipy (least_squares, sparse Jacobian, lsmr)
    "ba_jacobian": "analytic",  # scipy solver: analytic | sparsity (finite differences over the visibility pattern)
    "ba_growth": 1.3,  # global BA when the registered count grew by this factor since the last one
    "ba_every_until": 4,  # ... and after every registration up to this many views
    "ba_max_nfev": 20,
    "ba_ftol": 1e-4,  # relative cost decrease that ends an intermediate BA (the final one uses 1e-6)
    "final_ba_max_nfev": 60,
    "max_models": 3,  # when views stay unregistered, grow new models from pairs among them; keep the largest
    "n_log_pairs": 6,  # pairs whose matches go to the recording (before / after RANSAC)
    "threads": 0,  # threads for pairwise matching and verification (0: one per core; results do not depend on it)
    "blas_threads": 1,  # OpenBLAS threads during the run (small dense problems: 1 is fastest); 0 = unchanged
}

_SEED = {**_DEFAULT, "verify": "ransac_f", "verify_threshold_px": 1.5, "init_pose": "from_f", "pnp": "linear",
         "ba_solver": "scipy",
         # scipy applies the loss per residual coordinate; Cauchy there down-weights good residuals too much
         "ba_loss": "soft_l1"}


class SfM:
    name = "sfm"
    description = "classical incremental SfM written in this project (8-point/5-point, PnP, sparse BA)"
    presets = {"default": _DEFAULT, "seed": _SEED}

    def __init__(self, config: dict, device: str = "cpu", seed: int = 0) -> None:
        self.config = {**self.presets["default"], **(config or {})}
        self.device = device
        self.seed = int(seed)

    def run(self, scene, recorder=None) -> MethodResult:
        from methods.sfm._blas import blas_threads

        with blas_threads(int(self.config["blas_threads"])):
            return self._run(scene, recorder)

    def _run(self, scene, recorder=None) -> MethodResult:
        import cv2

        from harness.core.errors import HarnessError

        cfg = self.config
        cv2.setRNGSeed(self.seed)
        rng = np.random.default_rng(self.seed)
        timer = StageTimer()
        rec = recorder
        log = (lambda msg: rec.log_text(msg)) if rec is not None else (lambda msg: None)
        n = scene.n_images
        front = cfg["front_end"]
        if front == "auto":
            front = "matches" if scene.matches else "sift"
        if front == "matches" and not scene.matches:
            raise HarnessError(f"{scene.name}: front_end=matches but the scene has no given correspondences")
        if front not in ("sift", "matches"):
            raise HarnessError(f"sfm: front_end={front!r}: expected auto, sift or matches")
        with timer("features"):
            if front == "sift":
                corr = sift_features(scene.images, int(cfg["n_features"]), bool(cfg["root_sift"]), float(cfg["sift_contrast"]))
            else:
                corr, raw = correspondences_from_scene_matches(scene)
        with timer("matching"):
            if front == "sift":
                raw = match_all_pairs(corr, float(cfg["ratio"]), bool(cfg["mutual"]), workers=int(cfg["threads"]))
            verify_all(corr, raw, scene.K, cfg["verify"], float(cfg["verify_threshold_px"]), int(cfg["min_pair_inliers"]),
                       rng, max_h_ratio=float(cfg["max_h_ratio"]), workers=int(cfg["threads"]))
        self._log_matches(scene, corr, rec)
        n_good = sum(pm.kind != "failed" for pm in corr.pairs.values())
        log(f"sfm: {n_good}/{len(corr.pairs)} verified pairs ({front} front end, {cfg['verify']})")
        with timer("mapping"):
            mapper = IncrementalMapper(corr, scene.K, cfg, rng, rec, scene.images, log)
            r = mapper.run()
        world_from_cam = np.full((n, 4, 4), np.nan)
        world_from_cam[r.registered] = invert_pose(r.cam_from_world[r.registered])
        pts, cols = mapper.point_cloud()
        stats = {
            "mean_reproj_error_px": float(r.stats.get("mean_reproj_error_px", float("nan"))),
            "n_points": int(len(pts)),
            "n_verified_pairs": int(n_good),
            "n_ba": int(mapper.n_ba),
            "n_tracks": int(mapper.tracks.n_tracks),
        }
        if "init_pair" in r.stats:
            stats["init_pair_i"], stats["init_pair_j"] = map(int, r.stats["init_pair"])
        unreg = [i for i in range(n) if not r.registered[i]]
        if unreg:
            log(f"sfm: unregistered images: {unreg}")
        if rec is not None:
            sizes = [scene.image_size(i) for i in range(n)]
            rec.log_cameras(world_from_cam, scene.K, sizes, r.registered)
            rec.log_points(pts, cols)
        return MethodResult(world_from_cam, r.registered, None, pts, cols, stats, dict(timer.times))

    def _log_matches(self, scene, corr, rec) -> None:
        if rec is None or not getattr(rec, "enabled", True):
            return
        ranked = sorted(corr.pairs.items(), key=lambda kv: -kv[1].n_inliers)[: int(self.config["n_log_pairs"])]
        for (i, j), pm in ranked:
            uv_i = corr.keypoints[i][pm.idx_i]
            uv_j = corr.keypoints[j][pm.idx_j]
            rec.log_matches(i, j, scene.images[i], scene.images[j], uv_i, uv_j, None, "raw")
            rec.log_matches(i, j, scene.images[i], scene.images[j], uv_i, uv_j, pm.inliers, "ransac")
