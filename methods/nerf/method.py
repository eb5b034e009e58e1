"""Harness methods: `barf` (BARF, coarse-to-fine pose refinement), `nerfmm` (NeRF--: poses and focal, no
coarse-to-fine) and `nerf` (poses frozen). One base class; the three differ in three switches.

Initial poses (`init`):
  reference        the scene's reference poses (nerf's default: known poses)
  identity         every camera at the world origin looking along +z (BARF's LLFF protocol; use space=ndc)
  noise            reference @ se3_exp(n), n ~ N(0, init_noise^2 I_6) (BARF's Blender protocol, see poses.py)
  <method>         run that registered method (its default preset) first and refine its poses
  <path>.json      refine the poses of an earlier run: reads the .npz beside the JSON (world_from_cam,
                   registered, K). Images that run did not register are left out and stay unregistered.
For another method's poses use preset `refine` (good init: field warm-up at frozen poses, small pose lr, prior) or
`refine_rough` (degrees off: larger lr, coarse-to-fine); with space=ndc the near/far then come from that run's
points or from flow triangulated with its poses (`ndc_bounds`, bounds.py), never from the reference.
The first usable camera is held fixed (the gauge; `fix_first`). Results are in the method's own frame (the initial
poses' frame, object-centred and rescaled internally, then mapped back).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from harness.core.errors import HarnessError
from harness.core.geometry import apply_sim3_to_poses, invert_pose, scale_intrinsics
from harness.core.method import MethodResult, StageTimer

_BASE = {
    "init": "identity",
    "init_noise": 0.15,
    "space": "box",            # box (object-centric) | ndc (forward-facing)
    "bound": 1.5,              # box half-size in units where cameras are ~4 from the object centre
    "near": 0.0,               # ndc: > 0 = this near depth (initial poses' units), 0 = from ndc_bounds
    "far": 0.0,                # ndc: > 0 = this far depth, 0 = from ndc_bounds
    "ndc_extent": 0.0,         # ndc: NDC x, y are divided by this (0 = auto: every training frustum inside the field)
    "ndc_bounds": "auto",      # ndc near/far source: auto | scene (LLFF bounds) | points (the init run's) | flow
                               # (dense flow triangulated with the initial poses); auto: scene for init=identity/
                               # reference/noise, else points when the init run has >= 100, else flow
    "max_size": 100,           # training images are area-downsampled so that max(H, W) <= max_size
    "field": "triplane",       # triplane | grid | mlp
    "grid_resolutions": [32, 64, 128, 256],
    "grid_channels": 4,
    "triplane_combine": "product",  # product (K-Planes) | concat
    "smooth_grad": True,       # triplane: continuous position gradient (smoothstep straight-through)
    "width": 64,
    "depth": 4,                # mlp field only
    "n_freqs": 6,              # mlp field only
    "steps": 3000,
    "n_rays": 1024,
    "n_samples": 32,
    "edge_fraction": 0.5,      # share of rays drawn where the image has gradient (the pose signal), rest uniform
    "lr_field": 0.02,
    "lr_field_end": 0.002,
    "lr_pose": 3e-3,
    "lr_pose_end": 1e-4,
    "pose_warmup": 0.0,        # fraction of the run before poses start to move
    "pose_prior": 0.0,         # weight of sum(xi^2) (mean over cameras) added to the MSE: holds poses near the init
    "c2f_start": 0.0,
    "c2f_end": 0.5,
    "white_background": True,
    "pose_pivot": "camera",    # camera: corrections rotate about the camera centre; object: about the point it looks at (box space)
    "fix_first": True,         # hold the first training camera fixed (the gauge). Also for init=noise: on lego
                               # (tiny) it gave 2.4 deg against 5.1 deg with every camera free
    "holdout_every": 0,        # > 0: every k-th image is held out for psnr_test (not registered)
    "n_test_views": 8,         # at most this many held-out views are rendered for psnr_test
    "test_pose_steps": 100,    # BARF's test-time pose refinement of held-out views (field frozen)
    "log_every": 100,
    "render_every": 500,
    "num_threads": 0,          # > 0: torch.set_num_threads for this run (1 is fastest on a busy 2-core CPU)
    "progress": True,
}


def _preset(**kw) -> dict:
    return {**_BASE, **kw}


class _NullRecorder:
    """Stands in for a Recorder when a nested method runs (init=<method>): every call is a no-op."""

    def __getattr__(self, name):
        return lambda *a, **k: None


def object_frame(world_from_cam: np.ndarray, distance: float = 4.0) -> tuple[np.ndarray, float]:
    """Centre c (3,) and scale s so that x -> s (x - c) puts the point nearest all optical axes at the origin
    and the cameras at mean distance `distance` from it. Degenerate (e.g. identity) poses give (0, 1).
    """
    centres = world_from_cam[:, :3, 3]
    axes = world_from_cam[:, :3, 2]
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c, a in zip(centres, axes):
        P = np.eye(3) - np.outer(a, a)
        A += P
        b += P @ c
    if np.linalg.cond(A) > 1e6:
        return np.zeros(3), 1.0
    target = np.linalg.solve(A, b)
    mean_dist = float(np.mean(np.linalg.norm(centres - target, axis=-1)))
    if mean_dist < 1e-9:
        return np.zeros(3), 1.0
    return target, distance / mean_dist


class NerfBase:
    """Shared implementation; subclasses set `refine_poses`, `learn_focal`, `coarse_to_fine`."""

    name = "nerf-base"
    description = ""
    refine_poses = True
    learn_focal = False
    coarse_to_fine = True
    presets: dict[str, dict] = {}

    def __init__(self, config: dict, device: str, seed: int):
        self.config = dict(config)
        self.device = device
        self.seed = int(seed)

    # ---------------------------------------------------------------------------------------------
    def _initial_poses(self, scene) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(world_from_cam_init (N, 4, 4), usable (N,) bool, K or None, the init run's points (M, 3) or None)
        for the `init` option."""
        init = str(self.config["init"])
        n = scene.n_images
        if init in ("reference", "noise"):
            if scene.world_from_cam is None:
                raise HarnessError(f"init={init}: scene {scene.name} has no reference poses")
            poses = scene.world_from_cam.copy()
            if init == "noise":
                from methods.nerf.poses import perturb_poses

                poses = perturb_poses(poses, float(self.config["init_noise"]), np.random.default_rng(self.seed))
            return poses, np.ones(n, bool), None, None
        if init == "identity":
            return np.repeat(np.eye(4)[None], n, 0), np.ones(n, bool), None, None
        if init.endswith(".json"):
            path = Path(init)
            npz = path.with_suffix(".npz")
            if not npz.is_file():
                raise HarnessError(f"init={init}: poses file {npz} not found (the runner writes it beside the JSON)")
            data = np.load(npz)
            try:
                poses, reg = np.asarray(data["world_from_cam"], np.float64), np.asarray(data["registered"], bool)
                K = np.asarray(data["K"], np.float64) if "K" in data else None
                points = np.asarray(data["points"], np.float64).reshape(-1, 3) if "points" in data else None
            except KeyError as exc:
                raise HarnessError(f"{npz}: missing key {exc}") from None
            if poses.shape != (n, 4, 4) or reg.shape != (n,):
                raise HarnessError(f"{npz}: poses for {len(reg)} images, scene {scene.name} has {n}")
            if path.is_file():
                meta = json.loads(path.read_text())
                if meta.get("n_images", n) != n:
                    raise HarnessError(f"{path}: run had {meta.get('n_images')} images, scene has {n}")
            return poses, reg, K, points
        from harness.app import registry

        if init not in registry.METHODS:
            raise HarnessError(
                f"init={init}: expected reference, identity, noise, a registered method or a results .json"
            )
        cls = registry.method_class(init)
        other = cls(dict(cls.presets["default"]), self.device, self.seed)
        res = other.run(scene, _NullRecorder())
        points = None if res.points is None else np.asarray(res.points, np.float64).reshape(-1, 3)
        return res.world_from_cam, res.registered.copy(), res.K, points

    # ---------------------------------------------------------------------------------------------
    def run(self, scene, recorder) -> MethodResult:
        from methods.nerf.trainer import NerfTrainer

        cfg = self.config
        timer = StageTimer()
        threads_before = torch.get_num_threads()
        if int(cfg["num_threads"]) > 0:
            torch.set_num_threads(int(cfg["num_threads"]))
        torch.manual_seed(self.seed)
        try:
            with timer("init"):
                init_poses, usable, K_init, init_points = self._initial_poses(scene)
            n = scene.n_images
            K_scene = scene.K if K_init is None else K_init
            # held-out views (never trained on, never registered): splits test/val when the scene has them
            holdout = np.zeros(n, bool)
            if scene.splits:
                for key in ("test", "val"):
                    for i in scene.splits.get(key, []):
                        holdout[int(i)] = True
                if holdout.all():
                    holdout[:] = False
            k = int(cfg["holdout_every"])
            if k > 0:
                holdout[::k] = True
            train = usable & ~holdout
            if train.sum() < 2:
                raise HarnessError(f"scene {scene.name}: fewer than 2 usable training images")
            with timer("prepare"):
                images, K = self._prepare_images(scene, K_scene)
                c, s = (np.zeros(3), 1.0)
                near_far = None
                if cfg["space"] == "box":
                    c, s = object_frame(init_poses[train])
                elif cfg["space"] == "ndc":
                    near, far, source = self._ndc_bounds(scene, init_poses, train, K_scene, init_points)
                    # another run's poses have an arbitrary scale: work in units where near = 1 (BARF rescales
                    # LLFF likewise), so the translation steps mean the same whatever that scale. The dataset's
                    # own frame (identity/reference/noise) stays in its units: the tiny preset's identity runs
                    # on fern were tuned there (near = 1 units gave 6.99 deg instead of 1.79 deg)
                    s = 1.0 if self._init_in_dataset_frame() else 1.0 / near
                    near_far = (near * s, far * s)
                    ndc_stats = {"ndc_near": near, "ndc_far": far, "ndc_bounds_source": source}
                norm_from_world = np.diag([s, s, s, 1.0])
                norm_from_world[:3, 3] = -s * c
                init_norm = norm_from_world @ np.where(np.isfinite(init_poses), init_poses, 0.0)
                init_norm[:, :3, :3] = np.where(np.isfinite(init_poses[:, :3, :3]), init_poses[:, :3, :3], np.eye(3))
                fixed = np.zeros(n, bool)
                if bool(cfg["fix_first"]):
                    fixed[np.flatnonzero(train)[0]] = True
                space = self._space(init_norm[np.flatnonzero(train)[0]], K[0], images.shape[1:3], near_far)
                if space.kind == "ndc":
                    from methods.nerf.bounds import ndc_extent

                    space.ndc_extent = float(cfg["ndc_extent"]) if float(cfg["ndc_extent"]) > 0 else ndc_extent(
                        init_norm[train], K[train], images.shape[2:0:-1], init_norm[np.flatnonzero(train)[0]],
                        *near_far)
                    ndc_stats["ndc_extent"] = space.ndc_extent
                pivot = None
                if cfg["pose_pivot"] == "object" and cfg["space"] == "box":
                    # depth of the object centre (the normalised origin) along each optical axis
                    pivot = np.einsum("ni,ni->n", -init_norm[:, :3, 3], init_norm[:, :3, 2]).clip(min=0.0)
                elif cfg["pose_pivot"] not in ("object", "camera"):
                    raise HarnessError(f"pose_pivot={cfg['pose_pivot']}: expected object or camera")
                trainer = NerfTrainer(cfg, images, K, init_norm, train, fixed, space, self.device, self.seed,
                                      self.refine_poses, self.learn_focal, self.coarse_to_fine, pivot)
            view = int(np.flatnonzero(train)[len(np.flatnonzero(train)) // 2])
            ref_norm = None
            if scene.world_from_cam is not None:
                ref_norm = scene.world_from_cam
            curve = self._train(trainer, scene, recorder, train, view, norm_from_world, timer)
            world_from_norm = np.linalg.inv(norm_from_world)
            poses_norm = trainer.current_poses()
            est = self._to_world(poses_norm, world_from_norm, s)
            stats: dict = {"steps": trainer.it, "iters_per_s": curve["iters_per_s"],
                           "psnr_train": curve["psnr_train"], "n_holdout": int(holdout.sum())}
            if near_far is not None:
                stats.update(ndc_stats)
            K_out = None
            if self.learn_focal:
                K_small = trainer.current_K()
                f_scale = float(K_small[0, 0, 0] / K[0, 0, 0])
                K_out = K_scene.copy()
                K_out[:, 0, 0] *= f_scale
                K_out[:, 1, 1] *= f_scale
                stats["focal_scale"] = f_scale
            with timer("test"):
                if holdout.any() and ref_norm is not None:
                    stats.update(self._psnr_test(trainer, scene, est, train, holdout, norm_from_world, s))
            if "rot_err_deg_curve_last" in curve:
                stats["barf_rot_deg_train_curve_last"] = curve["rot_err_deg_curve_last"]
            registered = train.copy()
            return MethodResult(est, registered, K=K_out, stats=stats, time_s=timer.times)
        finally:
            torch.set_num_threads(threads_before)

    # ---------------------------------------------------------------------------------------------
    def _prepare_images(self, scene, K_scene: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Images (N, h, w, 3) float32 downsampled to max_size and their intrinsics (N, 3, 3)."""
        h, w = scene.images[0].shape[:2]
        for im in scene.images:
            if im.shape[:2] != (h, w):
                raise HarnessError(f"scene {scene.name}: nerf methods need equal image sizes")
        f = min(1.0, int(self.config["max_size"]) / max(h, w))
        nh, nw = max(1, round(h * f)), max(1, round(w * f))
        if (nh, nw) != (h, w):
            imgs = [cv2.resize(im, (nw, nh), interpolation=cv2.INTER_AREA) for im in scene.images]
            K = scale_intrinsics(K_scene, nw / w, nh / h)
        else:
            imgs, K = list(scene.images), K_scene.copy()
        return np.stack(imgs).astype(np.float32) / 255.0, K

    def _init_in_dataset_frame(self) -> bool:
        """True when the initial poses are in the dataset's own frame and units (identity, reference, noise),
        False for another run's poses (arbitrary frame and scale)."""
        return str(self.config["init"]) in ("identity", "reference", "noise")

    def _ndc_bounds(self, scene, init_poses: np.ndarray, train: np.ndarray, K_scene: np.ndarray,
                    init_points: np.ndarray | None) -> tuple[float, float, str]:
        """(near, far, source) in the initial poses' units for space=ndc; never from the reference depths.

        --set near/far win; else `ndc_bounds`: scene (the dataset's LLFF bounds, valid in the reference frame,
        so only for init=identity/reference/noise, BARF's protocol), points (depths of the init run's sparse
        points in the initial cameras) or flow (dense flow on wide-baseline pairs triangulated with the initial
        poses: any init with parallax). Percentiles with margins (bounds.bounds_from_depths).
        """
        from methods.nerf.bounds import bounds_from_depths, flow_points, point_depths

        cfg = self.config
        near, far = float(cfg["near"]), float(cfg["far"])
        if near > 0 and far > 0:
            return near, far, "config"
        mode = str(cfg["ndc_bounds"])
        init = str(cfg["init"])
        own_frame = self._init_in_dataset_frame()
        if mode == "auto":
            if own_frame:
                mode = "scene"
            elif init_points is not None and len(init_points) >= 100:
                mode = "points"
            else:
                mode = "flow"
        if mode == "scene":
            if scene.bounds is None:
                raise HarnessError(f"space=ndc: scene {scene.name} has no near/far bounds; pass --set near=... far=...")
            if not own_frame:
                raise HarnessError(f"ndc_bounds=scene: init={init} has its own scale; use points or flow")
            b = np.asarray(scene.bounds, dtype=np.float64)
            lo, hi = 0.9 * float(b[:, 0].min()), 1.1 * float(b[:, 1].max())
        elif mode in ("points", "flow"):
            size_wh = scene.images[0].shape[1::-1]
            if mode == "points":
                if init_points is None or len(init_points) == 0:
                    raise HarnessError(f"ndc_bounds=points: init={init} has no points")
                pts = init_points
            else:
                pts = flow_points(scene.images, K_scene, init_poses, train)
            try:
                lo, hi = bounds_from_depths(point_depths(pts, init_poses, K_scene, size_wh, train))
            except ValueError as exc:
                raise HarnessError(
                    f"space=ndc, ndc_bounds={mode}: {exc} (init={init}); pass --set near=... far=...") from None
        else:
            raise HarnessError(f"ndc_bounds={mode}: expected auto, scene, points or flow")
        return (near if near > 0 else lo), (far if far > 0 else hi), mode

    def _space(self, ref_world_from_cam: np.ndarray, K: np.ndarray, hw, near_far: tuple[float, float] | None):
        """The trainer's Space; ndc: near_far in the normalised frame, NDC of the camera ref_world_from_cam."""
        from methods.nerf.trainer import Space

        cfg = self.config
        if cfg["space"] == "box":
            return Space("box", bound=float(cfg["bound"]))
        if cfg["space"] != "ndc":
            raise HarnessError(f"space={cfg['space']}: expected box or ndc")
        ref = torch.as_tensor(invert_pose(ref_world_from_cam), dtype=torch.float32)
        return Space("ndc", near=near_far[0], far=near_far[1], ref_from_world=ref, focal=float(K[0, 0]),
                     width=int(hw[1]), height=int(hw[0]))

    @staticmethod
    def _to_world(poses_norm: np.ndarray, world_from_norm: np.ndarray, s: float) -> np.ndarray:
        """Normalised-frame poses back to the initial poses' frame (rigid: rotations kept, centres unscaled)."""
        return apply_sim3_to_poses(poses_norm, np.eye(3), world_from_norm[:3, 3], 1.0 / s)

    # ---------------------------------------------------------------------------------------------
    def _train(self, trainer, scene, recorder, train, view, norm_from_world, timer) -> dict:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        from harness.core.metrics import barf_errors
        from methods.nerf.trainer import psnr_from_mse

        cfg = self.config
        steps = int(cfg["steps"])
        log_every, render_every = max(1, int(cfg["log_every"])), max(1, int(cfg["render_every"]))
        sizes = [scene.image_size(i) for i in range(scene.n_images)]
        world_from_norm = np.linalg.inv(norm_from_world)
        s = norm_from_world[0, 0]
        out: dict = {}
        acc, acc_n = 0.0, 0
        K_log = scene.K

        def log(step: int) -> None:
            recorder.set_step(step)
            est = self._to_world(trainer.current_poses(), world_from_norm, s)
            if scene.world_from_cam is not None:
                rot, trans = barf_errors(est, scene.world_from_cam, train)
                recorder.log_scalar("barf_rot_deg", float(rot.mean()))
                recorder.log_scalar("barf_trans_x100", float(100 * trans.mean()))
                out["rot_err_deg_curve_last"] = float(rot.mean())
                out.setdefault("curve", []).append((step, float(rot.mean())))
            recorder.log_cameras(est, K_log, sizes, train)

        progress = Progress(TextColumn("[bold]" + self.name), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                            disable=not bool(cfg["progress"]), transient=True)
        t_start = time.perf_counter()
        with timer("train"), progress:
            task = progress.add_task("train", total=steps, info="")
            log(0)
            for it in range(1, steps + 1):
                mse = trainer.step()
                acc += mse
                acc_n += 1
                if it % log_every == 0 or it == steps:
                    psnr = psnr_from_mse(acc / acc_n)
                    recorder.set_step(it)
                    recorder.log_scalar("loss", acc / acc_n)
                    recorder.log_scalar("psnr_train", psnr)
                    recorder.log_scalar("c2f_alpha", trainer.alpha())
                    recorder.log_scalar("lr_pose", trainer.opt_pose.param_groups[0]["lr"] if trainer.opt_pose else 0.0)
                    info = f"psnr {psnr:.2f}"
                    if trainer.opt_pose is not None or it == steps:
                        log(it)
                        if "rot_err_deg_curve_last" in out:
                            info += f" rot {out['rot_err_deg_curve_last']:.2f} deg"
                    progress.update(task, completed=it, info=info)
                    out["psnr_train"] = psnr
                    acc, acc_n = 0.0, 0
                if it % render_every == 0 or it == steps:
                    rgb, depth = trainer.render_image(view)
                    recorder.set_step(it)
                    recorder.log_image(f"render/{view}/rgb", (rgb * 255).astype(np.uint8))
                    recorder.log_depth(f"render/{view}/depth", depth / max(s, 1e-12))
        out["iters_per_s"] = steps / max(time.perf_counter() - t_start, 1e-9)
        return out

    def _psnr_test(self, trainer, scene, est, train, holdout, norm_from_world, s) -> dict:
        """PSNR on held-out views: reference poses mapped into our frame by BARF's Procrustes alignment of the
        training cameras, then `test_pose_steps` of photometric pose refinement with the field frozen."""
        from harness.core.metrics import barf_alignment
        from methods.nerf.trainer import psnr_from_mse

        idx = np.flatnonzero(holdout)
        m = int(self.config["n_test_views"])
        if m > 0 and len(idx) > m:
            idx = idx[np.round(np.linspace(0, len(idx) - 1, m)).astype(int)]
        R, t, sc = barf_alignment(est, scene.world_from_cam, train)
        # inverse Sim(3): reference frame -> our frame, then into the normalised frame
        Rt = R.T
        ours = apply_sim3_to_poses(scene.world_from_cam[idx], Rt, -Rt @ t / sc, 1.0 / sc)
        start = apply_sim3_to_poses(ours, np.eye(3), norm_from_world[:3, 3], s)
        refined = trainer.refine_test_poses(idx, start, int(self.config["test_pose_steps"]))
        psnrs = []
        for j, i in enumerate(idx):
            rgb, _ = trainer.render_image(int(i), torch.as_tensor(refined[j]))
            target = trainer.images[int(i)].view(trainer.h, trainer.w, 3).cpu().numpy()
            psnrs.append(psnr_from_mse(float(np.mean((rgb - target) ** 2))))
        return {"psnr_test": float(np.mean(psnrs)), "n_test_views": len(idx)}


# tiny: sized for ~15 minutes on a 2-core CPU (100 px, 2048 rays x 16 samples in the box, tri-planes
# 16..128); medium: 100 px, more samples and steps; paper: BARF's own scale (MLP field, 400 px, 200k steps, GPU).
_TINY = dict(max_size=100, n_rays=2048, n_samples=16, grid_resolutions=[16, 32, 64, 128], steps=6000,
             lr_pose=2e-2, lr_pose_end=2e-4, c2f_end=0.8, edge_fraction=0.5, smooth_grad=False, num_threads=1)
_MEDIUM = dict(max_size=100, n_rays=4096, n_samples=32, grid_resolutions=[16, 32, 64, 128, 256], steps=20000,
               lr_pose=5e-3, lr_pose_end=1e-4, c2f_end=0.8, edge_fraction=0.5, smooth_grad=False)
# refine: a good init (another method's poses). The usual two-step practice: the field first fits at the frozen
# initial poses (pose_warmup), then the poses move with a small lr and a prior that holds them near the init;
# every grid level open from the start (a coarse-to-fine restart would blur the field that pins the poses).
# 200 px (at 100 px a pixel on fern is ~0.7 deg; 400 px was no better in 1500 steps), 32 samples and smooth grid
# gradients: on synthetic-forward from sfm they lifted psnr_train at the end of the warm-up from 27.3 to 31.6 dB,
# and the rotation error after the release went 0.13 -> 0.12 deg instead of 0.13 -> 0.62.
_REFINE = dict(_TINY, max_size=200, grid_resolutions=[32, 64, 128, 256], n_samples=32, smooth_grad=True,
               steps=2000, pose_warmup=0.4, c2f_start=0.0, c2f_end=0.0, lr_pose=1e-3, lr_pose_end=1e-5,
               pose_prior=10.0)
# refine_rough: a rough init (degrees off, e.g. transnet's chain): the refine field, a 10x larger pose lr, no prior,
# a short warm-up and coarse-to-fine over the first 60 % (on fern from transnet chain=graph: 26.9 -> 5.3 deg).
_REFINE_ROUGH = dict(_REFINE, lr_pose=1e-2, lr_pose_end=1e-4, pose_prior=0.0, pose_warmup=0.1, c2f_end=0.6)
_PAPER = dict(field="mlp", width=256, depth=8, n_freqs=10, steps=200000, max_size=400, n_rays=1024,
              n_samples=128, lr_field=5e-4, lr_field_end=1e-4, lr_pose=1e-3, lr_pose_end=1e-5, c2f_start=0.1,
              c2f_end=0.5, edge_fraction=0.0)


class Barf(NerfBase):
    name = "barf"
    description = "BARF: NeRF with joint se(3) pose refinement and coarse-to-fine encoding (torch)"
    presets = {
        "default": _preset(**_TINY),
        "tiny": _preset(**_TINY),
        "medium": _preset(**_MEDIUM),
        "paper": _preset(**_PAPER),
        "refine": _preset(**_REFINE),
        "refine_rough": _preset(**_REFINE_ROUGH),
        # the smallest run that exercises everything (tests/test_all_methods.py)
        "test": _preset(**{**_TINY, "steps": 20, "n_rays": 128, "n_samples": 8, "max_size": 32,
                           "grid_resolutions": [8, 16], "log_every": 10, "render_every": 10, "progress": False}),
    }


class NerfMM(NerfBase):
    name = "nerfmm"
    description = "NeRF--: NeRF with joint pose and focal-length refinement, no coarse-to-fine (torch)"
    coarse_to_fine = False
    learn_focal = True
    presets = {k: dict(v) for k, v in Barf.presets.items()}


class Nerf(NerfBase):
    name = "nerf"
    description = "NeRF with the initial poses frozen (known poses by default) (torch)"
    refine_poses = False
    coarse_to_fine = False
    # known poses: held-out views are rendered at their (aligned) reference poses without test-time refinement
    presets = {k: {**v, "init": "reference", "test_pose_steps": 0} for k, v in Barf.presets.items()}
