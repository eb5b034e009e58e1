"""Radiance fields: point (P, 3) in normalised coordinates [-1, 1]^3 -> density sigma (P,) >= 0, colour (P, 3).

Two fields, both with BARF's coarse-to-fine gate (encoding.c2f_weights) on their frequency content:
- `MLPField`: BARF's design, positional encoding of the point (bands gated) into an MLP.
- `GridField`: a multi-resolution stack of dense 3D feature grids (trilinear, torch grid_sample) decoded by
  a small MLP. Level l (coarse to fine) is multiplied by the c2f weight of band l, so early on only the
  coarse grids shape the image and the pose gradients are smooth; it is much faster than the MLP on a CPU.
Colour is view-independent (the pose signal on Blender/LLFF scenes comes from diffuse appearance).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch.profiler import record_function

from methods.nerf.encoding import c2f_weights, positional_encoding


def level_weights(alpha: float, n_levels: int, device=None) -> torch.Tensor:
    """Coarse-to-fine weights (n_levels,) of grid levels: the coarsest level is always open (as BARF always
    passes the raw coordinates), level l >= 1 opens as alpha goes from l - 1 to l (alpha in [0, n_levels - 1])."""
    return torch.cat([torch.ones(1, device=device), c2f_weights(alpha, n_levels - 1, device)])


class MLPField(torch.nn.Module):
    """BARF-style field: PE(x) (n_freqs bands, gated) -> `depth` x `width` ReLU MLP -> (sigma, rgb)."""

    def __init__(self, n_freqs: int = 6, width: int = 128, depth: int = 4):
        super().__init__()
        self.n_bands = n_freqs
        self.n_c2f = n_freqs  # alpha runs over [0, n_freqs]
        layers, d_in = [], 3 * (1 + 2 * n_freqs)
        for _ in range(depth):
            layers += [torch.nn.Linear(d_in, width), torch.nn.ReLU()]
            d_in = width
        self.mlp = torch.nn.Sequential(*layers, torch.nn.Linear(width, 4))

    def forward(self, x: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
        w = c2f_weights(alpha, self.n_bands, x.device)
        with record_function("nerf.encode"):
            enc = positional_encoding(x, self.n_bands, w)
        with record_function("nerf.decode"):
            out = self.mlp(enc)
            return F.softplus(out[:, 0] - 1.0), torch.sigmoid(out[:, 1:])


class GridField(torch.nn.Module):
    """Multi-resolution dense grids: resolutions (L,) with `channels` features each -> MLP (width) -> (sigma, rgb).

    Grids start at small random values (so the decoder sees varied inputs) and the decoder's density bias
    starts negative (empty space), which keeps early renders close to the background.
    """

    def __init__(self, resolutions=(16, 32, 64, 128), channels: int = 4, width: int = 64, seed: int = 0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.resolutions = tuple(int(r) for r in resolutions)
        self.n_bands = len(self.resolutions)
        self.n_c2f = self.n_bands - 1  # alpha runs over [0, L - 1]; level 0 always open
        self.channels = channels
        self.grids = torch.nn.ParameterList(
            [torch.nn.Parameter(1e-2 * torch.randn(1, channels, r, r, r, generator=gen)) for r in self.resolutions]
        )
        self.decoder = torch.nn.Sequential(
            torch.nn.Linear(channels * self.n_bands, width), torch.nn.ReLU(), torch.nn.Linear(width, 4)
        )

    def features(self, x: torch.Tensor, alpha: float) -> torch.Tensor:
        """Gated, concatenated trilinear features (P, L * channels) at points x (P, 3) in [-1, 1]^3."""
        w = level_weights(alpha, self.n_bands, x.device)
        coords = x.view(1, 1, 1, -1, 3)  # grid_sample's (x, y, z) index (W, H, D) of the volume
        feats = []
        for level, grid in enumerate(self.grids):
            if float(w[level]) == 0.0:
                # closed band: contributes zeros and no gradient (saves the lookup)
                feats.append(x.new_zeros(x.shape[0], self.channels))
                continue
            f = F.grid_sample(grid, coords, mode="bilinear", padding_mode="border", align_corners=True)
            feats.append(f.view(self.channels, -1).t() * w[level])
        return torch.cat(feats, -1)

    def forward(self, x: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
        with record_function("nerf.encode"):
            feats = self.features(x, alpha)
        with record_function("nerf.decode"):
            out = self.decoder(feats)
            return F.softplus(out[:, 0] - 1.0), torch.sigmoid(out[:, 1:])


def smooth_position_gradient(x: torch.Tensor, resolution: int) -> torch.Tensor:
    """Identity on x (P, 3) in [-1, 1] (align_corners grid of `resolution` cells), but the gradient reaching x
    is scaled by 6 f (1 - f), f the fractional position inside the cell.

    Linear interpolation's gradient w.r.t. the position is constant inside a cell and jumps at its faces;
    these jumps make pose gradients erratic. Scaling by the derivative of smoothstep (which averages to 1
    over a cell) makes it continuous while the rendered value stays exactly the linear interpolation
    (the straight-through idea of Heo et al., "Robust camera pose refinement for multi-resolution hash
    encoding", ICML 2023).
    """
    u = (x.detach() + 1.0) * 0.5 * (resolution - 1)
    frac = u - torch.floor(u)
    scale = 6.0 * frac * (1.0 - frac)
    return x * scale + (x * (1.0 - scale)).detach()


class TriplaneField(torch.nn.Module):
    """Multi-resolution tri-planes: per level l three feature planes (xy, xz, yz) of resolutions[l]^2 x channels,
    bilinearly sampled and concatenated (P, 3 * channels * L), gated per level by c2f, decoded by a small MLP.

    Memory and optimiser cost grow with r^2 instead of r^3, which is what makes fine levels affordable on a CPU.
    """

    def __init__(self, resolutions=(32, 64, 128, 256), channels: int = 4, width: int = 64, seed: int = 0,
                 combine: str = "product", smooth_grad: bool = True):
        super().__init__()
        self.smooth_grad = smooth_grad
        gen = torch.Generator().manual_seed(seed)
        self.resolutions = tuple(int(r) for r in resolutions)
        self.n_bands = len(self.resolutions)
        self.n_c2f = self.n_bands - 1  # alpha runs over [0, L - 1]; level 0 always open
        self.channels = channels
        self.combine = combine
        # product (K-Planes): a level's feature is the Hadamard product of its three planes, which can carve
        # 3D structure that a sum or concatenation of planes cannot; planes start near 1 so products are O(1).
        if combine == "product":
            init = [1.0 + 0.1 * torch.randn(3, channels, r, r, generator=gen) for r in self.resolutions]
        else:
            init = [0.1 * torch.randn(3, channels, r, r, generator=gen) for r in self.resolutions]
        self.planes = torch.nn.ParameterList([torch.nn.Parameter(p) for p in init])
        d_level = channels if combine == "product" else 3 * channels
        self.d_level = d_level
        self.decoder = torch.nn.Sequential(
            torch.nn.Linear(d_level * self.n_bands, width), torch.nn.ReLU(), torch.nn.Linear(width, 4)
        )

    def features(self, x: torch.Tensor, alpha: float) -> torch.Tensor:
        """Gated features (P, L * 3 * channels) at points x (P, 3) in [-1, 1]^3."""
        w = level_weights(alpha, self.n_bands, x.device)
        feats = []
        for level, planes in enumerate(self.planes):
            if float(w[level]) == 0.0:
                feats.append(x.new_zeros(x.shape[0], self.d_level))
                continue
            xl = smooth_position_gradient(x, self.resolutions[level]) if self.smooth_grad else x
            # (3, 1, P, 2): the xy, xz, yz planes; slices, not index lists (whose backward is a scatter)
            coords = torch.stack([xl[:, :2], xl[:, ::2], xl[:, 1:]])[:, None]
            f = F.grid_sample(planes, coords, mode="bilinear", padding_mode="border", align_corners=True)
            f = f.view(3, self.channels, -1)
            f = f.prod(0) if self.combine == "product" else f.reshape(3 * self.channels, -1)
            feats.append(f.t() * w[level])
        return torch.cat(feats, -1)

    def forward(self, x: torch.Tensor, alpha: float) -> tuple[torch.Tensor, torch.Tensor]:
        with record_function("nerf.encode"):
            feats = self.features(x, alpha)
        with record_function("nerf.decode"):
            out = self.decoder(feats)
            return F.softplus(out[:, 0] - 1.0), torch.sigmoid(out[:, 1:])


def make_field(kind: str, config: dict, seed: int) -> torch.nn.Module:
    """The field `kind` with every parameter drawn from `seed`: the grids from their own generator, the decoder's
    layers (torch.nn.Linear's init draws from torch's global generator) from the global one seeded with `seed` for
    the construction only, then restored. That is the state NerfBase.run leaves it in (torch.manual_seed(seed) just
    before), so runs keep their numbers; a trainer built on its own (tests, benchmarks) now repeats them too."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return _make_field(kind, config, seed)


def _make_field(kind: str, config: dict, seed: int) -> torch.nn.Module:
    if kind == "triplane":
        return TriplaneField(tuple(config["grid_resolutions"]), int(config["grid_channels"]), int(config["width"]), seed,
                             str(config.get("triplane_combine", "product")), bool(config.get("smooth_grad", True)))
    if kind == "grid":
        return GridField(tuple(config["grid_resolutions"]), int(config["grid_channels"]), int(config["width"]), seed)
    if kind == "mlp":
        return MLPField(int(config["n_freqs"]), int(config["width"]), int(config["depth"]))
    raise ValueError(f"nerf field '{kind}': expected triplane, grid or mlp")  # NerfOptions.field's choices
