"""Volume rendering (NeRF's quadrature), pure torch.

alpha_i = 1 - exp(-sigma_i delta_i), T_i = prod_{j<i} (1 - alpha_j), w_i = T_i alpha_i,
C = sum_i w_i c_i + (1 - sum_i w_i) * background. delta_i is the world distance between samples (the last
one extends to the segment's end, so a ray's whole in-box segment is covered).
"""

from __future__ import annotations

import torch


def sample_deltas(t: torch.Tensor, t_far: torch.Tensor, dir_norm: torch.Tensor) -> torch.Tensor:
    """World-space lengths (R, S) of the intervals of samples t (R, S) along rays with |d| = dir_norm (R,)."""
    dt = torch.cat([t[:, 1:] - t[:, :-1], (t_far[:, None] - t[:, -1:]).clamp_min(1e-4)], -1)
    return dt * dir_norm[:, None]


def render_weights(sigma: torch.Tensor, deltas: torch.Tensor) -> torch.Tensor:
    """Rendering weights w_i = T_i alpha_i (R, S) of densities sigma (R, S) >= 0 over intervals deltas (R, S)."""
    alpha = 1.0 - torch.exp(-sigma * deltas)
    # exclusive cumulative product of (1 - alpha): transmittance before each sample
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha + 1e-10], -1), -1)[:, :-1]
    return alpha * trans


def composite(sigma: torch.Tensor, rgb: torch.Tensor, deltas: torch.Tensor, t: torch.Tensor,
              background: torch.Tensor | float | None = None) -> dict[str, torch.Tensor]:
    """Render rays from densities sigma (R, S) >= 0, colours rgb (R, S, 3), deltas (R, S), sample params t (R, S).

    background: (3,) or scalar colour behind the volume (None: black). Returns rgb (R, 3), depth (R,)
    (expected t, i.e. camera depth for unit-z directions, with background weight at the last sample),
    opacity (R,) and weights (R, S).
    """
    weights = render_weights(sigma, deltas)
    opacity = weights.sum(-1)
    color = (weights[..., None] * rgb).sum(-2)
    if background is not None:
        color = color + (1.0 - opacity)[:, None] * torch.as_tensor(background, dtype=color.dtype, device=color.device)
    depth = (weights * t).sum(-1) + (1.0 - opacity) * t[:, -1]
    return {"rgb": color, "depth": depth, "opacity": opacity, "weights": weights}
