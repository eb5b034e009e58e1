"""Learned se(3) pose corrections in torch, the initial-pose protocols (noise, identity), and the depth mirror of a
forward-facing rig (a second start from identity).

Convention: poses are `world_from_cam` (..., 4, 4), OpenCV camera axes. A correction xi = [rho, omega]
(6,) (same order as harness.core.geometry.se3_exp) acts in the camera frame (right-multiplied):

    world_from_cam = world_from_cam_init @ se3_exp(xi)

so omega rotates the camera about its own centre and rho moves it along its own axes. This is BARF's
choice expressed in our convention: BARF composes `cam_from_world = exp(dxi) @ cam_from_world_init`,
i.e. world_from_cam = world_from_cam_init @ exp(-dxi), the same family with the sign folded into xi.

Noise protocol (BARF Blender, noise 0.15): `world_from_cam_noisy = world_from_cam @ se3_exp(n)` with
n ~ N(0, sigma^2 I_6), i.e. the perturbation is applied in the camera frame (BARF applies its noise to the
world-to-camera matrix on the left, which is the camera frame too; the Gaussian is symmetric so the sign
does not matter).
"""

from __future__ import annotations

import numpy as np
import torch

from harness.core.geometry import se3_exp as se3_exp_np
from harness.core.geometry import so3_exp


def hat_torch(v: torch.Tensor) -> torch.Tensor:
    """Skew matrices (..., 3, 3) of vectors (..., 3)."""
    zero = torch.zeros_like(v[..., 0])
    return torch.stack([
        torch.stack([zero, -v[..., 2], v[..., 1]], -1),
        torch.stack([v[..., 2], zero, -v[..., 0]], -1),
        torch.stack([-v[..., 1], v[..., 0], zero], -1),
    ], -2)


def _taylor_coeffs(theta: torch.Tensor):
    """sin(t)/t, (1-cos t)/t^2, (t - sin t)/t^3 with series near 0 (keeps gradients finite at xi = 0)."""
    small = theta < 1e-3
    th = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    a = torch.where(small, 1 - t2 / 6 + t2 * t2 / 120, torch.sin(th) / th)
    b = torch.where(small, 0.5 - t2 / 24 + t2 * t2 / 720, (1 - torch.cos(th)) / (th * th))
    c = torch.where(small, 1.0 / 6 - t2 / 120 + t2 * t2 / 5040, (th - torch.sin(th)) / (th * th * th))
    return a, b, c


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists (..., 6) [rho, omega] -> rigid transforms (..., 4, 4); equals harness.core.geometry.se3_exp.

    Closed form (Rodrigues and the V matrix) in a dozen tensor ops. kornia's Se3.exp gives the same values and
    gradients (tests/test_nerf.py checks), but through quaternions in ~190 small ops per call: on 100 cameras
    it cost 2.4x this per training step on the CPU (68.5 against 28.7 ms self CPU, forward and backward).
    """
    rho, omega = xi[..., :3], xi[..., 3:]
    theta = omega.norm(dim=-1, keepdim=True)[..., None]  # (..., 1, 1)
    W = hat_torch(omega)
    W2 = W @ W
    a, b, c = _taylor_coeffs(theta)
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand(W.shape)
    R = eye + a * W + b * W2
    V = eye + b * W + c * W2
    t = (V @ rho[..., None])[..., 0]
    bottom = torch.zeros(xi.shape[:-1] + (1, 4), dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([torch.cat([R, t[..., None]], -1), bottom], -2)


class PoseCorrections(torch.nn.Module):
    """One learned se(3) correction per image, composed on the right of its initial world_from_cam.

    world_from_cam_init: (N, 4, 4); fixed: (N,) bool, images whose correction stays zero (the gauge).
    pivot_depth: (N,) or None. With a pivot at depth d on the optical axis (P = translation (0, 0, d) in the
    camera frame) the correction is `init @ P @ se3_exp(xi) @ P^-1`: omega then orbits the camera about the
    point it looks at (for an object-centric scene, the object) and rho shifts it. The same manifold as d = 0,
    but the weak direction (orbit: only parallax changes) and the strong one (image shift) fall on separate
    coordinates, which suits Adam's per-coordinate steps far better than pan/translate mixed together.
    trans_scale: the twist's translation is trans_scale * xi[:3] (its rotation xi[3:]): Adam moves every
    coordinate of xi by about its learning rate per step, so this sets the translation step (in scene units)
    against the rotation step (radians).
    layout: one more learned rotation (3,) shared by all free cameras, which turns their centres about an anchor
    (the fixed cameras' mean centre, else all cameras') and leaves their orientations: the forward-facing weak
    mode, the centre layout tilting against the orientations, which in the per-camera twists is 6N small, noisy
    coordinates (each camera moving along its optical axis in proportion to its offset) and here one that Adam
    steps at full size.
    forward(indices (R,)) -> world_from_cam (R, 4, 4) float32, differentiable in the corrections.
    """

    def __init__(self, world_from_cam_init: np.ndarray, fixed: np.ndarray, pivot_depth: np.ndarray | None = None,
                 trans_scale: float = 1.0, layout: bool = False):
        super().__init__()
        n = len(world_from_cam_init)
        self.register_buffer("init", torch.as_tensor(np.asarray(world_from_cam_init), dtype=torch.float32))
        self.register_buffer("free", torch.as_tensor(~np.asarray(fixed, bool), dtype=torch.float32)[:, None])
        self.register_buffer("scale", torch.tensor([trans_scale] * 3 + [1.0] * 3, dtype=torch.float32))
        P = torch.eye(4).repeat(n, 1, 1)
        if pivot_depth is not None:
            P[:, 2, 3] = torch.as_tensor(np.asarray(pivot_depth), dtype=torch.float32)
        P_inv = P.clone()
        P_inv[:, 2, 3] = -P[:, 2, 3]
        self.register_buffer("pivot", P)
        self.register_buffer("pivot_inv", P_inv)
        self.xi = torch.nn.Parameter(torch.zeros(n, 6))
        self.layout = torch.nn.Parameter(torch.zeros(3)) if layout else None
        # the layout's anchor, the mean centre of these cameras: the fixed ones, else all; chosen once here, not per
        # step (the gauge does not change during a run, and a per-step test of it is a device sync on a GPU)
        held = np.asarray(fixed, bool)
        self.register_buffer("anchor_idx", torch.as_tensor(np.flatnonzero(held if held.any() else np.ones(n, bool))))

    def twists(self) -> torch.Tensor:
        """The corrections (N, 6) [rho, omega] in scene units and radians (zero for fixed images)."""
        return self.xi * self.scale * self.free

    def all(self) -> torch.Tensor:
        """Current world_from_cam (N, 4, 4)."""
        pose = self.init @ self.pivot @ se3_exp(self.twists()) @ self.pivot_inv
        if self.layout is None:
            return pose
        R = se3_exp(torch.cat([self.layout.new_zeros(3), self.layout]))[:3, :3]
        centres = pose[:, :3, 3]
        anchor = centres.index_select(0, self.anchor_idx).mean(0)
        turned = anchor + (centres - anchor) @ R.T
        centres = torch.where(self.free > 0, turned, centres)  # fixed cameras (free = 0) stay
        return torch.cat([torch.cat([pose[:, :3, :3], centres[..., None]], -1), pose[:, 3:]], -2)

    def forward(self, indices: torch.Tensor) -> torch.Tensor:
        # one exponential per camera, then a gather per ray (R rays share N << R cameras)
        return self.all()[indices]


def perturb_poses(world_from_cam: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """BARF's Blender protocol: world_from_cam @ se3_exp(n), n ~ N(0, sigma^2 I_6) per image. (N,4,4) -> (N,4,4)."""
    noise = rng.standard_normal((len(world_from_cam), 6)) * sigma
    return np.asarray(world_from_cam, np.float64) @ se3_exp_np(noise)


