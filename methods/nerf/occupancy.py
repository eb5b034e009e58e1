"""An occupancy grid over the field's cube: samples in cells that hold nothing are never sent to the field.

On a CPU the field (tri-plane lookups, decoder, and their backward) is most of a step, and most samples of a
ray lie in empty space (lego: the air around the object inside the box; forward-facing: the air in front of the
surfaces). The grid keeps, per cell of a res^3 grid over the field coordinates [-1, 1]^3, a decaying maximum of
the opacity a sample in that cell would have (alpha = 1 - exp(-sigma * delta), delta the sampler's spacing
there), refreshed every few steps from the field itself at one jittered point per cell (instant-ngp's scheme).
Cells below the threshold, after a one-cell dilation, are empty; their samples get sigma = 0 and no field call.

A culled sample would have had alpha below the threshold, so the render changes by at most that much per
sample; its gradient (into the field and the poses) is lost, which is what makes the step cheaper.
Pure torch, no I/O. Coordinates outside the cube are clamped to it, as the grid fields' border padding does.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F


class OccupancyGrid:
    """res^3 cells over [-1, 1]^3 (x fastest, then y, then z), with a decaying max of each cell's opacity.

    spacing(x (P, 3)) -> (P,): the world-space length of a sample interval at field coordinates x (the sampler's
    spacing: constant in a box, growing with depth in NDC), so a density becomes the opacity a sample would have.
    """

    def __init__(self, resolution: int, threshold: float, spacing: Callable[[torch.Tensor], torch.Tensor],
                 device: torch.device, seed: int, decay: float = 0.95):
        self.res = int(resolution)
        self.threshold = float(threshold)
        self.decay = float(decay)
        self.spacing = spacing
        self.device = device
        # own random stream: refreshing the grid does not shift the training's draws
        self.gen = torch.Generator(device=device).manual_seed(seed + 7919)
        self.value = torch.full((self.res ** 3,), float("inf"), device=device)  # all occupied until refreshed
        self.occupied = torch.ones(self.res ** 3, dtype=torch.bool, device=device)
        r = torch.arange(self.res, device=device, dtype=torch.float32)
        z, y, x = torch.meshgrid(r, r, r, indexing="ij")
        self._cells = torch.stack([x.reshape(-1), y.reshape(-1), z.reshape(-1)], -1)  # (res^3, 3) cell indices

    @torch.no_grad()
    def refresh(self, density: Callable[[torch.Tensor], torch.Tensor], chunk: int = 65536) -> None:
        """Evaluate density(x (P, 3)) -> sigma (P,) at one random point per cell and update the grid."""
        u = torch.rand(self._cells.shape, generator=self.gen, device=self.device)
        x = (self._cells + u) * (2.0 / self.res) - 1.0
        alpha = torch.cat([1.0 - torch.exp(-density(x[s:s + chunk]) * self.spacing(x[s:s + chunk]))
                           for s in range(0, len(x), chunk)])
        self.value = torch.maximum(torch.where(torch.isinf(self.value), alpha, self.value * self.decay), alpha)
        grid = (self.value > self.threshold).float().view(1, 1, self.res, self.res, self.res)
        self.occupied = F.max_pool3d(grid, 3, stride=1, padding=1).view(-1) > 0

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        """Flat cell index (P,) of field coordinates x (P, 3), clamped into the cube."""
        i = ((x.detach() + 1.0) * (0.5 * self.res)).long().clamp_(0, self.res - 1)
        return i[:, 0] + self.res * (i[:, 1] + self.res * i[:, 2])

    def mask(self, x: torch.Tensor) -> torch.Tensor:
        """(P,) bool: the samples at x (P, 3) that lie in occupied cells."""
        return self.occupied[self.cell_index(x)]

    def occupied_fraction(self) -> float:
        return float(self.occupied.float().mean())
