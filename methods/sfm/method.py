"""The `sfm` method: classical incremental Structure-from-Motion written in this project.

Presets:
  default  SIFT (or the scene's given matches) + cv2 USAC_MAGSAC essential-matrix verification and
           initial pose (5-point), PnP by cv2.solvePnPRansac (SQPnP) + LM, own sparse bundle adjustment
           (Levenberg-Marquardt with the Schur complement).
  seed     the seed-faithful path (shared/seeds 001, 002): own normalised 8-point F in RANSAC (Sampson),
           E from F with singular values (1, 1, 0), four (R, C) candidates + cheirality, linear +
           nonlinear triangulation, own linear PnP in RANSAC + nonlinear PnP (quaternion), BA by scipy least_squares
           with the visibility pattern as the Jacobian's sparsity.
Options are SfMOptions; presets override some of them. The method reads no reference data (reference_needs is
empty); the given matches, where a dataset has them, come from Inputs.matches.

Beyond the seeds:
- Pairs to match: every pair up to `pairs_exhaustive_max` views, else a sequential window with quadratic overlap
  plus thumbnail retrieval (methods/sfm/pairs.py), the same list the COLMAP baselines match.
- Seeds: OpenCV's RANSAC / USAC estimators ignore cv2.setRNGSeed; they see the matches in an order drawn from
  (seed, pair) (features.seeded_order), so `--seed` changes every robust step (same seed, same numbers).
- `ba_solver`: schur (own LM), scipy (least_squares) or colmap (pycolmap's bundle adjuster on the same problem,
  the comparator); each reaches a known answer (tests/test_sfm_estimators.py).
- No silent failure: without an acceptable initial pair the run fails with one line naming every pair tried and
  why it was refused; views left out are listed with their reasons in stats["unregistered"].
- Local BA (`ba_local_size` > 0): between global passes, the new view and its neighbours; off by default (on
  the synthetic scenes up to 50 views it cost 1.7x the mapping time and changed no ATE).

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
  with most inliers and those with most inliers a homography does not explain (long sequences: the pairs
  with most inliers are near neighbours without parallax), and the next view is the one with the most 2D-3D
  matches.
- Neither says how pairwise matches become multi-view tracks: the given matches are linked by identical
  pixel positions (features.py), SIFT matches by keypoint id, through connected components.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import invert_pose
from harness.core.method import Method, MethodResult, StageTimer
from harness.core.options import option
from methods.sfm.features import (
    correspondences_from_given_matches, match_all_pairs, sift_features, verify_all,
)
from methods.sfm.incremental import IncrementalMapper
from methods.sfm.pairs import PairSelectionOptions, select_pairs
from methods.sfm.visual import log_matches


@dataclass(frozen=True)
class SfMOptions(PairSelectionOptions):
    front_end: str = option("auto", "auto (the given matches if the scene has them, else SIFT) | sift | matches",
                            choices=("auto", "sift", "matches"))
    n_features: int = option(8000, "SIFT features per image (0: every feature found)", minimum=0)
    sift_contrast: float = option(0.02, "cv2 SIFT contrastThreshold (lower: more, weaker features)", minimum=0.0)
    root_sift: bool = option(True, "RootSIFT descriptors (L1-normalise, square root) instead of plain SIFT")
    ratio: float = option(0.8, "Lowe ratio test", minimum=0.0, maximum=1.0)
    mutual: bool = option(True, "cross-check matches (each is the other's nearest neighbour)")
    verify: str = option("usac_magsac", "two-view verification: usac_magsac | ransac_e (cv2, 5-point) | "
                         "ransac_f (own 8-point)", choices=("usac_magsac", "ransac_e", "ransac_f"))
    verify_threshold_px: float = option(1.0, "RANSAC inlier threshold (Sampson / epipolar distance) [px]",
                                        minimum=0.0)
    min_pair_inliers: int = option(15, "a verified pair needs this many inliers", minimum=0)
    max_h_ratio: float = option(0.9, "a pair is planar (never the initial pair) if a homography explains this share "
                                "of its inliers", minimum=0.0, maximum=1.0)
    init_pose: str = option("five_point", "initial relative pose: five_point (cv2 USAC_MAGSAC E) | from_f "
                            "(E = K^T F K)", choices=("five_point", "from_f"))
    init_candidates: int = option(10, "initial pair: the best-scoring of this many acceptable candidates (the pairs "
                                  "with most inliers first, then by inliers a homography does not explain)", minimum=1)
    init_max_tries: int = option(60, "initial pair: try at most this many candidate pairs, then fail naming them",
                                 minimum=1)
    init_min_points: int = option(50, "an initial pair needs this many good triangulated points", minimum=0)
    init_angle_target_deg: float = option(8.0, "initial pair score = points * min(1, median angle / this) [deg]",
                                          minimum=1e-3)
    nonlinear_triangulation: bool = option(True, "refine the initial pair's points by reprojection error")
    pnp: str = option("sqpnp", "sqpnp | epnp | p3p | ap3p (cv2 solvePnPRansac) | linear (own 6-point DLT RANSAC)",
                      choices=("sqpnp", "epnp", "p3p", "ap3p", "linear"))
    pnp_threshold_px: float = option(4.0, "PnP RANSAC inlier threshold [px]", minimum=0.0)
    pnp_refine: bool = option(True, "nonlinear PnP (quaternion) after RANSAC")
    min_pnp_inliers: int = option(20, "a view is registered with at least this many PnP inliers", minimum=0)
    max_reproj_px: float = option(4.0, "drop observations above this reprojection error after triangulation / BA "
                                  "[px]", minimum=0.0)
    min_tri_angle_deg: float = option(1.5, "drop points with a smaller triangulation angle [deg]", minimum=0.0,
                                      maximum=180.0)
    ba_loss: str = option("cauchy", "bundle adjustment robust loss", choices=("linear", "huber", "soft_l1", "cauchy"))
    ba_f_scale: float = option(1.0, "robust loss scale [px]", minimum=1e-6)
    ba_solver: str = option("schur", "schur (own LM, Schur complement, IRLS) | scipy (least_squares, sparse "
                            "Jacobian, lsmr) | colmap (pycolmap's bundle adjuster, Ceres, on the same problem)",
                            choices=("schur", "scipy", "colmap"))
    ba_jacobian: str = option("analytic", "scipy solver's Jacobian: analytic | sparsity (finite differences over "
                              "the visibility pattern)", choices=("analytic", "sparsity"))
    ba_growth: float = option(1.3, "global BA when the registered count grew by this factor since the last one",
                              minimum=1.0)
    ba_every_until: int = option(4, "... and after every registration up to this many views", minimum=0)
    ba_local_size: int = option(0, "between global BAs: local BA of each new view with this many views sharing "
                                "most points with it (0: none)", minimum=0)
    ba_local_max_nfev: int = option(10, "iterations of a local BA", minimum=1)
    ba_max_nfev: int = option(20, "iterations of an intermediate BA", minimum=1)
    ba_ftol: float = option(1e-4, "relative cost decrease that ends an intermediate BA (the final one uses 1e-6)",
                            minimum=0.0)
    final_ba_max_nfev: int = option(60, "iterations of the final BA", minimum=1)
    max_models: int = option(3, "when views stay unregistered, grow new models from pairs among them; keep the "
                             "largest", minimum=1)
    n_log_pairs: int = option(6, "pairs whose matches go to the recording (before / after RANSAC)", minimum=0)
    threads: int = option(0, "threads for pairwise matching and verification (0: one per core; results do not "
                          "depend on it)", minimum=0)
    blas_threads: int = option(1, "OpenBLAS threads during the run (small dense problems: 1 is fastest); "
                               "0 = unchanged", minimum=0)


class SfM(Method):
    name = "sfm"
    description = "classical incremental SfM written in this project (8-point/5-point, PnP, sparse BA)"
    Options = SfMOptions
    presets = {
        "default": {},
        "seed": {"verify": "ransac_f", "verify_threshold_px": 1.5, "init_pose": "from_f", "pnp": "linear",
                 "ba_solver": "scipy",
                 # scipy applies the loss per residual coordinate; Cauchy there down-weights good residuals too much
                 "ba_loss": "soft_l1"},
    }
    min_images = 2

    def run(self, inputs, recorder, probe) -> MethodResult:
        """Reconstruct `inputs` (harness.core.scene.Inputs): poses of the registered views, sparse points."""
        from methods.sfm._blas import blas_threads

        with blas_threads(self.options.blas_threads):
            return self._run(inputs, recorder)

    def _run(self, inputs, rec) -> MethodResult:
        opts = self.options
        # cv2.setRNGSeed does not reach OpenCV's RANSAC / USAC generators: the seed acts through the order in which
        # they see the matches (features.seeded_order) and through rng (own estimators, homography checks)
        rng = np.random.default_rng(self.seed)
        timer = StageTimer()
        n = inputs.n_images
        front = opts.front_end
        if front == "auto":
            front = "matches" if inputs.matches else "sift"
        if front == "matches" and not inputs.matches:
            raise HarnessError(f"{inputs.name}: front_end=matches but the scene has no given correspondences")
        with timer("features"):
            if front == "sift":
                corr = sift_features(inputs.images, opts.n_features, opts.root_sift, opts.sift_contrast)
            else:
                corr, raw = correspondences_from_given_matches(inputs.matches, n)
        with timer("matching"):
            if front == "sift":
                pairs = select_pairs(inputs.images, opts)  # the same pairs the COLMAP baselines match
                rec.log_text(f"sfm: matching {len(pairs)} of {n * (n - 1) // 2} pairs (pairs={opts.pairs})")
                raw = match_all_pairs(corr, opts.ratio, opts.mutual, pairs=pairs, workers=opts.threads)
            verify_all(corr, raw, inputs.K, opts.verify, opts.verify_threshold_px, opts.min_pair_inliers, rng,
                       max_h_ratio=opts.max_h_ratio, workers=opts.threads, seed=self.seed)
        self._log_matches(inputs, corr, rec)
        n_good = sum(pm.kind != "failed" for pm in corr.pairs.values())
        rec.log_text(f"sfm: {n_good}/{len(corr.pairs)} verified pairs ({front} front end, {opts.verify})")
        with timer("mapping"):
            mapper = IncrementalMapper(corr, inputs.K, opts, rng, rec, inputs.images, rec.log_text, seed=self.seed)
            r = mapper.run()
        world_from_cam = np.full((n, 4, 4), np.nan)
        world_from_cam[r.registered] = invert_pose(r.cam_from_world[r.registered])
        pts, cols = mapper.point_cloud()
        stats = {
            "mean_reproj_error_px": float(r.stats.get("mean_reproj_error_px", float("nan"))),
            "n_points": int(len(pts)),
            "n_matched_pairs": int(len(corr.pairs)),
            "n_verified_pairs": int(n_good),
            "n_ba": int(mapper.n_ba),
            "n_local_ba": int(mapper.n_local_ba),
            "n_tracks": int(mapper.tracks.n_tracks),
        }
        if "init_pair" in r.stats:
            stats["init_pair_i"], stats["init_pair_j"] = map(int, r.stats["init_pair"])
        reasons = mapper.unregistered_reasons()
        if reasons:
            # which views were left and why: in the log and in the JSON's stats
            stats["unregistered"] = {str(i): why for i, why in reasons.items()}
            rec.log_text(f"sfm: {len(reasons)} of {n} views unregistered: "
                         + "; ".join(f"{i}: {why}" for i, why in reasons.items()), level="WARN")
        rec.log_cameras(world_from_cam, inputs.K, inputs.sizes(), r.registered)
        rec.log_points(pts, cols)
        return MethodResult(world_from_cam, r.registered, points=pts, point_colors=cols, tracks=mapper.point_tracks(),
                            stats=stats, time_s=dict(timer.times))

    def _log_matches(self, inputs, corr, rec) -> None:
        """The `n_log_pairs` pairs with most inliers: raw matches and RANSAC inliers (methods.sfm.visual)."""
        if not rec.enabled:
            return
        ranked = sorted(corr.pairs.items(), key=lambda kv: -kv[1].n_inliers)[: self.options.n_log_pairs]
        for (i, j), pm in ranked:
            uv_i = corr.keypoints[i][pm.idx_i]
            uv_j = corr.keypoints[j][pm.idx_j]
            log_matches(rec, i, j, inputs.images[i], inputs.images[j], uv_i, uv_j, None, "raw")
            log_matches(rec, i, j, inputs.images[i], inputs.images[j], uv_i, uv_j, pm.inliers, "ransac")
