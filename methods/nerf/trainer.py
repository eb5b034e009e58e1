"""The NeRF training loop with optional joint pose (and focal) refinement. No file I/O; logs go to a recorder.

Convention: poses world_from_cam (N, 4, 4) OpenCV; K (N, 3, 3) pixels of the training images. Two field
spaces:
- "box": object-centric; the field covers the cube [-bound, bound]^3 of the (normalised) world frame and rays
  are sampled between their entry and exit of that cube (no samples wasted in empty space).
- "ndc": forward-facing; points are mapped to NDC of the initial pose of the first (fixed) camera and rays are
  sampled uniformly in inverse depth between near and far (far = inf: disparity down to 0).

With `occupancy` on, samples in cells of the field's cube that an occupancy grid (occupancy.py) marks empty are
never sent to the field (sigma = 0 there). With `n_importance` > 0 a ray's samples are refined as NeRF's
hierarchical sampling does, with the one field: a pass without gradients over the stratified samples, then more
samples where its rendering weights are (see render_rays). The phases of a step are labelled for torch.profiler
(nerf.sample, nerf.importance, nerf.encode, nerf.decode, nerf.composite, nerf.backward, nerf.optimiser,
nerf.occupancy; benchmarks/nerf_speed.py --profile prints them).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from torch.profiler import record_function

from methods.nerf.encoding import c2f_alpha
from methods.nerf.field import make_field
from methods.nerf.occupancy import OccupancyGrid
from methods.nerf.poses import PoseCorrections
from methods.nerf.rays import (camera_directions, importance_s, intersect_box, ndc_from_points, pixel_grid, rays_world,
                               stratified_s, t_from_s)
from methods.nerf.render import composite, render_weights, sample_deltas


# rays, samples and steps for the config values left at None (auto), per field space; measured at the tiny preset
# (100 px, one core). box, lego from noise 0.15, 6000 steps: 1024 rays x (8 stratified + 24 importance) gave 0.434
# / 0.348 / 1.008 deg (seeds 0, 1, 2; seed 2 lost one camera), 1024 x 32 stratified 0.602 / 0.477, 2048 x 16
# stratified 0.845 (seed 0; the samples sat ~0.2 apart on a ray, about lego's finest parts). ndc, fern from
# identity: 2048 x 16 stratified 3.19 deg, but 1024 x (8 + 24) diverged (62.6 deg; synthetic-forward 3.89 -> 15.3
# deg): 8 samples over disparity [1, 0] are too few for the first pass to see a forward-facing scene's depths
# before the poses settle. Then, at the same number of ray-samples per run, fewer rays and more steps (2026-12-22,
# fern / synthetic-forward from identity, rotation deg, seed 0): 2048 x 6000 3.21 / 3.56, 1024 x 12000 2.20 / 2.87,
# 512 x 24000 1.30 / 2.42: from identity the poses gain from many small steps. But 512 rays lost a camera on
# synthetic-forward seed 2 (80 deg, the others aligned 2.6: 24.0 overall; 1024 x 12000 3.37, 2048 x 6000 3.64) and,
# with only the field's Adam fused (a rounding-level change), on seed 0 too (14.4); a likely reason, not isolated: ~25
# rays per image and step give noisy pose gradients while every camera is still far from its pose. 1024 x 12000
# takes the time of 2048 x 6000 (a step has a fixed cost; 512 x 24000 1.2x). methods/nerf/README.md has the table.
# balanced_images (every image the same rays per step), measured the same evening, rotation / translation x100 /
# ate_rel from identity at 1024 x 12000: fern s0 2.20 / 10.1 / 0.025 -> 1.62 / 10.4 / 0.029, s1 1.87 / 8.8 / 0.023
# -> 1.45 / 8.1 / 0.022; synthetic-forward s0 2.87 / 7.7 / 0.033 -> 2.57 / 6.9 / 0.027, s2 3.37 / 9.1 / 0.040 -> 2.65
# / 7.1 / 0.028 (and at 512 x 24000 it kept seed 2's lost camera: 24.0 -> 2.45). But lego from noise 0.15 (box, 100
# views) got worse: s0 0.434 -> 0.56 deg, s2 1.008 -> 7.16 (59 of 100 cameras above 5 deg). So on in ndc only.
# lr_pose_end (2026-12-22, stop 23): from identity what is left after the run is mostly one common rotation of the
# orientations against the centre layout, the same sign on every seed (synthetic-forward a pitch of +2.2..+3.6 deg,
# fern -1..-2.4 deg), and it was still falling when the pose lr had decayed 100x (2e-4 at the end; the finest
# levels open only for the last 20 % of the run). A 10x smaller decay (2e-3 at the end), rotation / translation
# x100 / ate_rel at the ndc auto above: fern s0 1.62 / 10.4 / 0.029 -> 1.04 / 8.1 / 0.023, s1 1.45 / 8.1 / 0.022 ->
# 1.39 / 7.1 / 0.019, s2 2.96 / 12.3 / 0.029 -> 2.72 / 11.1 / 0.026; synthetic-forward s0 2.57 / 6.9 / 0.027 ->
# 2.22 / 6.0 / 0.025, s1 2.83 / 7.5 / 0.029 -> 2.33 / 6.2 / 0.027, s2 2.65 / 7.1 / 0.028 -> 2.08 / 5.6 / 0.020.
# fern s0 at 1e-3 / 5e-3 / 2e-2 (no decay): 1.24 / 1.23 / 1.53 deg (late pose noise: rpe_rot 0.31 -> 0.70 deg
# at 2e-2). In the box it lost a lego camera from noise 0.15 (s0 0.434 -> 1.275 deg, one camera at 55 deg; s2
# 1.008 -> 0.543), so the box keeps 2e-4.
# n_samples_late (stop 23): that common tilt is a bias of the photometric optimum at 16 samples a ray, not of the
# optimisation or the resolution: from the exact poses (synthetic-forward, every camera free) the poses drift to
# 2.10 deg (pitch +2.0) at 100 px and 2.31 at 200 px, but to 0.81 deg (pitch +0.76) with 32 samples. 32 from the
# start is unsafe from identity (synthetic-forward s1 lost cameras: 21.5 deg), so rays switch from 16 to 32 at half
# the run: fern s0-s2 1.04 / 1.39 / 2.72 -> 0.73 / 0.92 / 2.50 deg, synthetic-forward 2.22 / 2.33 / 2.08 -> 1.21 / 1.30
# / 1.24, translation and ate_rel down on all six, ~1.3x the time.
# box steps 12000 (stop 24; was 6000): lego from noise 0.15, rotation deg / translation x100, seeds 0 / 1 / 2: 0.434
# / 0.348 / 1.008 (seed 2 lost camera 22) -> 0.318 / 0.80, 0.278 / 0.83, 0.343 / 0.96, in 772-851 s one core each
# side by side (the 2026-12-18 steps=12000 numbers exactly): the 15-minute budget holds twice the old run.
# (12000 steps were once turned down because they derailed synthetic-forward from identity, in ndc under the old
# global schedule; the spaces have had their own autos since.)
# max_size 200 in ndc (stop 26; was 100 everywhere): from the exact poses fern's photometric optimum halves with
# twice the pixels (1.04 -> 0.56 deg at 32 samples, stop 25). From identity, rotation deg / translation x100 /
# ate_rel, seeds 0-3: fern 0.73 / 7.2 / 0.021, 0.92 / 5.8 / 0.016, 2.50 / 10.0 / 0.022, 0.70 / 5.15 / 0.0129 -> 0.47
# / 5.02 / 0.0145, 0.74 / 4.82 / 0.0131, 1.43 / 7.60 / 0.0170, 0.39 / 4.43 / 0.0137 (two seeds under the goal's 0.5),
# 1.1-1.3x the time; NeRF-- (32 late samples) on fern s0 3.17 / 13.7 / 0.031 -> 1.71 / 9.16 / 0.022 (focal x0.995 ->
# x0.968). The cost: synthetic-forward (its texture is noise down to about a pixel at 504 px) gets worse, s0-s3 1.21
# / 1.30 / 1.24 / 1.15 -> 1.77 / 2.12 / 1.79 / 1.71 deg. Blurred targets early or a 256 grid level win it back but
# lose fern (methods/nerf/README.md, stop 26); max_size=100 is the old run. The box keeps 100 px: lego meets its goal
# there. Then n_samples_late 48 (stop 26; was 32), at 200 px: fern s0-s3 0.47 / 0.74 / 1.43 / 0.39 -> 0.47 / 0.67 /
# 1.30 / 0.15 deg (translation x100 5.02 / 4.82 / 7.60 / 4.43 -> 4.59 / 4.19 / 6.62 / 4.13, and ate_rel down on all
# four), synthetic-forward s0-s3 1.77 / 2.12 / 1.79 / 1.71 -> 1.60 / 1.95 / 1.69 / 1.64, the quadrature's tilt again
# (stop 23); 1.25-1.4x the time of 32 (770-855 s a run, two side by side).
# lr_field_floor 0.6 in ndc (stop 30; was 0, the field lr decaying 10x to the end): fern's weak modes (the common
# rotation and the toe, stop 27) were still falling when the run ended, and a field lr that stops decaying sooner
# lowers them further. The floor holds the lr from 22 % of the run on (0.012), after the starts are compared, so
# every start and its choice stays as it was. Rotation deg / translation x100 / ate_rel, seeds 0-3: fern 0.47 /
# 4.59 / 0.0127, 0.67 / 4.19 / 0.0112, 1.30 / 6.62 / 0.0153, 0.995 / 6.14 / 0.0148 -> 0.446 / 4.15 / 0.0115, 0.568
# / 4.05 / 0.0107, 1.186 / 6.08 / 0.0139, 0.860 / 5.40 / 0.0127; synthetic-forward 1.60 / 4.08 / 0.0178, 1.95 /
# 5.26 / 0.0278, 1.69 / 4.30 / 0.0222, 1.64 / 4.42 / 0.0207 -> 1.086 / 2.85 / 0.0124, 1.460 / 3.92 / 0.0194, 1.315 /
# 3.30 / 0.0162, 1.138 / 3.08 / 0.0150; the same time. On fern s1 and s2 floors of 0.3 and 0.4 gained less
# (methods/nerf/README.md, stop 30). The box keeps the full decay (lego meets its goal there; not re-measured).
# Then the floor waits for start_steps (stop 31), so no floor can change the starts, and in ndc it is 1.0: the field
# lr decays while the starts train and is back at lr_field from the compare step to the end. Against 0.6, seeds
# 0-3: fern 0.446 / 4.15 / 0.0115, 0.568 / 4.05 / 0.0107, 1.186 / 6.08 / 0.0139, 0.860 / 5.40 / 0.0127 -> 0.473 /
# 3.71 / 0.0098, 0.592 / 3.68 / 0.0093, 1.014 / 5.69 / 0.0132, 0.820 / 5.24 / 0.0124; synthetic-forward
# 1.086 / 2.85 / 0.0124, 1.460 / 3.92 / 0.0194, 1.315 / 3.30 / 0.0162, 1.138 / 3.08 / 0.0150 -> 0.839 / 2.23 /
# 0.0095, 1.263 / 3.39 / 0.0171, 1.113 / 2.75 / 0.0140, 0.946 / 2.54 / 0.0125; translation and ate_rel lower on
# every run, the rotation on all but fern s0 and s1 (+0.03, inside the late pitch's wander); the same time.
# barf lifts it to 1.5 in ndc (stop 32), its own auto on top of these: methods.nerf.method.Barf.auto_by_space.
AUTO_BY_SPACE = {
    "box": {"n_rays": 1024, "n_samples": 8, "n_importance": 24, "steps": 12000, "balanced_images": False,
            "lr_pose_end": 2e-4, "n_samples_late": 0, "max_size": 100, "lr_field_floor": 0.0},
    "ndc": {"n_rays": 1024, "n_samples": 16, "n_importance": 0, "steps": 12000, "balanced_images": True,
            "lr_pose_end": 2e-3, "n_samples_late": 48, "max_size": 200, "lr_field_floor": 1.0},
}


def resolve_auto(config: dict, kind: str) -> dict:
    """config with the options AUTO_BY_SPACE names (n_rays, n_samples, n_importance, steps, balanced_images,
    lr_pose_end, n_samples_late, max_size, lr_field_floor) left at None (auto) set from AUTO_BY_SPACE[kind]: the
    values measured best in that field space. n_samples_late's auto belongs to the auto n_samples: with n_samples
    set, it is off."""
    resolved = {**config, **{k: v for k, v in AUTO_BY_SPACE[kind].items() if config.get(k) is None}}
    if config.get("n_samples_late") is None and config.get("n_samples") is not None:
        resolved["n_samples_late"] = 0
    return resolved


def psnr_from_mse(mse: float) -> float:
    return float(-10.0 * math.log10(max(mse, 1e-10)))


@dataclass
class Space:
    kind: str  # "box" | "ndc"
    bound: float = 1.5
    near: float = 2.0
    far: float = 6.0
    ref_from_world: torch.Tensor | None = None  # (4, 4) for ndc
    focal: float = 1.0
    width: int = 1
    height: int = 1
    ndc_extent: float = 1.0  # ndc x, y are divided by this: > 1 widens the field past the reference frustum


class NerfTrainer:
    """Holds images, field, pose corrections and optimisers; `step()` runs one iteration.

    images: (N, H, W, 3) float32 in [0, 1]; K: (N, 3, 3); world_from_cam_init: (N, 4, 4) float64;
    train: (N,) bool images whose rays are used; fixed: (N,) bool images whose pose is not refined.
    """

    def __init__(self, config: dict, images: np.ndarray, K: np.ndarray, world_from_cam_init: np.ndarray,
                 train: np.ndarray, fixed: np.ndarray, space: Space, device: str, seed: int,
                 refine_poses: bool, learn_focal: bool, coarse_to_fine: bool,
                 pivot_depth: np.ndarray | None = None):
        self.cfg = resolve_auto(config, space.kind)
        self.device = torch.device(device)
        self.space = space
        self.steps = int(self.cfg["steps"])
        self.refine_poses = refine_poses
        self.learn_focal = learn_focal
        self.coarse_to_fine = coarse_to_fine
        self.gen = torch.Generator(device=self.device).manual_seed(seed)
        n, h, w, _ = images.shape
        self.n, self.h, self.w = n, h, w
        self.images = torch.as_tensor(images, dtype=torch.float32, device=self.device).reshape(n, h * w, 3)
        self.K = torch.as_tensor(K, dtype=torch.float32, device=self.device)
        self.train_idx = torch.as_tensor(np.flatnonzero(train), device=self.device)
        self.uv = pixel_grid(h, w, self.device)
        self.edge_cdf = self._edge_cdf(images, train) if float(config.get("edge_fraction", 0.0)) > 0 else None
        self.blur_sigmas, self.blurred = self._blur_pyramid(images, float(config.get("blur_start", 0.0)))
        self.field = make_field(config["field"], config, seed).to(self.device)
        self.trans_scale = float(config.get("pose_trans_scale", 1.0))
        # opacity = 1 - exp(-sigma delta) depends on the unit delta is measured in: the field's density activation
        # and learning rate were tuned at one unit, so ndc measures the intervals in units of near / this
        self.delta_scale = float(config.get("ndc_density_scale", 1.0)) if space.kind == "ndc" else 1.0
        self.poses = PoseCorrections(world_from_cam_init, fixed | (not refine_poses), pivot_depth,
                                     self.trans_scale, bool(self.cfg.get("pose_layout", False))).to(self.device)
        self.log_focal = torch.nn.Parameter(torch.zeros((), device=self.device))
        self.background = 1.0 if config["white_background"] else None
        # not fused=True: 1.0 against 3.0 ms a step on one core, but no end-to-end gain measurable, and the rounding
        # change alone turned synthetic-forward from identity (tiny, seed 0) from 2.4 deg into a 14.4 deg failure
        self.opt_field = torch.optim.Adam(self.field.parameters(), lr=float(config["lr_field"]))
        pose_params = [self.poses.xi] + ([self.poses.layout] if self.poses.layout is not None else []) \
            + ([self.log_focal] if learn_focal else [])
        self.opt_pose = torch.optim.Adam(pose_params, lr=float(config["lr_pose"])) if refine_poses else None
        self.it = 0
        self.occupancy = None
        if bool(config.get("occupancy", False)):
            self.occupancy = OccupancyGrid(int(config["occupancy_resolution"]), float(config["occupancy_threshold"]),
                                           self._sample_spacing, self.device, seed)
        self.occupancy_active = False
        # field evaluations and nominal ray samples of the training steps so far (benchmarks report both)
        self.samples_evaluated = 0
        self.samples_drawn = 0

    def _edge_cdf(self, images: np.ndarray, train: np.ndarray) -> torch.Tensor:
        """CDF over (training image, pixel) proportional to the blurred image-gradient magnitude.

        The photometric pose gradient lives where the image has structure (edges, texture); on a white
        background most uniformly drawn rays carry none, so a fraction of rays is drawn from this instead.
        """
        import cv2

        weights = np.zeros(images.shape[:3], np.float64)
        for i in np.flatnonzero(train):
            grey = images[i].mean(-1).astype(np.float32)
            gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
            gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
            weights[i] = cv2.GaussianBlur(np.hypot(gx, gy), (5, 5), 1.0) + 1e-3
        cdf = np.cumsum(weights.reshape(-1))
        return torch.as_tensor(cdf / cdf[-1], dtype=torch.float64, device=self.device)

    def _blur_pyramid(self, images: np.ndarray, sigma0: float) -> tuple[list[float], torch.Tensor | None]:
        """Gaussian-blurred copies of the images for coarse-to-fine in image space: sigmas (L,) px, halving from
        sigma0 down to below 0.5 px, then 0; blurred (L, N, H*W, 3). sigma0 = 0: no pyramid."""
        if sigma0 <= 0:
            return [], None
        import cv2

        sigmas = [sigma0]
        while sigmas[-1] / 2 >= 0.5:
            sigmas.append(sigmas[-1] / 2)
        levels = [np.stack([cv2.GaussianBlur(im, (0, 0), sg) for im in images]) for sg in sigmas]
        stack = np.stack(levels + [images]).reshape(len(sigmas) + 1, self.n, self.h * self.w, 3)
        return sigmas + [0.0], torch.as_tensor(stack, dtype=torch.float32, device=self.device)

    def blur_sigma(self) -> float:
        """The targets' current blur [px]: blur_start at step 0, falling linearly to 0 at blur_end (fraction)."""
        if self.blurred is None:
            return 0.0
        end = float(self.cfg["blur_end"])
        p = self.it / max(self.steps, 1)
        return self.blur_sigmas[0] * max(0.0, 1.0 - p / end) if end > 0 else 0.0

    def targets(self, idx: torch.Tensor, pix: torch.Tensor) -> torch.Tensor:
        """Colours (R, 3) the rays of pixels pix of images idx are fitted to: the images, or early in the run
        (blur_start > 0) the images blurred by blur_sigma(), interpolated between the two nearest pyramid levels.
        Blurred targets widen the basin of the photometric loss in image space as BARF's coarse-to-fine does in
        the field's frequencies."""
        sigma = self.blur_sigma()
        if sigma <= 0:
            return self.images[idx, pix]
        sig = self.blur_sigmas
        j = max(k for k in range(len(sig) - 1) if sig[k] >= sigma)  # sig[j] >= sigma > sig[j + 1]
        w = (sig[j] - sigma) / (sig[j] - sig[j + 1])
        return (1.0 - w) * self.blurred[j, idx, pix] + w * self.blurred[j + 1, idx, pix]

    def sample_pixels(self, R: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(image indices (R,), flat pixel indices (R,)): uniform over training images and pixels, with a
        fraction `edge_fraction` drawn from the image-gradient distribution instead. With `balanced_images`
        every training image gets the same number of rays (+-1) in both parts: its edge rays come from its own
        share of the gradient distribution, so an image with little texture is not starved."""
        n_edge = int(round(R * float(self.cfg.get("edge_fraction", 0.0)))) if self.edge_cdf is not None else 0
        if self.cfg.get("balanced_images"):
            return self._sample_pixels_balanced(R - n_edge, n_edge)
        pick = torch.randint(len(self.train_idx), (R - n_edge,), generator=self.gen, device=self.device)
        idx = self.train_idx[pick]
        pix = torch.randint(self.h * self.w, (R - n_edge,), generator=self.gen, device=self.device)
        if n_edge:
            u = torch.rand(n_edge, generator=self.gen, device=self.device, dtype=torch.float64)
            flat = torch.searchsorted(self.edge_cdf, u).clamp_max(len(self.edge_cdf) - 1)
            idx = torch.cat([idx, flat // (self.h * self.w)])
            pix = torch.cat([pix, flat % (self.h * self.w)])
        return idx, pix

    def _cycle_images(self, n: int) -> torch.Tensor:
        """n image indices cycling through the training images from a random one: each gets n // N or one more."""
        n_train = len(self.train_idx)
        start = torch.randint(n_train, (1,), generator=self.gen, device=self.device)
        return self.train_idx[(torch.arange(n, device=self.device) + start) % n_train]

    def _sample_pixels_balanced(self, n_uniform: int, n_edge: int) -> tuple[torch.Tensor, torch.Tensor]:
        """sample_pixels with balanced_images: n_uniform rays uniform in the pixels of cycled images, n_edge drawn
        inside each cycled image's own span of the edge CDF (flat over image x pixel, so image i owns the span
        [bounds[i], bounds[i + 1]], bounds = (0, cdf[HW - 1], cdf[2 HW - 1], ...))."""
        hw = self.h * self.w
        idx = self._cycle_images(n_uniform)
        pix = torch.randint(hw, (n_uniform,), generator=self.gen, device=self.device)
        if n_edge:
            img = self._cycle_images(n_edge)
            cdf = self.edge_cdf
            bounds = torch.cat([cdf.new_zeros(1), cdf[hw - 1::hw]])
            lo, hi = bounds[img], bounds[img + 1]
            u = lo + torch.rand(n_edge, generator=self.gen, device=self.device, dtype=torch.float64) * (hi - lo)
            flat = torch.clamp(torch.searchsorted(cdf, u), img * hw, (img + 1) * hw - 1)  # u == lo: its own pixel
            idx = torch.cat([idx, img])
            pix = torch.cat([pix, flat - img * hw])
        return idx, pix

    # ---------------------------------------------------------------------------------------------
    def alpha(self) -> float:
        """Coarse-to-fine progress in [0, n_bands] (all bands open without c2f)."""
        nb = self.field.n_c2f
        if not self.coarse_to_fine:
            return float(nb)
        return c2f_alpha(self.it / max(self.steps, 1), nb, float(self.cfg["c2f_start"]), float(self.cfg["c2f_end"]))

    def intrinsics(self, idx: torch.Tensor) -> torch.Tensor:
        K = self.K[idx]
        if self.learn_focal:
            scale = torch.exp(self.log_focal)
            K = torch.cat([K[:, :2, :2] * scale, K[:, :2, 2:]], -1)
            K = torch.cat([K, self.K[idx][:, 2:]], 1)
        return K

    def render_rays(self, uv: torch.Tensor, idx: torch.Tensor, world_from_cam: torch.Tensor,
                    K: torch.Tensor, perturb: bool, alpha: float) -> dict[str, torch.Tensor]:
        """Render pixels uv (R, 2) of images idx (R,) at poses (R, 4, 4) with intrinsics (R, 3, 3).

        n_samples stratified samples per ray; with n_importance > 0 a pass over them without gradients gives
        the rendering weights, n_importance more samples are drawn from them (rays.importance_s) and the ray
        is rendered, with gradients, from all n_samples + n_importance samples in depth order."""
        sp = self.space
        S, n_fine = self.samples_per_ray()
        inverse_depth = sp.kind != "box"
        with record_function("nerf.sample"):
            origins, dirs = rays_world(camera_directions(uv, K), world_from_cam)
            if sp.kind == "box":
                t_near, t_far, hit = intersect_box(origins, dirs, sp.bound)
            else:
                t_near = torch.full_like(origins[:, 0], sp.near)
                # far = inf (NeRF's NDC: the frustum to infinity): the last interval is opaque, it holds what
                # lies beyond the last sample
                t_far = torch.full_like(origins[:, 0], min(sp.far, 1e10))
                hit = torch.ones_like(t_near, dtype=torch.bool)
            s = stratified_s(len(uv), S, perturb, self.gen, uv.device)
        if n_fine > 0:
            with torch.no_grad(), record_function("nerf.importance"):
                t0 = t_from_s(t_near, t_far, s, inverse_depth)
                x0 = self._field_coords(origins, dirs, t0).reshape(-1, 3)
                keep0 = self.occupancy.mask(x0) if self.occupancy_active else None
                sigma0 = self._query_field(x0, alpha, keep0)[0].view(t0.shape) * hit[:, None]
                # the weights alone: the colour of this pass is never used
                weights0 = render_weights(sigma0, sample_deltas(t0, t_far, dirs.norm(dim=-1)) * self.delta_scale)
                s = torch.sort(torch.cat([s, importance_s(weights0, n_fine, perturb, self.gen)], -1), -1).values
        with record_function("nerf.sample"):
            t = t_from_s(t_near, t_far, s, inverse_depth)
            flat = self._field_coords(origins, dirs, t).reshape(-1, 3)
            keep = None
            if self.occupancy_active:
                keep = self.occupancy.mask(flat) & hit[:, None].expand(t.shape).reshape(-1)
        sigma, rgb = self._query_field(flat, alpha, keep)
        if torch.is_grad_enabled():
            self.samples_drawn += flat.shape[0]
            self.samples_evaluated += flat.shape[0] if keep is None else int(keep.sum())
        sigma = sigma.view(t.shape) * hit[:, None]
        with record_function("nerf.composite"):
            deltas = sample_deltas(t, t_far, dirs.norm(dim=-1)) * self.delta_scale
            out = composite(sigma, rgb.view(t.shape + (3,)), deltas, t, self.background)
            # a ray that misses the box has no depth (0: "no data" in a DepthImage); its t is wherever the slab test
            # left it, up to ~1e3 for rays grazing a face, which squashed a render's depth colour map to one shade
            out["depth"] = torch.where(hit, out["depth"], torch.zeros_like(out["depth"]))
            return out

    def _field_coords(self, origins: torch.Tensor, dirs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Field coordinates (R, S, 3) of the samples at t (R, S) on rays (origins, dirs (R, 3)): the box scaled
        to [-1, 1]^3, or NDC of the reference camera (x, y divided by ndc_extent)."""
        sp = self.space
        points = origins[:, None] + t[..., None] * dirs[:, None]  # (R, S, 3)
        if sp.kind == "box":
            return points / sp.bound
        p_ref = points @ sp.ref_from_world[:3, :3].T + sp.ref_from_world[:3, 3]
        x = ndc_from_points(p_ref, sp.focal, sp.width, sp.height, sp.near)
        if sp.ndc_extent != 1.0:
            x = torch.cat([x[..., :2] / sp.ndc_extent, x[..., 2:]], -1)
        return x

    def _query_field(self, x: torch.Tensor, alpha: float, keep: torch.Tensor | None):
        """Field at x (P, 3): sigma (P,), rgb (P, 3); with keep (P,) bool only there (elsewhere sigma = rgb = 0)."""
        if keep is None:
            return self.field(x, alpha)
        idx = keep.nonzero().squeeze(1)
        sigma, rgb = x.new_zeros(x.shape[0]), x.new_zeros(x.shape[0], 3)
        if len(idx) == 0:
            return sigma, rgb
        s, c = self.field(x.index_select(0, idx), alpha)
        return sigma.index_copy(0, idx, s), rgb.index_copy(0, idx, c)

    def samples_per_ray(self) -> tuple[int, int]:
        """(stratified, importance) samples per ray at this step. Before `importance_from` (fraction of the run)
        all n_samples + n_importance are stratified: from identity in ndc the first pass cannot see the scene's
        depths while every camera sits at the first one (1024 x (8 + 24) from the start diverged on fern), so the
        weights it would follow are not there yet. From `samples_late_from` on, n_samples_late (> 0) replaces
        n_samples."""
        S = int(self.cfg["n_samples"])
        late = int(self.cfg.get("n_samples_late") or 0)
        if late > 0 and self.it >= float(self.cfg.get("samples_late_from", 0.5)) * self.steps:
            S = late
        n_fine = int(self.cfg["n_importance"])  # resolved (resolve_auto): never None here
        if n_fine > 0 and self.it < float(self.cfg.get("importance_from", 0.0)) * self.steps:
            return S + n_fine, 0
        return S, n_fine

    def _sample_spacing(self, x: torch.Tensor) -> torch.Tensor:
        """Length (P,) of one sample interval at field coordinates x (P, 3) in the rendering's unit (world units x
        delta_scale, see __init__): the step the sampler takes there (box: the cube's width over n_samples; ndc:
        spacing in depth grows as z^2 in inverse depth)."""
        S = self.samples_per_ray()[0]
        sp = self.space
        if sp.kind == "box":
            return torch.full_like(x[:, 0], 2.0 * sp.bound / S)
        z = 2.0 * sp.near / (1.0 - x[:, 2]).clamp_min(1e-6)  # ndc depth d = 1 - 2 near / z
        inv_far = 0.0 if math.isinf(sp.far) else 1.0 / sp.far
        return z * z * (1.0 / sp.near - inv_far) / S * self.delta_scale  # in the rendering's unit

    def _update_occupancy(self) -> None:
        """Refresh the occupancy grid every `occupancy_every` steps from `occupancy_start` (fraction) on."""
        if self.occupancy is None:
            return
        start = int(float(self.cfg["occupancy_start"]) * self.steps)
        if self.it >= start and (not self.occupancy_active or (self.it - start) % int(self.cfg["occupancy_every"]) == 0):
            with record_function("nerf.occupancy"):
                alpha = self.alpha()
                self.occupancy.refresh(lambda x: self.field(x, alpha)[0])
            self.occupancy_active = True

    def _set_lr(self) -> None:
        """Each optimiser's lr decays exponentially from its start to its end over the run, held at a floor (a
        multiple of the start; above 1 it lifts the lr past the start) from `start_steps` of the run on: the field's
        lr_field_floor (stop 30), the pose lr none. The floor waits for start_steps, where a run from identity
        compares its starts, so that no floor can change them or their choice (a floor above the schedule's value
        there lifts the lr once they are compared)."""
        p = self.it / max(self.steps, 1)
        field_floor = float(self.cfg["lr_field_floor"]) if p >= float(self.cfg["start_steps"]) else 0.0
        for opt, lr0, lr1, floor in [(self.opt_field, "lr_field", "lr_field_end", field_floor),
                                     (self.opt_pose, "lr_pose", "lr_pose_end", 0.0)]:
            if opt is None:
                continue
            start = float(self.cfg[lr0])
            lr = max(start * (float(self.cfg[lr1]) / start) ** p, start * floor)
            for g in opt.param_groups:
                g["lr"] = lr

    def step(self) -> float:
        """One iteration on `n_rays` random pixels of random training images. Returns the MSE."""
        self._set_lr()
        self._update_occupancy()
        with record_function("nerf.sample"):
            idx, pix = self.sample_pixels(int(self.cfg["n_rays"]))
            target = self.targets(idx, pix)
        out = self.render_rays(self.uv[pix], idx, self.poses(idx), self.intrinsics(idx), True, self.alpha())
        loss = torch.mean((out["rgb"] - target) ** 2)
        total = loss
        prior = float(self.cfg.get("pose_prior", 0.0))
        if prior > 0 and self.opt_pose is not None:
            # a Gaussian prior on the corrections (a trust region about the initial poses): along directions
            # the images barely constrain (forward-facing: rotation against translation) the small, biased
            # photometric gradients of an imperfect field would otherwise walk a good init away
            total = loss + prior * self.poses.twists().pow(2).sum(-1).mean()
        self.opt_field.zero_grad(set_to_none=True)
        if self.opt_pose is not None:
            self.opt_pose.zero_grad(set_to_none=True)
        with record_function("nerf.backward"):
            total.backward()
        with record_function("nerf.optimiser"):
            self.opt_field.step()
            # poses wait until the field holds a rough consensus (pose_warmup: fraction of the run); before
            # that the gradients of an untrained field only push the cameras around at random
            if self.opt_pose is not None and self.it >= float(self.cfg.get("pose_warmup", 0.0)) * self.steps:
                self.opt_pose.step()
        self.it += 1
        return float(loss.detach())

    @torch.no_grad()
    def render_image(self, i: int, world_from_cam: torch.Tensor | None = None, chunk: int = 4096):
        """Render image i (at its current pose, or `world_from_cam` (4, 4)). Returns rgb (H, W, 3), depth (H, W)
        (camera depth; 0 where the ray misses the box)."""
        idx_all = torch.full((self.h * self.w,), i, device=self.device, dtype=torch.long)
        pose = self.poses.all()[i] if world_from_cam is None else world_from_cam.to(self.device, torch.float32)
        K = self.intrinsics(idx_all[:1])[0]
        rgbs, depths = [], []
        for s in range(0, self.h * self.w, chunk):
            uv = self.uv[s:s + chunk]
            out = self.render_rays(uv, idx_all[s:s + chunk], pose.expand(len(uv), 4, 4), K.expand(len(uv), 3, 3),
                                   False, self.alpha())
            rgbs.append(out["rgb"])
            depths.append(out["depth"])
        return (torch.cat(rgbs).view(self.h, self.w, 3).clamp(0, 1).cpu().numpy(),
                torch.cat(depths).view(self.h, self.w).cpu().numpy())

    @torch.no_grad()
    def current_poses(self) -> np.ndarray:
        return self.poses.all().double().cpu().numpy()

    def current_K(self) -> np.ndarray:
        with torch.no_grad():
            return self.intrinsics(torch.arange(self.n, device=self.device)).double().cpu().numpy()

    def refine_test_poses(self, indices: np.ndarray, world_from_cam_start: np.ndarray, steps: int) -> np.ndarray:
        """Photometric pose refinement of held-out views with the field frozen (BARF's test-time protocol).

        world_from_cam_start: (M, 4, 4) starting poses of images `indices`. Returns refined (M, 4, 4).
        """
        corr = PoseCorrections(world_from_cam_start, np.zeros(len(indices), bool),
                               trans_scale=self.trans_scale).to(self.device)
        if steps <= 0:
            return world_from_cam_start
        opt = torch.optim.Adam([corr.xi], lr=float(self.cfg["lr_pose"]))
        idx_t = torch.as_tensor(np.asarray(indices), device=self.device)
        R = int(self.cfg["n_rays"])
        for p in self.field.parameters():
            p.requires_grad_(False)
        try:
            for _ in range(steps):
                local = torch.randint(len(indices), (R,), generator=self.gen, device=self.device)
                pix = torch.randint(self.h * self.w, (R,), generator=self.gen, device=self.device)
                out = self.render_rays(self.uv[pix], idx_t[local], corr(local), self.intrinsics(idx_t[local]),
                                       True, self.alpha())
                loss = torch.mean((out["rgb"] - self.images[idx_t[local], pix]) ** 2)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
        finally:
            for p in self.field.parameters():
                p.requires_grad_(True)
        with torch.no_grad():
            return corr.all().double().cpu().numpy()


def timed_steps(trainer: NerfTrainer, n: int) -> float:
    """Run n steps, return iterations per second (benchmark helper)."""
    t0 = time.perf_counter()
    for _ in range(n):
        trainer.step()
    return n / max(time.perf_counter() - t0, 1e-9)
