"""COLMAP baselines through pycolmap: incremental SfM ("colmap") and global SfM ("glomap").

Both share one front end: the scene's images are written as PNG to a temporary workspace, SIFT features are
extracted on the CPU with the scene's known intrinsics (PINHOLE, one COLMAP camera per distinct K), the pairs
methods.sfm.pairs selects (every pair up to `pairs_exhaustive_max` views, as sfm) are matched with geometric
verification, and the mapper runs with the intrinsics held fixed.
The largest reconstruction is returned; images it does not contain are unregistered. The result carries its
points' observations as `tracks` (point index, scene image index, u, v in harness pixels) and COLMAP's own model
as text files in `artifacts` under "colmap_model/".

Pixel convention: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), the harness at (0, 0), so
cx_colmap = cx + 0.5 (likewise cy) and COLMAP keypoints are shifted by -0.5 before they are logged.
Determinism: images are imported into the database in scene order before the (multi-threaded) extraction,
so image and camera ids never depend on thread timing; with that, runs with the same seed give the same poses
(to ~1e-15) on all cores. Everything runs on the CPU (the `device` argument is ignored).
The workspace is a harness.core.tempdirs.run_tempdir ("pose-harness-tmp-colmap-<pid>-..."), removed on every
exit path. Neither baseline reads reference data (reference_needs is empty).
Written against pycolmap 4.2.1 (image.cam_from_world() is a method there; options live in
FeatureExtractionOptions / FeatureMatchingOptions / IncrementalPipelineOptions / GlobalPipelineOptions).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harness.core.cpus import available_cpus
from harness.core.geometry import invert_pose, make_pose
from harness.core.method import Method, MethodResult, StageTimer
from harness.core.options import option
from harness.core.tempdirs import run_tempdir
from methods.sfm.pairs import PairSelectionOptions, select_pairs

# COLMAP pixel (0.5, 0.5) is the centre of the top-left pixel; the harness puts it at (0, 0).
COLMAP_PIXEL_OFFSET = 0.5


@dataclass(frozen=True)
class ColmapFrontEndOptions(PairSelectionOptions):
    """Options both baselines share: pairs to match (as sfm's), features, matching, verification, logging, and
    the mapper's model size."""

    max_num_features: int = option(8192, "SIFT features per image", minimum=1)
    max_image_size: int = option(-1, "-1: full resolution; else downscale inside COLMAP (intrinsics follow) [px]",
                                 minimum=-1)
    num_threads: int = option(-1, "threads for extraction, matching and mapping (-1 or 0: every core this process "
                              "may use)", minimum=-1)
    max_ratio: float = option(0.8, "Lowe ratio test", minimum=0.0, maximum=1.0)
    max_error_px: float = option(4.0, "RANSAC threshold of two-view verification [px]", minimum=0.0)
    min_num_inliers: int = option(15, "a verified pair needs this many inliers", minimum=0)
    n_keypoint_images: int = option(3, "how many images' keypoints to log to the recording", minimum=0)
    verbose: bool = option(False, "show COLMAP's INFO log on stderr")
    min_model_size: int = option(3, "smallest reconstruction (registered images) the mapper keeps", minimum=1)


@dataclass(frozen=True)
class ColmapIncrementalOptions(ColmapFrontEndOptions):
    """COLMAP's incremental mapper: its own registration thresholds by default."""

    init_min_num_inliers: int = option(100, "the initial pair needs this many verified inliers", minimum=0)
    abs_pose_min_num_inliers: int = option(30, "an image is registered with at least this many PnP inliers",
                                           minimum=0)
    abs_pose_min_inlier_ratio: float = option(0.25, "... and at least this share of its 2D-3D matches as inliers",
                                              minimum=0.0, maximum=1.0)


def _group_by_intrinsics(K: np.ndarray, sizes_wh: list[tuple[int, int]]) -> list[list[int]]:
    """Indices of images sharing the same K (to 1e-9 px) and image size, in order of first appearance."""
    groups: list[list[int]] = []
    keys: list[tuple] = []
    for i, (k, wh) in enumerate(zip(K, sizes_wh)):
        key = (tuple(np.round(k[:2].ravel(), 9)), wh)
        if key in keys:
            groups[keys.index(key)].append(i)
        else:
            keys.append(key)
            groups.append([i])
    return groups


def colmap_params_from_K(K: np.ndarray) -> np.ndarray:
    """PINHOLE params (fx, fy, cx, cy) in COLMAP's pixel convention from a harness K (3, 3)."""
    return np.array(
        [K[0, 0], K[1, 1], K[0, 2] + COLMAP_PIXEL_OFFSET, K[1, 2] + COLMAP_PIXEL_OFFSET], dtype=np.float64
    )


def world_from_cam_from_rigid3d(cam_from_world) -> np.ndarray:
    """pycolmap Rigid3d cam_from_world -> harness world_from_cam (4, 4)."""
    m = np.asarray(cam_from_world.matrix(), dtype=np.float64)  # (3, 4) [R | t], x_cam = R X + t
    return invert_pose(make_pose(m[:, :3], m[:, 3]))


class _ColmapBase(Method):
    """Shared front end (workspace, features, matching) and result conversion; subclasses provide `_map`."""

    min_images = 2

    def _map(self, pycolmap, db_path: Path, image_dir: Path, out_dir: Path, threads: int) -> dict:
        """Run the mapper on the matched database; {model id: pycolmap.Reconstruction}."""
        raise NotImplementedError

    def run(self, inputs, recorder, probe) -> MethodResult:
        """Reconstruct `inputs` (harness.core.scene.Inputs) with COLMAP; the largest model's poses and points."""
        import pycolmap

        n = inputs.n_images
        threads = self.options.num_threads if self.options.num_threads > 0 else available_cpus()
        pycolmap.set_random_seed(self.seed)
        # COLMAP logs every step at INFO; keep stderr for warnings unless asked (restored below).
        old_level = pycolmap.logging.minloglevel
        if not self.options.verbose:
            pycolmap.logging.minloglevel = 1
        try:
            # Named pose-harness-tmp-colmap-<pid>-...; removed on every exit path, Ctrl-C included.
            with run_tempdir("colmap") as workspace:
                result = self._reconstruct(pycolmap, inputs, workspace, threads, recorder)
        finally:
            pycolmap.logging.minloglevel = old_level
        if not result.registered.any():
            return result
        recorder.log_text(
            f"{self.name}: registered {int(result.registered.sum())}/{n} images, "
            f"{result.stats['n_points']} points, reprojection error {result.stats['mean_reproj_error_px']:.3f} px"
        )
        recorder.log_cameras(result.world_from_cam, inputs.K, inputs.sizes(), result.registered)
        if result.points is not None and len(result.points):
            recorder.log_points(result.points, result.point_colors)
        recorder.log_scalar("reproj_error_px", result.stats["mean_reproj_error_px"])
        return result

    def _reconstruct(self, pycolmap, inputs, workspace: Path, threads: int, rec) -> MethodResult:
        """Images, features, matches and mapping inside `workspace`; an empty result when nothing is reconstructed."""
        opts = self.options
        n = inputs.n_images
        timer = StageTimer()
        image_dir = workspace / "images"
        image_dir.mkdir()
        out_dir = workspace / "sparse"
        out_dir.mkdir()
        db_path = workspace / "database.db"
        # Names inside the workspace are index-based, so odd or duplicate scene names cannot collide.
        names = [f"{i:05d}.png" for i in range(n)]
        index_of = {nm: i for i, nm in enumerate(names)}
        import cv2

        for nm, im in zip(names, inputs.images):
            cv2.imwrite(str(image_dir / nm), np.ascontiguousarray(im[..., ::-1]))
        rec.log_text(f"{self.name}: {n} images written to workspace")

        with timer("features"):
            extraction = pycolmap.FeatureExtractionOptions()
            extraction.num_threads = threads
            extraction.use_gpu = False
            extraction.max_image_size = opts.max_image_size
            extraction.sift.max_num_features = opts.max_num_features
            # Import first, in a fixed order, so image and camera ids do not depend on which extraction
            # thread finishes first (the mappers' choices depend on the ids). SINGLE within one call:
            # the images of this K share one camera.
            pycolmap.Database.open(db_path).close()  # creates the empty database
            for group in _group_by_intrinsics(inputs.K, inputs.sizes()):
                reader = pycolmap.ImageReaderOptions()
                reader.camera_model = "PINHOLE"
                reader.camera_params = ",".join(f"{v:.17g}" for v in colmap_params_from_K(inputs.K[group[0]]))
                pycolmap.import_images(
                    db_path,
                    image_dir,
                    camera_mode=pycolmap.CameraMode.SINGLE,
                    image_names=[names[i] for i in group],
                    options=reader,
                )
            pycolmap.extract_features(
                db_path,
                image_dir,
                image_names=names,
                extraction_options=extraction,
                device=pycolmap.Device.cpu,
            )
        rec.log_text(f"{self.name}: features extracted in {timer.times['features']:.1f} s")
        self._log_keypoints(pycolmap, db_path, index_of, rec)

        with timer("matching"):
            matching = pycolmap.FeatureMatchingOptions()
            matching.num_threads = threads
            matching.use_gpu = False
            matching.sift.max_ratio = opts.max_ratio
            verification = pycolmap.TwoViewGeometryOptions()
            verification.min_num_inliers = opts.min_num_inliers
            verification.ransac.max_error = opts.max_error_px
            verification.ransac.random_seed = self.seed
            pairs = select_pairs(inputs.images, opts)  # the same pairs sfm matches
            if len(pairs) == n * (n - 1) // 2:
                pycolmap.match_exhaustive(
                    db_path,
                    matching_options=matching,
                    verification_options=verification,
                    device=pycolmap.Device.cpu,
                )
            else:
                pair_list = workspace / "pairs.txt"
                pair_list.write_text("".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
                pairing = pycolmap.ImportedPairingOptions()
                pairing.match_list_path = pair_list
                pycolmap.match_image_pairs(
                    db_path,
                    matching_options=matching,
                    pairing_options=pairing,
                    verification_options=verification,
                    device=pycolmap.Device.cpu,
                )
            rec.log_text(f"{self.name}: matching {len(pairs)} of {n * (n - 1) // 2} pairs (pairs={opts.pairs})")
        with pycolmap.Database.open(db_path) as db:
            n_pairs = db.num_verified_image_pairs()
        rec.log_text(f"{self.name}: {n_pairs} verified pairs in {timer.times['matching']:.1f} s")

        with timer("mapping"):
            try:
                models = self._map(pycolmap, db_path, image_dir, out_dir, threads)
            except Exception as exc:  # COLMAP signals "nothing reconstructed" in several ways
                models = {}
                rec.log_text(f"{self.name}: mapping failed: {exc}", level="WARN")
        if not models:
            rec.log_text(f"{self.name}: no reconstruction", level="WARN")
            result = MethodResult.empty(n)
            result.stats = {"n_models": 0, "n_points": 0, "n_matched_pairs": len(pairs),
                            "n_verified_pairs": int(n_pairs),
                            "failure": "no reconstruction"}
            result.time_s = dict(timer.times)
            return result
        recon = max(models.values(), key=lambda r: (r.num_reg_images(), r.num_points3D()))
        result = self._result_from_reconstruction(recon, index_of, inputs.K, workspace / "model_text",
                                                  inputs.image_names)
        result.stats["n_models"] = len(models)
        result.stats["n_matched_pairs"] = len(pairs)
        result.stats["n_verified_pairs"] = int(n_pairs)
        result.time_s = dict(timer.times)
        return result

    def _result_from_reconstruction(self, recon, index_of: dict[str, int], K_scene: np.ndarray,
                                    model_dir: Path, scene_names: list[str]) -> MethodResult:
        n = len(K_scene)
        world_from_cam = np.full((n, 4, 4), np.nan)
        registered = np.zeros(n, bool)
        # K as COLMAP holds it after mapping, back in the harness pixel convention (should equal the input:
        # intrinsics are fixed); unregistered images keep the scene's.
        K = np.array(K_scene, dtype=np.float64, copy=True)
        for image in recon.images.values():
            if not image.has_pose or image.name not in index_of:
                continue
            i = index_of[image.name]
            world_from_cam[i] = world_from_cam_from_rigid3d(image.cam_from_world())
            registered[i] = True
            K[i] = np.asarray(recon.cameras[image.camera_id].calibration_matrix(), dtype=np.float64)
            K[i, :2, 2] -= COLMAP_PIXEL_OFFSET
        pts = list(recon.points3D.values())
        points = np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3)
        colors = np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3)
        tracks = self._tracks(recon, pts, index_of)
        stats = {
            "mean_reproj_error_px": float(recon.compute_mean_reprojection_error()),
            "n_points": int(len(pts)),
            "mean_track_length": float(recon.compute_mean_track_length()) if pts else 0.0,
            "n_cameras": int(recon.num_cameras()),
        }
        return MethodResult(world_from_cam, registered, K=K, points=points, point_colors=colors, tracks=tracks,
                            stats=stats, artifacts=self._model_files(recon, model_dir, index_of, scene_names))

    @staticmethod
    def _tracks(recon, pts: list, index_of: dict[str, int]) -> np.ndarray:
        """(T, 4) rows (point index into `pts`, scene image index, u, v): every observation of every 3D point, in
        the harness pixel convention (COLMAP's keypoints shifted by -0.5)."""
        image_index = {image_id: index_of[image.name] for image_id, image in recon.images.items()
                       if image.name in index_of}
        keypoints = {image_id: np.array([p.xy for p in recon.images[image_id].points2D],
                                        dtype=np.float64).reshape(-1, 2) for image_id in image_index}
        rows = []
        for k, point in enumerate(pts):
            for element in point.track.elements:
                if element.image_id in image_index:
                    u, v = keypoints[element.image_id][element.point2D_idx] - COLMAP_PIXEL_OFFSET
                    rows.append((k, image_index[element.image_id], u, v))
        return np.array(rows, dtype=np.float64).reshape(-1, 4)

    @staticmethod
    def _model_files(recon, folder: Path, index_of: dict[str, int], scene_names: list[str]) -> dict[str, bytes]:
        """COLMAP's own model as text ({"colmap_model/cameras.txt": bytes, images.txt, points3D.txt and whatever
        else Reconstruction.write_text writes, e.g. rigs.txt and frames.txt}): COLMAP's pixel convention, images
        under the scene's own names, so `harness score --format colmap` and other tools match them to the scene's
        images (index names 00000.png, the workspace's, where the scene's names are not unique plain file names).
        Written through `folder` (inside the workspace); renames the images of `recon`, so it is called last."""
        if _usable_names(scene_names):
            for image in recon.images.values():
                if image.name in index_of:
                    image.name = scene_names[index_of[image.name]]
        folder.mkdir()
        recon.write_text(str(folder))
        return {f"colmap_model/{p.name}": p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}

    def _log_keypoints(self, pycolmap, db_path: Path, index_of: dict[str, int], rec) -> None:
        """The first `n_keypoint_images` images' SIFT keypoints over their images (harness pixel convention)."""
        k = self.options.n_keypoint_images
        if k <= 0 or not rec.enabled:
            return
        with pycolmap.Database.open(db_path) as db:
            images = sorted(db.read_all_images(), key=lambda im: im.name)[:k]
            for im in images:
                uv = np.asarray(db.read_keypoints(im.image_id))[:, :2] - COLMAP_PIXEL_OFFSET
                rec.log_keypoints(index_of[im.name], uv)


