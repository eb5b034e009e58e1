"""Positional encoding and BARF's coarse-to-fine weights, pure torch.

BARF (Lin et al. 2021, eq. 14): with progress alpha = L * (p - start) / (end - start) in [0, L], frequency
band k is weighted w_k = (1 - cos(pi * clamp(alpha - k, 0, 1))) / 2: bands open one after the other, each
smoothly, so early pose gradients come from a smooth (low-frequency) signal. The same weights gate the
resolution levels of the grid field.
"""

from __future__ import annotations

import math

import torch


def c2f_alpha(progress: float, n_bands: int, start: float, end: float) -> float:
    """BARF's alpha in [0, n_bands] for training progress in [0, 1] and the window [start, end]."""
    if end <= start:
        return float(n_bands) if progress >= start else 0.0
    return float(n_bands) * min(max((progress - start) / (end - start), 0.0), 1.0)


def c2f_weights(alpha: float, n_bands: int, device=None) -> torch.Tensor:
    """Weights (n_bands,) of BARF's coarse-to-fine schedule at `alpha` (alpha >= n_bands: all ones)."""
    k = torch.arange(n_bands, dtype=torch.float32, device=device)
    return (1.0 - torch.cos(math.pi * (alpha - k).clamp(0.0, 1.0))) / 2.0


def positional_encoding(x: torch.Tensor, n_freqs: int, weights: torch.Tensor | None = None) -> torch.Tensor:
    """NeRF encoding of x (..., D): [x, sin(2^k pi x), cos(2^k pi x) for k < n_freqs] -> (..., D (1 + 2 n_freqs)).

    weights (n_freqs,): BARF's per-band weights (None: all ones). Layout per band: sin of all D, then cos.
    """
    freqs = (2.0 ** torch.arange(n_freqs, dtype=x.dtype, device=x.device)) * math.pi
    xf = x[..., None, :] * freqs[:, None]  # (..., F, D)
    enc = torch.cat([torch.sin(xf), torch.cos(xf)], -1)  # (..., F, 2D)
    if weights is not None:
        enc = enc * weights.to(x.dtype)[:, None]
    return torch.cat([x, enc.flatten(-2)], -1)