def depth_mirror(world_from_cam: np.ndarray, disparity: float) -> np.ndarray:
    """The depth-reversed twin of a forward-facing rig: (N, 4, 4) world_from_cam -> (N, 4, 4).

    With small baselines the images cannot tell a rig and scene from their mirror: a camera at offset o across the
    view sees a point at inverse depth rho and angle a from the rig's axis at a - o rho - theta (theta: the camera's
    turn); negating every offset and mirroring the inverse depths about m, rho' = 2 m - rho, changes o rho only by
    2 o m, which turning each camera by 2 o m takes up. Only the perspective terms of second order differ, so a
    pose refinement from identity can fall into either (methods/nerf/README.md, stop 28).

    Built here from the rig alone: each centre's offset across the mean optical axis (its component along the
    axis kept) is negated, and each camera turns by the rotation that takes its ray to the pivot, the point at
    inverse depth `disparity` on the mean axis from the mean centre, onto the mirrored centre's ray, so that the
    pivot (which the mirror maps to itself) stays at the same pixel. Applying it twice gives the rig back, up to
    the small turn of the mean axis between the two (~1e-6 on a rig of 0.05 offsets and 1 deg turns).
    """
    poses = np.asarray(world_from_cam, np.float64)
    centres = poses[:, :3, 3]
    mean_centre = centres.mean(0)
    axis = poses[:, :3, 2].mean(0)  # OpenCV: the optical axis is the camera's +z
    axis /= np.linalg.norm(axis)
    offsets = centres - mean_centre
    across = offsets - np.outer(offsets @ axis, axis)
    mirrored = centres - 2.0 * across
    pivot = mean_centre + axis / disparity
    a = pivot - centres
    b = pivot - mirrored
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    cross = np.cross(a, b)
    sin = np.linalg.norm(cross, axis=1, keepdims=True)
    angle = np.arctan2(sin, np.einsum("ni,ni->n", a, b)[:, None])
    turn = so3_exp(np.where(sin > 1e-12, cross / np.maximum(sin, 1e-12) * angle, 0.0))
    out = poses.copy()
    out[:, :3, :3] = turn @ poses[:, :3, :3]
    out[:, :3, 3] = mirrored
    return out