class ColmapIncremental(_ColmapBase):
    name = "colmap"
    description = "COLMAP incremental SfM via pycolmap (SIFT, exhaustive matching, known intrinsics)"
    Options = ColmapIncrementalOptions
    # COLMAP's own mapper thresholds by default; "sparse" relaxes image registration for sparse rings with
    # few matches per pair (templeSparseRing: 13/16 registered in 2 models by default, 16/16 with "sparse").
    presets = {
        "default": {},
        "fast": {"max_num_features": 4096},
        "sparse": {"abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.1},
    }

    def _map(self, pycolmap, db_path, image_dir, out_dir, threads):
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads = threads
        opts.random_seed = self.seed
        opts.min_model_size = self.options.min_model_size
        # Known intrinsics: never refine them.
        opts.ba_refine_focal_length = False
        opts.ba_refine_principal_point = False
        opts.ba_refine_extra_params = False
        opts.mapper.abs_pose_refine_focal_length = False
        opts.mapper.abs_pose_refine_extra_params = False
        opts.mapper.num_threads = threads
        opts.mapper.random_seed = self.seed
        opts.mapper.init_min_num_inliers = self.options.init_min_num_inliers
        opts.mapper.abs_pose_min_num_inliers = self.options.abs_pose_min_num_inliers
        opts.mapper.abs_pose_min_inlier_ratio = self.options.abs_pose_min_inlier_ratio
        opts.triangulation.random_seed = self.seed
        return pycolmap.incremental_mapping(db_path, image_dir, out_dir, options=opts)


class ColmapGlobal(_ColmapBase):
    name = "glomap"
    description = "GLOMAP global SfM via pycolmap.global_mapping (SIFT, exhaustive matching, known intrinsics)"
    Options = ColmapFrontEndOptions
    presets = {
        "default": {},
        "fast": {"max_num_features": 4096},
    }

    def _map(self, pycolmap, db_path, image_dir, out_dir, threads):
        opts = pycolmap.GlobalPipelineOptions()
        opts.num_threads = threads
        opts.random_seed = self.seed
        opts.min_model_size = self.options.min_model_size
        m = opts.mapper
        m.num_threads = threads
        m.random_seed = self.seed
        m.rotation_averaging.random_seed = self.seed
        m.global_positioning.random_seed = self.seed
        m.global_positioning.use_gpu = False
        m.retriangulation.random_seed = self.seed
        # Known intrinsics: never refine them.
        m.bundle_adjustment.refine_focal_length = False
        m.bundle_adjustment.refine_principal_point = False
        m.bundle_adjustment.refine_extra_params = False
        m.bundle_adjustment.ceres.use_gpu = False
        m.bundle_adjustment.ceres.solver_options.num_threads = threads
        return pycolmap.global_mapping(db_path, image_dir, out_dir, options=opts)


def _usable_names(names: list[str]) -> bool:
    """Names COLMAP's text format can hold and match back: unique, non-empty, no whitespace or path separators
    (images.txt is whitespace-separated)."""
    return len(set(names)) == len(names) and all(nm and not any(c.isspace() for c in nm) and "/" not in nm
                                                 and "\\" not in nm for nm in names)
