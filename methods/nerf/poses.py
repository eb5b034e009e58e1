"""Learned se(3) pose corrections in torch, and the initial-pose protocols (noise, identity).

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
from kornia.geometry.liegroup import Se3

from harness.core.geometry import se3_exp as se3_exp_np


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twists (..., 6) [rho, omega] -> rigid transforms (..., 4, 4); equals harness.core.geometry.se3_exp.

    kornia's Se3.exp (same [rho, omega] order, V-matrix translation), whose gradient at xi = 0 is finite and
    exact: the corrections start there.
    """
    shape = xi.shape[:-1]
    out = Se3.exp(xi.reshape(-1, 6)).matrix().reshape(shape + (4, 4))
    # Se3 keeps its translation as module state, which marks the result as requiring grad even for a constant
    # input: a constant twist gives a constant transform
    return out if xi.requires_grad else out.detach()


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
    forward(indices (R,)) -> world_from_cam (R, 4, 4) float32, differentiable in the corrections.
    """

    def __init__(self, world_from_cam_init: np.ndarray, fixed: np.ndarray, pivot_depth: np.ndarray | None = None,
                 trans_scale: float = 1.0):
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

    def twists(self) -> torch.Tensor:
        """The corrections (N, 6) [rho, omega] in scene units and radians (zero for fixed images)."""
        return self.xi * self.scale * self.free

    def all(self) -> torch.Tensor:
        """Current world_from_cam (N, 4, 4)."""
        return self.init @ self.pivot @ se3_exp(self.twists()) @ self.pivot_inv

    def forward(self, indices: torch.Tensor) -> torch.Tensor:
        # one exponential per camera, then a gather per ray (R rays share N << R cameras)
        return self.all()[indices]


def perturb_poses(world_from_cam: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """BARF's Blender protocol: world_from_cam @ se3_exp(n), n ~ N(0, sigma^2 I_6) per image. (N,4,4) -> (N,4,4)."""
    noise = rng.standard_normal((len(world_from_cam), 6)) * sigma
    return np.asarray(world_from_cam, np.float64) @ se3_exp_np(noise)
