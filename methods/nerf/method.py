"""Harness methods: `barf` (BARF, coarse-to-fine pose refinement), `nerfmm` (NeRF--: poses and focal, no
coarse-to-fine) and `nerf` (poses frozen). One base class; the three differ in three switches.

Initial poses (`init`):
  identity         every camera at the first camera: the world origin looking along +z (BARF's LLFF protocol;
                   in ndc, which space=auto picks on LLFF scenes: near = 1 is then the unit of length and far =
                   infinity, ndc_bounds=unbounded). Three starts by default (`starts`, `mirror_start`): two
                   seeds and the depth mirror of the better, since some seeds fall into the depth-reversed
                   mirror of the camera layout or another lost basin; the start that fits the images better
                   goes on
  noise            reference @ se3_exp(n), n ~ N(0, init_noise^2 I_6) (BARF's Blender protocol, see poses.py);
                   declares the reference poses
  reference        the scene's reference poses (nerf's default: known poses); declares the reference poses
  <method>         another registered method's poses: the runner runs it first (a recorded stage of its own)
  <path>.json      an earlier run's poses: the runner loads the .npz beside the JSON
The last two reach the method as `inputs.initial` (harness.core.scene.InitialEstimate); images that stage did not
register are left out and stay unregistered.
For another method's poses use preset `refine` (good init: field warm-up at frozen poses, small pose lr, prior) or
`refine_rough` (degrees off: larger lr, coarse-to-fine); with space=ndc the near/far then come from that run's
points or from flow triangulated with its poses (`ndc_bounds`, bounds.py), never from the reference.
The first usable camera is held fixed (the gauge; `fix_first`), except under init=noise and init=identity (every
camera free, BARF's choice: the evaluation's Sim(3) alignment fixes the gauge). Results are in the method's
own frame (the initial poses' frame, object-centred and rescaled internally, then mapped back).

Evaluation goes through the probe: BARF's rotation/translation errors of the training cameras at every log step
(`probe.poses(..., protocol="barf")`, the curve in the results' "evaluation") and the PSNR of held-out views
rendered at their aligned reference poses (`probe.evaluate("psnr_test", ...)`).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from harness.core.errors import HarnessError
from harness.core.geometry import apply_sim3_to_poses, invert_pose, scale_intrinsics
from harness.core.method import Method, MethodResult, StageTimer
from harness.core.options import Options, option

# init values the method handles itself; any other value names an earlier stage that the runner resolves
INIT_BUILTIN = ("identity", "noise", "reference")
# the recording gets the cameras at most this many times along step (plus the last step); see NerfBase._train
MAX_CAMERA_LOGS = 20
# starts > 1 or mirror_start: the starts are compared by their mean loss over this many steps before the
# comparison
START_WINDOW = 250


# ndc works in units where near = 1; the tiny preset was tuned on fern in its dataset's units, where near is 15.3.
# Its translation steps (pose_trans_scale, auto) and rendering intervals (ndc_density_scale) are therefore measured in
# near / NDC_STEP_UNITS, which is about what fern's dataset units were.
NDC_STEP_UNITS = 16.0


@dataclass(frozen=True)
class NerfOptions(Options):
    """Options of barf / nerfmm / nerf. The defaults are the `tiny` preset (sized for a 2-core CPU)."""

    init: str = option("identity", "initial poses: identity | noise | reference, or a registered method or a "
                       "results .json whose poses the runner passes in (see methods/nerf/method.py)")
    init_noise: float = option(0.15, "init=noise: standard deviation of the se(3) perturbation (rad / units)",
                               minimum=0.0)
    space: str = option("auto", "field space: box (object-centric), ndc (forward-facing) or auto (ndc for a "
                        "forward-facing capture: init=identity, LLFF bounds with a dataset-frame init, or initial "
                        "poses looking within 45 deg of one direction; else box; see choose_space)", choices=("auto", "box", "ndc"))
    bound: float = option(1.5, "box half-size in units where cameras are ~4 from the object centre", minimum=0.01)
    near: float = option(0.0, "ndc: > 0 = this near depth (initial poses' units), 0 = from ndc_bounds", minimum=0.0)
    far: float = option(0.0, "ndc: > 0 = this far depth, 0 = from ndc_bounds", minimum=0.0)
    ndc_extent: float = option(0.0, "ndc: NDC x, y are divided by this (0 = auto: every training frustum inside "
                               "the field)", minimum=0.0)
    ndc_bounds: str = option("auto", "ndc near/far source: unbounded (near = 1 is the unit, far = infinity: "
                             "NeRF's NDC), scene (the dataset's LLFF bounds), points (the init run's), flow (dense "
                             "flow triangulated with the initial poses); auto: unbounded for init=identity, scene "
                             "for reference/noise, else points when the init run has >= 100, else flow",
                             choices=("auto", "unbounded", "scene", "points", "flow"))
    max_size: int | None = option(None, "training images are area-downsampled so that max(H, W) <= max_size (0: "
                                  "as loaded, the resolution an init stage such as sfm worked at; none: auto, 100 "
                                  "in the box, 200 in ndc; trainer.AUTO_BY_SPACE)", minimum=0)
    field: str = option("triplane", "radiance field: triplane (K-Planes style), grid (dense 3D grids) or mlp "
                        "(BARF's positional-encoding MLP)", choices=("triplane", "grid", "mlp"))
    grid_resolutions: list[int] = option([16, 32, 64, 128], "triplane / grid: resolution of each level, coarse to "
                                         "fine (the coarse-to-fine bands)", minimum=2)
    grid_channels: int = option(4, "triplane / grid: feature channels per level", minimum=1)
    triplane_combine: str = option("product", "triplane: combine the three planes by product (K-Planes) or concat",
                                   choices=("product", "concat"))
    smooth_grad: bool = option(False, "triplane: continuous position gradient (smoothstep straight-through)")
    width: int = option(64, "decoder (triplane / grid) or MLP width", minimum=1)
    depth: int = option(4, "mlp field only: hidden layers", minimum=1)
    n_freqs: int = option(6, "mlp field only: positional-encoding frequency bands", minimum=1)
    steps: int | None = option(None, "training iterations (none: auto, 12000 in the box and in ndc, whose rays "
                               "carry 16 stratified samples (48 from half-way) against the box's 8 + 24; "
                               "trainer.AUTO_BY_SPACE)", minimum=1)
    # steps, rays and samples: none = auto, per field space (methods/nerf/trainer.py AUTO_BY_SPACE): 12000 steps of
    # 1024 rays x (8 stratified + 24 importance) samples in the box, 12000 of 1024 x 16 stratified in ndc (48 from
    # half-way: n_samples_late)
    n_rays: int | None = option(None, "rays per iteration (none: auto, 1024 in the box and in ndc)", minimum=1)
    n_samples: int | None = option(None, "stratified samples per ray, one per equal bin of its interval (none: "
                                   "auto, 8 in the box, 16 in ndc)", minimum=1)
    n_importance: int | None = option(None, "more samples per ray drawn where a pass without gradients over the "
                                      "stratified ones puts the rendering weight (NeRF's hierarchical sampling, "
                                      "one field; 0: off; none: auto, 24 in the box, 0 in ndc)", minimum=0)
    importance_from: float = option(0.0, "fraction of the run before which a ray's n_samples + n_importance "
                                    "samples are all stratified (no first pass), after which n_importance of "
                                    "them follow the first pass's weights; 0: from the start", minimum=0.0,
                                    maximum=1.0)
    n_samples_late: int | None = option(None, "> 0: from `samples_late_from` (fraction of the run) on, rays carry "
                                        "this many stratified samples instead of n_samples (a finer quadrature "
                                        "once the poses have found their basin); 0: off; none: auto, 48 in ndc "
                                        "when n_samples is auto too, else off", minimum=0)
    samples_late_from: float = option(0.5, "fraction of the run where n_samples_late takes over", minimum=0.0,
                                      maximum=1.0)
    edge_fraction: float = option(0.5, "share of rays drawn where the image has gradient (the pose signal), rest "
                                  "uniform", minimum=0.0, maximum=1.0)
    balanced_images: bool | None = option(None, "every training image gets the same number of rays each step "
                                          "(+-1 in the uniform and in the edge share), instead of a random image "
                                          "per ray (none: auto, on in ndc, off in the box)")
    lr_field: float = option(0.02, "field Adam learning rate at the start (decays exponentially to lr_field_end, "
                             "held at lr_field_floor)", minimum=1e-12)
    lr_field_end: float = option(0.002, "field learning rate at the end", minimum=1e-12)
    lr_field_floor: float | None = option(None, "from start_steps of the run on (where starts are compared) the "
                                          "field learning rate is held at least at this multiple of lr_field (0: "
                                          "it decays to lr_field_end; above 1: lifted past its start; none: auto, "
                                          "in ndc 1.5 for barf and 1.0 for nerfmm and nerf, 0 in the box; "
                                          "trainer.AUTO_BY_SPACE, Barf.auto_by_space)", minimum=0.0, maximum=4.0)
    lr_pose: float = option(2e-2, "pose (and focal) Adam learning rate at the start", minimum=1e-12)
    lr_pose_end: float | None = option(None, "pose learning rate at the end (none: auto, 2e-4 in the box, 2e-3 in "
                                       "ndc, where the last common tilt of the orientations is still moving late; "
                                       "trainer.AUTO_BY_SPACE)", minimum=1e-12)
    pose_layout: bool = option(False, "one more learned rotation shared by the free cameras that turns their "
                               "centres about an anchor (the fixed cameras' mean centre, else all cameras') and "
                               "keeps their orientations: the forward-facing weak mode as one coordinate "
                               "(poses.PoseCorrections; off by default: it helps barf on fern a little, ties on "
                               "synthetic-forward and hurts NeRF--; methods/nerf/README.md, stop 25)")
    pose_warmup: float = option(0.0, "fraction of the run before poses start to move", minimum=0.0, maximum=1.0)
    starts: int | None = option(None, "train this many starts (the run's seed, then seeds drawn from it) for "
                                "start_steps each, and go on with the first unless another fits the images "
                                "start_margin_db better (psnr over the last 250 of those steps): from identity a "
                                "forward-facing capture has a depth-reversed basin that some seeds fall into "
                                "(methods/nerf/README.md, stop 28); none: auto, 2 from init=identity, else 1",
                                minimum=1)
    mirror_start: bool | None = option(None, "one more start, trained as long as the others: the depth mirror "
                                       "(poses.depth_mirror) of the best start's poses at start_steps, with a new "
                                       "field; it goes on instead only if it fits the images start_margin_db "
                                       "better. The depth-reversed basin is that mirror, so a reversed start's "
                                       "mirror lands in the right one (methods/nerf/README.md, stop 29); none: "
                                       "auto, on from init=identity in ndc (a forward-facing rig)")
    start_steps: float = option(0.2, "starts > 1 or mirror_start: fraction of the run each start trains before they "
                                "are compared", minimum=0.0, maximum=1.0)
    start_margin_db: float = option(0.25, "starts > 1 or mirror_start: psnr_train [dB] by which another start must "
                                    "beat the first, and the mirror the best (a tie band; why 0.25: "
                                    "methods/nerf/README.md, stop 29)", minimum=0.0)
    pose_prior: float = option(0.0, "weight of |twist|^2 (rad^2 + scene units^2, mean over cameras) added to the "
                               "MSE: holds poses near the init", minimum=0.0)
    pose_trans_scale: float = option(0.0, "translation step against the rotation step (twist translation = this "
                                     "x the learned parameter; ndc units: near = 1); 0 = auto: 1/16 in ndc, 1 in "
                                     "box", minimum=0.0)
    # 01468c6 moved every ndc scene to near = 1 units and so shrank fern's intervals 15x, which the field's
    # softplus density could not make up for (fern from identity 1.93 -> 7.06 deg, restored to 1.81 by measuring
    # them in near / NDC_STEP_UNITS). The refine presets were tuned in near units (ndc_density_scale = 1).
    ndc_density_scale: float = option(NDC_STEP_UNITS, "ndc: the volume-rendering intervals (opacity 1 - exp(-sigma "
                                      "delta)) are measured in units of near / this", minimum=1e-6)
    occupancy: bool = option(False, "skip samples in cells an occupancy grid marks empty (fewer field calls)")
    occupancy_resolution: int = option(64, "occupancy grid cells per side", minimum=2)
    occupancy_threshold: float = option(0.005, "a cell is empty when a sample there would have opacity below "
                                        "this", minimum=0.0, maximum=1.0)
    occupancy_start: float = option(0.05, "fraction of the run before samples are culled", minimum=0.0,
                                    maximum=1.0)
    occupancy_every: int = option(16, "steps between occupancy-grid refreshes", minimum=1)
    blur_start: float = option(0.0, "coarse-to-fine in image space: the training targets are blurred by this "
                               "Gaussian sigma [px of the training images] at step 0, less and less until "
                               "blur_end (0: off)", minimum=0.0)
    blur_end: float = option(0.5, "fraction of the run where the targets' blur reaches 0", minimum=0.0, maximum=1.0)
    c2f_start: float = option(0.0, "coarse-to-fine: fraction of the run where the bands start to open (barf)",
                              minimum=0.0, maximum=1.0)
    c2f_end: float = option(0.8, "coarse-to-fine: fraction of the run where every band is open (<= c2f_start: "
                            "all open from c2f_start)", minimum=0.0, maximum=1.0)
    white_background: bool = option(True, "composite rays on a white background (Blender scenes)")
    pose_pivot: str = option("camera", "camera: corrections rotate about the camera centre; object: about the "
                             "point it looks at (box space)", choices=("camera", "object"))
    fix_first: str = option("auto", "hold the first training camera fixed (the gauge): true, false, or auto: "
                            "free for init=noise (every initial pose carries noise, and a held camera keeps its "
                            "own) and init=identity (held, the first camera ended the worst placed), held for reference "
                            "and another run's poses", choices=("auto", "true", "false"))
    holdout_every: int = option(0, "> 0: every k-th image is held out for psnr_test (not registered)", minimum=0)
    n_test_views: int = option(8, "at most this many held-out views are rendered for psnr_test (0: all)",
                               minimum=0)
    test_pose_steps: int = option(100, "BARF's test-time pose refinement of held-out views (field frozen)",
                                  minimum=0)
    log_every: int = option(100, "steps between logged losses, cameras and pose-error probes", minimum=1)
    render_every: int = option(500, "steps between rendered views in the recording", minimum=1)
    num_threads: int = option(1, "> 0: torch.set_num_threads for this run (1 is fastest on a busy 2-core CPU)",
                              minimum=0)
    progress: bool = option(True, "show a progress bar")


FORWARD_FACING_DEG = 45.0


def choose_space(init: str, has_bounds: bool, world_from_cam: np.ndarray) -> tuple[str, str]:
    """(box | ndc, why) for space=auto.

    init identity: ndc always. Every camera starts at the first, which only means something for a forward-facing
    capture (BARF's LLFF protocol); a box would be centred on the cameras themselves (object_frame of identical
    poses), with the scene outside it. init noise / reference (the dataset's own frame): ndc when the scene carries
    LLFF near/far bounds (a forward-facing capture in the LLFF layout), else box (Blender, synthetic scenes). An init
    from another run: ndc when every initial optical axis (world_from_cam (N, 4, 4), the third rotation column) lies
    within FORWARD_FACING_DEG of their mean direction, else box (orbits and hemispheres spread far wider). NDC needs
    the scene in front of the first camera; a box around an object suits views from all sides.
    """
    if init == "identity":
        return "ndc", "identity: every camera at the first (forward-facing protocol)"
    if init in INIT_BUILTIN:
        return ("ndc", "LLFF bounds") if has_bounds else ("box", "no LLFF bounds")
    axes = world_from_cam[:, :3, 2]
    axes = axes[np.isfinite(axes).all(1)]
    mean = axes.sum(0)
    if len(axes) == 0 or np.linalg.norm(mean) < 1e-9:
        return "box", "initial optical axes spread over every direction"
    mean /= np.linalg.norm(mean)
    spread = float(np.degrees(np.arccos(np.clip(axes @ mean, -1.0, 1.0))).max())
    if spread <= FORWARD_FACING_DEG:
        return "ndc", f"initial optical axes within {spread:.0f} deg of their mean"
    return "box", f"initial optical axes spread {spread:.0f} deg from their mean"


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


class NerfBase(Method):
    """Shared implementation; subclasses set `refine_poses`, `learn_focal`, `coarse_to_fine`."""

    name = "nerf-base"
    description = ""
    Options = NerfOptions
    min_images = 2
    init_option = "init"
    init_builtin = INIT_BUILTIN
    refine_poses = True
    learn_focal = False
    coarse_to_fine = True

    # this method's autos where they differ from trainer.AUTO_BY_SPACE's, per field space (for options left at None)
    auto_by_space: dict = {}

    def __init__(self, options: NerfOptions, device: str = "cpu", seed: int = 0) -> None:
        super().__init__(options, device, seed)
        # the trainer and the field read a plain dict (they are also driven directly by tests and benchmarks)
        self.config = options.to_dict()

    def resolved_config(self, kind: str) -> dict:
        """self.config with the options left at None (auto) set for field space `kind`: this method's
        auto_by_space first, then trainer.AUTO_BY_SPACE."""
        from methods.nerf.trainer import resolve_auto

        own = {k: v for k, v in self.auto_by_space.get(kind, {}).items() if self.config.get(k) is None}
        return resolve_auto({**self.config, **own}, kind)

    @classmethod
    def reference_needs(cls, options: NerfOptions) -> frozenset[str]:
        """init=noise perturbs the reference poses and init=reference starts from them; nothing else is read."""
        return frozenset({"poses"}) if options.init in ("noise", "reference") else frozenset()

    # ---------------------------------------------------------------------------------------------
    def _initial_poses(self, inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, np.ndarray | None]:
        """(world_from_cam_init (N, 4, 4), usable (N,) bool, K or None, the init stage's points (M, 3) or None)
        for the `init` option: built in (identity, noise, reference) or the runner's `inputs.initial`."""
        init = self.options.init
        n = inputs.n_images
        if init in ("reference", "noise"):
            poses = inputs.reference.poses()
            if init == "noise":
                from methods.nerf.poses import perturb_poses

                poses = perturb_poses(poses, self.options.init_noise, np.random.default_rng(self.seed))
            return poses, np.ones(n, bool), None, None
        if init == "identity":
            return np.repeat(np.eye(4)[None], n, 0), np.ones(n, bool), None, None
        initial = inputs.initial
        if initial is None:
            raise HarnessError(f"init={init}: no initial poses given (expected {', '.join(self.init_builtin)}, "
                               "or a method or results .json that the runner resolves)")
        poses = np.asarray(initial.world_from_cam, np.float64)
        registered = np.asarray(initial.registered, bool)
        if poses.shape != (n, 4, 4) or registered.shape != (n,):
            raise HarnessError(f"init={init}: initial poses for {len(registered)} images, scene {inputs.name} "
                               f"has {n}")
        points = None if initial.points is None else np.asarray(initial.points, np.float64).reshape(-1, 3)
        return poses, registered.copy(), initial.K, points

    # ---------------------------------------------------------------------------------------------
    def run(self, inputs, recorder, probe) -> MethodResult:
        from methods.nerf.trainer import NerfTrainer

        opts = self.options
        timer = StageTimer()
        threads_before = torch.get_num_threads()
        if opts.num_threads > 0:
            torch.set_num_threads(opts.num_threads)
        torch.manual_seed(self.seed)
        try:
            with timer("init"):
                init_poses, usable, K_init, init_points = self._initial_poses(inputs)
            n = inputs.n_images
            K_scene = inputs.K if K_init is None else K_init
            # held-out views (never trained on, never registered): splits test/val when the scene has them
            holdout = np.zeros(n, bool)
            if inputs.splits:
                for key in ("test", "val"):
                    for i in inputs.splits.get(key, []):
                        holdout[int(i)] = True
                if holdout.all():
                    holdout[:] = False
            if opts.holdout_every > 0:
                holdout[::opts.holdout_every] = True
            train = usable & ~holdout
            if train.sum() < 2:
                raise HarnessError(f"scene {inputs.name}: fewer than 2 usable training images")
            with timer("prepare"):
                kind, why = (opts.space, "as set") if opts.space != "auto" else choose_space(
                    opts.init, inputs.bounds is not None, init_poses[train])
                # the autos of this field space, resolved once: max_size is needed before the images exist, and the
                # trainer gets the resolved config (its own resolve_auto is then a no-op)
                resolved = self.resolved_config(kind)
                max_size = int(resolved["max_size"])
                images, K = self._prepare_images(inputs, K_scene, max_size)
                c, s = (np.zeros(3), 1.0)
                near_far = None
                if kind == "box":
                    c, s = object_frame(init_poses[train])
                else:
                    near, far, source = self._ndc_bounds(inputs, init_poses, train, K_scene, init_points)
                    # work in units where near = 1 (BARF rescales LLFF likewise): the poses' scale is arbitrary
                    # (another run's, or none at all for identity), and in these units a translation step
                    # (pose_trans_scale) means the same on every scene
                    s = 1.0 / near
                    near_far = (1.0, far * s)
                    ndc_stats = {"ndc_near": near, "ndc_far": far if np.isfinite(far) else None,
                                 "ndc_bounds_source": source}
                norm_from_world = np.diag([s, s, s, 1.0])
                norm_from_world[:3, 3] = -s * c
                init_norm = norm_from_world @ np.where(np.isfinite(init_poses), init_poses, 0.0)
                init_norm[:, :3, :3] = np.where(np.isfinite(init_poses[:, :3, :3]), init_poses[:, :3, :3], np.eye(3))
                fixed = np.zeros(n, bool)
                if self._hold_first():
                    fixed[np.flatnonzero(train)[0]] = True
                space = self._space(kind, init_norm[np.flatnonzero(train)[0]], K[0], images.shape[1:3], near_far)
                if space.kind == "ndc":
                    from methods.nerf.bounds import ndc_extent

                    space.ndc_extent = opts.ndc_extent if opts.ndc_extent > 0 else ndc_extent(
                        init_norm[train], K[train], images.shape[2:0:-1], init_norm[np.flatnonzero(train)[0]],
                        *near_far)
                    ndc_stats["ndc_extent"] = space.ndc_extent
                pivot = None
                if opts.pose_pivot == "object" and kind == "box":
                    # depth of the object centre (the normalised origin) along each optical axis
                    pivot = np.einsum("ni,ni->n", -init_norm[:, :3, 3], init_norm[:, :3, 2]).clip(min=0.0)
                # translation steps: near / NDC_STEP_UNITS per radian of rotation step in ndc (with identity on
                # fern this is what the dataset's units gave, near 15.3: 1.79 deg, against 6.99 deg with 1);
                # 1 in the box (cameras ~4 from the centre), where lego was tuned
                trans_scale = opts.pose_trans_scale or (1.0 / NDC_STEP_UNITS if kind == "ndc" else 1.0)
                config = {**resolved, "pose_trans_scale": trans_scale}

                def make_trainer(seed: int, world_from_cam: np.ndarray | None = None) -> NerfTrainer:
                    """A trainer from the run's initial poses, or from `world_from_cam` (N, 4, 4) in the
                    normalised frame (a mirrored start)."""
                    return NerfTrainer(config, images, K, init_norm if world_from_cam is None else world_from_cam,
                                       train, fixed, space, self.device, seed, self.refine_poses, self.learn_focal,
                                       self.coarse_to_fine, pivot)

                trainer = make_trainer(self.seed)
            view = int(np.flatnonzero(train)[len(np.flatnonzero(train)) // 2])
            curve = self._train(trainer, inputs, recorder, probe, train, view, norm_from_world, timer, make_trainer)
            trainer = curve.pop("trainer")
            world_from_norm = np.linalg.inv(norm_from_world)
            est = self._to_world(trainer.current_poses(), world_from_norm, s)
            stats: dict = {"space": kind, "space_reason": why, "fix_first": bool(fixed.any()),
                           # the rays and samples resolved for this space (auto: trainer.AUTO_BY_SPACE)
                           **{k: int(trainer.cfg[k]) for k in ("n_rays", "n_samples", "n_importance",
                                                                 "n_samples_late")},
                           "lr_pose_end": float(trainer.cfg["lr_pose_end"]),
                           "lr_field_floor": float(trainer.cfg["lr_field_floor"]), "max_size": max_size,
                           "train_size": [int(trainer.h), int(trainer.w)],
                           "pose_layout": bool(trainer.cfg["pose_layout"]),
                           "steps": trainer.it, "iters_per_s": curve["iters_per_s"],
                           "psnr_train": curve["psnr_train"], "n_holdout": int(holdout.sum())}
            if "starts" in curve:
                stats["starts"] = curve["starts"]
            if near_far is not None:
                stats.update(ndc_stats)
            if trainer.occupancy is not None:  # the share of the training samples the field evaluated
                stats["samples_evaluated"] = trainer.samples_evaluated / max(trainer.samples_drawn, 1)
            K_out = None
            if self.learn_focal:
                K_small = trainer.current_K()
                f_scale = float(K_small[0, 0, 0] / K[0, 0, 0])
                K_out = K_scene.copy()
                K_out[:, 0, 0] *= f_scale
                K_out[:, 1, 1] *= f_scale
                stats["focal_scale"] = f_scale
            if holdout.any():  # scored by the runner's probe (a NullProbe skips it)
                probe.evaluate("psnr_test", lambda reference: self._psnr_test(
                    trainer, reference.world_from_cam, est, train, holdout, norm_from_world, s))
            return MethodResult(est, train.copy(), K=K_out, stats=stats, time_s=timer.times)
        finally:
            torch.set_num_threads(threads_before)

    # ---------------------------------------------------------------------------------------------
    def _prepare_images(self, inputs, K_scene: np.ndarray, max_size: int) -> tuple[np.ndarray, np.ndarray]:
        """Images (N, h, w, 3) float32 area-downsampled so that max(h, w) <= max_size (0: as loaded) and their
        intrinsics (N, 3, 3)."""
        h, w = inputs.images[0].shape[:2]
        for im in inputs.images:
            if im.shape[:2] != (h, w):
                raise HarnessError(f"scene {inputs.name}: nerf methods need equal image sizes")
        f = 1.0 if max_size == 0 else min(1.0, max_size / max(h, w))
        nh, nw = max(1, round(h * f)), max(1, round(w * f))
        if (nh, nw) != (h, w):
            imgs = [cv2.resize(im, (nw, nh), interpolation=cv2.INTER_AREA) for im in inputs.images]
            K = scale_intrinsics(K_scene, nw / w, nh / h)
        else:
            imgs, K = list(inputs.images), K_scene.copy()
        return np.stack(imgs).astype(np.float32) / 255.0, K

    def _hold_first(self) -> bool:
        """fix_first resolved: auto holds the first camera except for init=noise and init=identity, where every
        camera is free and the evaluation's Sim(3) alignment fixes the gauge (BARF's choice).

        noise: the held camera keeps its own perturbation, which the rest then bend towards: on lego (tiny, seeds
        0, 1, 2) camera 0 ended 4.2, 14.5 and 26.7 deg off (its noise: 5.6, 14.2, 27.9) and the mean translation
        error was 2.13 / 3.07 / 4.53 x100 against 1.12 / 0.85 / 7.47 with every camera free (seed 2 free lost one
        camera). identity: the held first camera ended the outlier (fern, tiny, seed 0: 6.2 deg against 2.2-4.2
        for the rest; pairs with it 6.2 deg off, the others 1.3), and freeing it took fern from 3.19 deg / 40.8 x100
        / ate_rel 0.242 to 3.21 / 14.5 / 0.036, synthetic-forward from 3.89 / 11.8 / 0.219 to 3.56 / 9.5 / 0.041.
        methods/nerf/README.md has the tables."""
        mode = self.options.fix_first
        return mode == "true" or (mode == "auto" and self.options.init not in ("noise", "identity"))

    def _init_in_dataset_frame(self) -> bool:
        """True when the initial poses are in the dataset's own frame and units (identity, reference, noise),
        False for another stage's poses (arbitrary frame and scale)."""
        return self.options.init in self.init_builtin

    def _ndc_bounds(self, inputs, init_poses: np.ndarray, train: np.ndarray, K_scene: np.ndarray,
                    init_points: np.ndarray | None) -> tuple[float, float, str]:
        """(near, far, source) in the initial poses' units for space=ndc; never from the reference depths.

        --set near/far win; else `ndc_bounds`: unbounded (near 1, far inf: init=identity, whose cameras all sit
        at the first camera, so there is neither parallax to bound depths with nor a scale), scene (the dataset's LLFF bounds, valid in the reference frame,
        so only for init=identity/reference/noise, BARF's protocol), points (depths of the init stage's sparse
        points in the initial cameras) or flow (dense flow on wide-baseline pairs triangulated with the initial
        poses: any init with parallax). Percentiles with margins (bounds.bounds_from_depths).
        """
        from methods.nerf.bounds import bounds_from_depths, flow_points, point_depths

        opts = self.options
        near, far = opts.near, opts.far
        if near > 0 and far > 0:
            return near, far, "config"
        mode = opts.ndc_bounds
        own_frame = self._init_in_dataset_frame()
        if mode == "auto":
            if opts.init == "identity" and near == 0 and far == 0:
                # every camera at the first camera: no parallax to bound depths with, and no scale either
                mode = "unbounded"
            elif own_frame:
                mode = "scene"
            elif init_points is not None and len(init_points) >= 100:
                mode = "points"
            else:
                mode = "flow"
        if mode == "unbounded":
            # near = 1 is the unit of length, far = infinity (NeRF's NDC for LLFF): nothing to estimate, and
            # nothing read from the dataset's bounds or the reference; the field places the scene in [1, inf)
            lo, hi = 1.0, float("inf")
            if near > 0 or far > 0:
                raise HarnessError("ndc_bounds=unbounded: near/far are not used (near = 1 is the unit); "
                                   "choose ndc_bounds=scene, points or flow to set them")
        elif mode == "scene":
            if inputs.bounds is None:
                raise HarnessError(f"space=ndc: scene {inputs.name} has no near/far bounds; pass --set near=... "
                                   "far=...")
            if not own_frame:
                raise HarnessError(f"ndc_bounds=scene: init={opts.init} has its own scale; use points or flow")
            b = np.asarray(inputs.bounds, dtype=np.float64)
            lo, hi = 0.9 * float(b[:, 0].min()), 1.1 * float(b[:, 1].max())
        else:
            size_wh = inputs.image_size(0)
            if mode == "points":
                if init_points is None or len(init_points) == 0:
                    raise HarnessError(f"ndc_bounds=points: init={opts.init} has no points")
                pts = init_points
            else:
                pts = flow_points(inputs.images, K_scene, init_poses, train)
            try:
                lo, hi = bounds_from_depths(point_depths(pts, init_poses, K_scene, size_wh, train))
            except ValueError as exc:
                raise HarnessError(f"space=ndc, ndc_bounds={mode}: {exc} (init={opts.init}); pass --set "
                                   "near=... far=...") from None
        return (near if near > 0 else lo), (far if far > 0 else hi), mode

    def _space(self, kind: str, ref_world_from_cam: np.ndarray, K: np.ndarray, hw,
               near_far: tuple[float, float] | None):
        """The trainer's Space of `kind` (box | ndc); ndc: near_far in the normalised frame, NDC of the camera
        ref_world_from_cam."""
        from methods.nerf.trainer import Space

        if kind == "box":
            return Space("box", bound=self.options.bound)
        ref = torch.as_tensor(invert_pose(ref_world_from_cam), dtype=torch.float32)
        return Space("ndc", near=near_far[0], far=near_far[1], ref_from_world=ref, focal=float(K[0, 0]),
                     width=int(hw[1]), height=int(hw[0]))

    @staticmethod
    def _to_world(poses_norm: np.ndarray, world_from_norm: np.ndarray, s: float) -> np.ndarray:
        """Normalised-frame poses back to the initial poses' frame (rigid: rotations kept, centres unscaled)."""
        return apply_sim3_to_poses(poses_norm, np.eye(3), world_from_norm[:3, 3], 1.0 / s)

    # ---------------------------------------------------------------------------------------------
    def _train(self, trainer, inputs, recorder, probe, train, view, norm_from_world, timer, make_trainer) -> dict:
        """Run the training loop; log losses, cameras and renders, and hand the poses to the probe.

        With starts > 1 or a mirror start, at step start_steps * steps the other starts (make_trainer(seed) for
        seeds drawn from the run's, then make_trainer(seed, poses) for the best one's depth mirror) train as many
        steps unlogged, and the run goes on with the first unless another fits the images start_margin_db better
        (_pick_start).
        Returns {"iters_per_s", "psnr_train" (dB over the last log window), "trainer" (the one that finished),
        "starts" (when starts were compared: each start's seed and psnr, and which was kept)}."""
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        from methods.nerf.trainer import psnr_from_mse
        from methods.nerf.visual import log_render

        opts = self.options
        steps = trainer.steps  # resolved for the space (auto: trainer.AUTO_BY_SPACE)
        sizes = inputs.sizes()
        world_from_norm = np.linalg.inv(norm_from_world)
        s = norm_from_world[0, 0]
        out: dict = {}
        acc, acc_n = 0.0, 0

        # the probe scores the poses at every log step (the whole curve); the recording gets the cameras at most
        # MAX_CAMERA_LOGS times, evenly over the run, and at the end: 100 cameras every 100 of 6000 steps was most of
        # a 25 MB file
        n_logs = steps // opts.log_every
        camera_every = max(1, -(-n_logs // MAX_CAMERA_LOGS))

        def log_poses(step: int) -> None:
            recorder.set_step(step)
            est = self._to_world(trainer.current_poses(), world_from_norm, s)
            probe.poses(est, train, step=step, protocol="barf")
            if (step // opts.log_every) % camera_every == 0 or step == steps:
                recorder.log_cameras(est, inputs.K, sizes, train)

        progress = Progress(TextColumn("[bold]" + self.name), BarColumn(), MofNCompleteColumn(),
                            TextColumn("{task.fields[info]}"), TimeRemainingColumn(),
                            disable=not opts.progress, transient=True)
        n_starts = opts.starts or (2 if opts.init == "identity" else 1)
        mirror = opts.mirror_start if opts.mirror_start is not None else (
            opts.init == "identity" and trainer.space.kind == "ndc")
        if trainer.opt_pose is None:  # frozen poses: every start is the same, and there is nothing to mirror
            n_starts, mirror = 1, False
        compare_at = max(1, int(opts.start_steps * steps)) if n_starts > 1 or mirror else 0
        window: deque[float] = deque(maxlen=START_WINDOW)  # the first start's last losses before compare_at
        t_start = time.perf_counter()
        with timer("train"), progress:
            task = progress.add_task("train", total=steps, info="")
            log_poses(0)
            for it in range(1, steps + 1):
                mse = trainer.step()
                if it <= compare_at:
                    window.append(mse)
                if it == compare_at:
                    trainer, out["starts"] = self._pick_start(trainer, window, n_starts, mirror, view,
                                                              make_trainer, progress, task)
                    recorder.set_step(it)
                    recorder.log_text(_starts_message(self.name, out["starts"]))
                acc += mse
                acc_n += 1
                if it % opts.log_every == 0 or it == steps:
                    psnr = psnr_from_mse(acc / acc_n)
                    recorder.set_step(it)
                    recorder.log_scalar("loss", acc / acc_n)
                    recorder.log_scalar("psnr_train", psnr)
                    recorder.log_scalar("c2f_alpha", trainer.alpha())
                    recorder.log_scalar("lr_pose", trainer.opt_pose.param_groups[0]["lr"] if trainer.opt_pose else 0.0)
                    recorder.log_scalar("lr_field", trainer.opt_field.param_groups[0]["lr"])  # its floor shows
                    if trainer.opt_pose is not None or it == steps:
                        log_poses(it)
                    progress.update(task, completed=it, info=f"psnr {psnr:.2f}")
                    out["psnr_train"] = psnr
                    acc, acc_n = 0.0, 0
                if it % opts.render_every == 0 or it == steps:
                    recorder.set_step(it)
                    log_render(recorder, trainer, view, 1.0 / max(s, 1e-12))
        # with starts > 1 the other starts' steps are in this time too: iterations per second of the whole run
        out["iters_per_s"] = steps / max(time.perf_counter() - t_start, 1e-9)
        out["trainer"] = trainer
        return out

    def _pick_start(self, first, window: Sequence[float], n_starts: int, mirror: bool, view: int, make_trainer,
                    progress, task):
        """(trainer to go on with, record) after the first start's trainer `first` reached this step with losses
        `window` (its last START_WINDOW MSEs). Each other start trains as many steps, unlogged; the first is kept
        unless one beats its psnr over the window by start_margin_db (among the others the best wins). With
        `mirror`, the best so far is then challenged by its depth mirror (poses.depth_mirror about the median
        inverse depth it renders at image `view`, a new field from a seed of its own), which must beat it by the
        margin too: the mirror starts from poses already laid out, and a margin keeps that head start from
        passing a reversed layout off as the better fit.

        Why the margin is 0.25 dB (methods/nerf/README.md, stops 28, 29): at a fifth of the run from identity a
        lost start (scored, or counted lost by its fit alone) fitted 0.62-1.53 dB worse than another start (fern
        s2, s9, s14, s15, s18, synthetic-forward s0, s3, s7, s12, s14-s16, s19), two good starts 0.02-0.59 dB
        apart, a good start's mirror 0.43-1.19 dB worse (twelve starts) and a reversed start's 0.99-1.73 dB better
        (synthetic-forward s7, s8, s16). Fit this early does not say which of two good starts ends better (fern
        s3: the first 0.15 deg, its second, 0.59 dB better then, 0.995), so a swap between good starts costs
        little, and a lost start kept costs the run: fern s18 kept its first at 0.75 dB (the second fitted 0.62 dB
        better) and ended at 28 deg. The margin is a tie band that keeps the seed's own start (and numbers) when
        starts fit alike, small against the gaps of the lost starts; for the mirror it also covers the head start
        of poses already laid out.
        record: {"seeds", "psnr" (dB, one per start, the mirror last), "kept" (index), "steps", and with a
        mirror "mirror_of" (the index it mirrors) and "disparity" (its pivot, 1 / normalised depth)}."""
        from methods.nerf.poses import depth_mirror
        from methods.nerf.trainer import psnr_from_mse

        steps_each = first.it
        margin = self.options.start_margin_db
        n_total = n_starts + int(mirror)
        seeds = [self.seed] + [int(x) for x in np.random.SeedSequence([self.seed, 1]).generate_state(n_starts - 1)]
        psnrs = [psnr_from_mse(float(np.mean(window)))]
        best, best_k = first, 0
        record: dict = {"seeds": seeds, "psnr": psnrs, "steps": steps_each}

        def fit_start(other, k: int) -> float:
            losses: deque[float] = deque(maxlen=START_WINDOW)
            for j in range(steps_each):
                losses.append(other.step())
                if j % 100 == 0:
                    progress.update(task, info=f"start {k + 1}/{n_total}: {j}/{steps_each}")
            return psnr_from_mse(float(np.mean(losses)))

        for k, seed in enumerate(seeds[1:], start=1):
            other = make_trainer(seed)
            psnrs.append(fit_start(other, k))
            if psnrs[k] > psnrs[best_k] + (margin if best_k == 0 else 0.0):
                best, best_k = other, k
        if mirror:
            with torch.no_grad():
                depth = best.render_image(view)[1]
            # the pivot: the median inverse depth of the view (a background at infinity counts as 0), kept off 0
            # so that the pivot stays at a finite depth
            disparity = max(float(np.median(1.0 / np.maximum(depth, 1e-9))), 1e-3)
            seed = int(np.random.SeedSequence([self.seed, 2]).generate_state(1)[0])
            other = make_trainer(seed, depth_mirror(best.current_poses(), disparity))
            k = len(seeds)
            seeds.append(seed)
            psnrs.append(fit_start(other, k))
            record.update(mirror_of=best_k, disparity=disparity)
            if psnrs[k] > psnrs[best_k] + margin:
                best, best_k = other, k
        record["kept"] = best_k
        return best, record

    def _psnr_test(self, trainer, ref_world_from_cam: np.ndarray, est: np.ndarray, train: np.ndarray,
                   holdout: np.ndarray, norm_from_world: np.ndarray, s: float) -> dict:
        """PSNR on held-out views (the probe's evaluation; ref_world_from_cam (N, 4, 4) is the reference): the
        reference poses mapped into our frame by BARF's Procrustes alignment of the training cameras `est`, then
        `test_pose_steps` of photometric pose refinement with the field frozen.

        Returns {"psnr": mean dB, "n_views", "views": image indices, "psnr_per_view": dB per view}."""
        from harness.core.metrics import barf_alignment
        from methods.nerf.trainer import psnr_from_mse

        idx = np.flatnonzero(holdout)
        m = self.options.n_test_views
        if m > 0 and len(idx) > m:
            idx = idx[np.round(np.linspace(0, len(idx) - 1, m)).astype(int)]
        R, t, sc = barf_alignment(est, ref_world_from_cam, train)
        # inverse Sim(3): reference frame -> our frame, then into the normalised frame
        Rt = R.T
        ours = apply_sim3_to_poses(ref_world_from_cam[idx], Rt, -Rt @ t / sc, 1.0 / sc)
        start = apply_sim3_to_poses(ours, np.eye(3), norm_from_world[:3, 3], s)
        refined = trainer.refine_test_poses(idx, start, self.options.test_pose_steps)
        psnrs = []
        for j, i in enumerate(idx):
            rgb, _ = trainer.render_image(int(i), torch.as_tensor(refined[j]))
            target = trainer.images[int(i)].view(trainer.h, trainer.w, 3).cpu().numpy()
            psnrs.append(psnr_from_mse(float(np.mean((rgb - target) ** 2))))
        return {"psnr": float(np.mean(psnrs)), "n_views": len(idx), "views": [int(i) for i in idx],
                "psnr_per_view": psnrs}


def _starts_message(name: str, record: dict) -> str:
    """One log line for the recording's log view: which start goes on, most important first (the view cuts long
    lines), then each start's psnr over its last steps and its seed. record: _pick_start's."""
    kept = record["kept"]
    mirror_k = len(record["seeds"]) - 1 if "mirror_of" in record else None

    def what(k: int) -> str:
        return f"start {k + 1}" + (f" (start {record['mirror_of'] + 1} mirrored)" if k == mirror_k else "")

    fits = ", ".join(f"{what(k)} {p:.2f} dB (seed {seed})" for k, (p, seed) in enumerate(zip(record["psnr"],
                                                                                         record["seeds"])))
    verdict = "the first start goes on" if kept == 0 else f"{what(kept)} replaces the first"
    window = min(START_WINDOW, record["steps"])
    return f"{name}: {verdict} at step {record['steps']}; psnr_train over the last {window} steps: {fits}"


# tiny (the defaults): sized for ~15 minutes on a 2-core CPU (steps, rays, samples and image size per space as in
# trainer.AUTO_BY_SPACE: 12000 x 1024 rays in both, 100 px in the box, 200 in ndc; tri-planes 16..128, one torch
# thread);
# medium: 100 px, more samples and steps; paper: BARF's own scale (MLP field, 400 px, 200k steps, GPU). Presets are
# partial overrides of NerfOptions' defaults. medium, paper and the refine presets keep balanced_images off, the
# sampling their numbers were measured with (ndc's auto turned it on later, measured at the tiny preset only),
# and one start without a mirror (from identity two and a mirror since stops 28-29, measured at the tiny preset;
# paper is BARF's protocol), and the field lr's full decay (ndc's floor came at stops 30-31, at the tiny preset).
_MEDIUM = dict(max_size=100, n_rays=4096, n_samples=32, n_importance=0, grid_resolutions=[16, 32, 64, 128, 256],
               steps=20000, lr_pose=5e-3, lr_pose_end=1e-4, num_threads=0, balanced_images=False, starts=1,
               mirror_start=False, lr_field_floor=0.0)
# refine: a good init (another method's poses). The usual two-step practice: the field first fits at the frozen
# initial poses (pose_warmup), then the poses move with a small lr and a prior that holds them near the init;
# every grid level open from the start (a coarse-to-fine restart would blur the field that pins the poses).
# At the resolution the init was estimated at (max_size=0: the images as loaded, which is what sfm matched: at
# 200 px one pixel was 2.5 of sfm's, so the photometric loss could not see sfm's sub-pixel errors), with planes
# up to 512 for that resolution; 32 samples and smooth grid gradients (on synthetic-forward from sfm at 200 px
# they lifted psnr_train at the end of the warm-up from 27.3 to 31.6 dB, and the rotation error after the release
# went 0.13 -> 0.12 deg instead of 0.13 -> 0.62).
_REFINE = dict(max_size=0, grid_resolutions=[64, 128, 256, 512], n_rays=2048, n_samples=32, n_importance=0,
               smooth_grad=True, steps=2000, pose_warmup=0.4, c2f_start=0.0, c2f_end=0.0, lr_pose=1e-3,
               lr_pose_end=1e-5, pose_prior=10.0, ndc_density_scale=1.0, balanced_images=False, lr_field_floor=0.0)
# refine_rough: a rough init (degrees off, e.g. transnet's chain): 200 px, planes 32..256, a 10x larger pose lr,
# translation steps as large as rotation steps (near = 1 units), no prior, a short warm-up and coarse-to-fine over
# the first 60 % (on fern from transnet chain=graph: 26.9 -> 5.3 deg).
_REFINE_ROUGH = dict(_REFINE, max_size=200, grid_resolutions=[32, 64, 128, 256], lr_pose=1e-2, lr_pose_end=1e-4,
                     pose_prior=0.0, pose_warmup=0.1, c2f_end=0.6, pose_trans_scale=1.0)
_PAPER = dict(field="mlp", width=256, depth=8, n_freqs=10, steps=200000, max_size=400, n_rays=1024,
              n_samples=128, n_importance=0, lr_field=5e-4, lr_field_end=1e-4, lr_pose=1e-3, lr_pose_end=1e-5,
              c2f_start=0.1, c2f_end=0.5, edge_fraction=0.0, num_threads=0, balanced_images=False, starts=1,
              mirror_start=False, lr_field_floor=0.0,
              grid_resolutions=[32, 64, 128, 256], smooth_grad=True)  # these two: only for --set field=triplane|grid
_PRESETS = {
    "default": {},
    "tiny": {},
    "medium": _MEDIUM,
    "paper": _PAPER,
    "refine": _REFINE,
    "refine_rough": _REFINE_ROUGH,
    # the smallest run that exercises everything (tests/test_all_methods.py)
    "test": dict(steps=20, n_rays=128, n_samples=8, max_size=32, grid_resolutions=[8, 16], log_every=10,
                 render_every=10, progress=False),
}


class Barf(NerfBase):
    name = "barf"
    description = "BARF: NeRF with joint se(3) pose refinement and coarse-to-fine encoding (torch)"
    presets = {k: dict(v) for k, v in _PRESETS.items()}
    # in ndc the field lr is 1.5x its start once the starts are compared (stop 32; AUTO_BY_SPACE's 1.0 is its
    # start). Against 1.0, rotation deg / translation x100 / ate_rel, seeds 0-3 from identity: synthetic-forward
    # 0.839 / 2.23 / 0.0095, 1.263 / 3.39 / 0.0171, 1.113 / 2.75 / 0.0140, 0.946 / 2.54 / 0.0125 -> 0.739 / 1.98 /
    # 0.0094, 1.018 / 2.75 / 0.0131, 1.026 / 2.39 / 0.0114, 0.847 / 2.27 / 0.0102 (all three lower on every seed);
    # fern 0.473 / 3.71 / 0.0098, 0.592 / 3.68 / 0.0093, 1.014 / 5.69 / 0.0132, 0.820 / 5.24 / 0.0124 -> 0.494 /
    # 3.58 / 0.0095, 0.526 / 4.00 / 0.0106, 0.916 / 5.24 / 0.0128, 0.748 / 5.05 / 0.0119 (the rotation's mean 0.725
    # -> 0.671 deg); the same time. 2.0 adds per-camera noise (fern s1 0.745 deg). NeRF-- keeps 1.0: at 1.5 its
    # fern s0 went 1.405 -> 11.7 deg (a common pitch of +10 deg grew after the compare step; it opens every band
    # from the start and learns the focal), and NeRF with frozen poses has no pose to gain (methods/nerf/README.md,
    # stop 32).
    auto_by_space = {"ndc": {"lr_field_floor": 1.5}}


class NerfMM(NerfBase):
    name = "nerfmm"
    description = "NeRF--: NeRF with joint pose and focal-length refinement, no coarse-to-fine (torch)"
    coarse_to_fine = False
    learn_focal = True
    presets = {k: dict(v) for k, v in _PRESETS.items()}


class Nerf(NerfBase):
    name = "nerf"
    description = "NeRF with the initial poses frozen (known poses by default) (torch)"
    refine_poses = False
    coarse_to_fine = False
    # known poses: held-out views are rendered at their (aligned) reference poses without test-time refinement
    presets = {k: {**v, "init": "reference", "test_pose_steps": 0} for k, v in _PRESETS.items()}
