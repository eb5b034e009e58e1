"""TransformationNet (seed 000): relative camera pose from an optical-flow field, as a small torch network.

Input: flow (B, 2, H, W) at the working resolution, in *normalised* units (pixels divided by the focal length in
pixels, so cameras with different intrinsics look alike), plus the normalised pixel coordinates (B, 2, H, W)
((u - cx) / f, (v - cy) / f) when `coord_channels` is on (the seed feeds flow only; the coordinates let the network
tell a translation's focus of expansion from a rotation when the principal point or field of view differs).

Structure (faithful to the seed's Figure 3-2, with the vague parts made concrete):
  shared  = stem + two residual stages (the seed: "shared weights in the first three layers")
  t       = translation head(shared(flow))                      -- translation predicted first
  rho     = 1x1 conv (learned magnitude map) on the shared features, upsampled to the flow resolution
  flow_r  = flow - rho * A(x) t       with A(x) = [[-1, 0, x], [0, -1, y]]: the first-order flow a camera translation
            t induces at normalised pixel x with inverse depth rho (the seed subtracts "x and y translation with a
            certain magnitude" and divides by another for z; this is that idea written out, with rho learned)
  R       = rotation head(shared(flow_r))                       -- rotation from what remains
Outputs go through tanh(x / temperature) (the seed's "dividing the parameter in the tanh function by a certain
magnitude"). Translation is in units of `t_scale` x (median scene depth of camera i); rotation is either the 9 matrix
entries (seed; projected to SO(3) at inference) or the 6D representation of Zhou et al. 2019 (Gram-Schmidt).

Uncertainty (`uncertainty`, not in the seed): a small MLP on the two heads' pooled features (detached, so it reads
what the pose branches compute without changing them) predicts log_var (B, 2), the log of the expected squared
rotation error [rad^2] and squared translation-direction error [rad^2] of this very prediction (trained by a Gaussian
negative log-likelihood on the detached errors, methods/transnet/train.py). The pose graph weights each edge by it
(methods/flow/chain.py).

Pose convention of the outputs: the relative pose i_from_j (camera j in camera i's frame) for flow i -> j.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

MODEL_DEFAULTS: dict = {
    "width": 16,  # channels of the stem; stages have 2x and 4x
    "coord_channels": True,
    "rot_repr": "matrix",  # "matrix" (seed: 9 entries, MSE) or "6d" (geodesic loss)
    "tanh_temperature": 2.0,
    "flow_gain": 10.0,  # normalised flow is ~0.01-0.1; multiplied by this before the first conv
    "work_h": 48,
    "work_w": 64,
    "uncertainty": False,  # predict log_var (B, 2); off here so checkpoints without the layer still load
}
# log_var is clamped to this range [log rad^2]: 1e-7 rad^2 (0.02 deg) to e^1 rad^2 (95 deg)
LOG_VAR_RANGE = (-16.0, 1.0)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs, BN, identity or 1x1 projection shortcut)."""

    def __init__(self, c_in: int, c_out: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.short = None
        if stride != 1 or c_in != c_out:
            self.short = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.short is None else self.short(x)))


class Head(nn.Module):
    """Branch-specific stage + global pooling + linear output with tanh(x / T)."""

    def __init__(self, c_in: int, c_mid: int, n_out: int, temperature: float) -> None:
        super().__init__()
        self.block = BasicBlock(c_in, c_mid, 2)
        self.fc = nn.Linear(c_mid, n_out)
        self.temperature = temperature

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(tanh output (B, n_out), pooled features (B, c_mid))."""
        y = self.block(x).mean(dim=(2, 3))
        return torch.tanh(self.fc(y) / self.temperature), y


def normalised_grid(h: int, w: int, K_work: torch.Tensor) -> torch.Tensor:
    """Normalised pixel coordinates (B, 2, h, w) for working-resolution intrinsics K_work (B, 3, 3)."""
    ys, xs = torch.meshgrid(torch.arange(h, dtype=K_work.dtype, device=K_work.device),
                            torch.arange(w, dtype=K_work.dtype, device=K_work.device), indexing="ij")
    fx, fy = K_work[:, 0, 0, None, None], K_work[:, 1, 1, None, None]
    cx, cy = K_work[:, 0, 2, None, None], K_work[:, 1, 2, None, None]
    return torch.stack([(xs[None] - cx) / fx, (ys[None] - cy) / fy], 1)


def rotation_from_6d(x: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3): Gram-Schmidt of the two 3-vectors; they become the first two *columns*."""
    a, b = x[:, :3], x[:, 3:]
    c1 = F.normalize(a, dim=1)
    c2 = F.normalize(b - (c1 * b).sum(1, keepdim=True) * c1, dim=1)
    c3 = torch.cross(c1, c2, dim=1)
    return torch.stack([c1, c2, c3], -1)


class TransformationNet(nn.Module):
    """See the module docstring. forward(flow_norm (B,2,H,W), K_work (B,3,3)) -> dict(t (B,3), rot_raw, R (B,3,3),
    residual, and log_var (B, 2) [log rad^2: rotation, translation direction] when `uncertainty` is on)."""

    def __init__(self, config: dict | None = None) -> None:
        super().__init__()
        cfg = {**MODEL_DEFAULTS, **(config or {})}
        self.config = cfg
        c = int(cfg["width"])
        c_in = 4 if cfg["coord_channels"] else 2
        self.shared = nn.Sequential(
            nn.Conv2d(c_in, c, 3, 2, 1, bias=False), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
            BasicBlock(c, 2 * c, 2),
            BasicBlock(2 * c, 4 * c, 2),
        )
        T = float(cfg["tanh_temperature"])
        self.t_head = Head(4 * c, 4 * c, 3, T)
        self.magnitude = nn.Conv2d(4 * c, 1, 1)  # learned inverse-depth-like magnitude (the seed's 1x1 conv)
        self.r_head = Head(4 * c, 4 * c, 9 if cfg["rot_repr"] == "matrix" else 6, T)
        if cfg["rot_repr"] == "6d":
            # start at the identity: the 6D outputs (c1, c2) = (e_x, e_y) after the tanh
            nn.init.zeros_(self.r_head.fc.weight)
            with torch.no_grad():
                self.r_head.fc.bias.copy_(torch.tensor([2.0, 0, 0, 0, 2.0, 0]))
        else:
            nn.init.zeros_(self.r_head.fc.weight)
            with torch.no_grad():
                self.r_head.fc.bias.copy_(torch.eye(3).flatten() * 2.0)
        self.uncertainty = None
        if cfg["uncertainty"]:
            self.uncertainty = nn.Sequential(nn.Linear(8 * c, 2 * c), nn.ReLU(inplace=True), nn.Linear(2 * c, 2))
            nn.init.zeros_(self.uncertainty[2].weight)
            with torch.no_grad():  # start at (10 degrees)^2 for both
                self.uncertainty[2].bias.fill_(2.0 * math.log(math.radians(10.0)))

    def _input(self, flow: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
        x = flow * float(self.config["flow_gain"])
        return torch.cat([x, grid], 1) if self.config["coord_channels"] else x

    def forward(self, flow_norm: torch.Tensor, K_work: torch.Tensor) -> dict[str, torch.Tensor]:
        b, _, h, w = flow_norm.shape
        grid = normalised_grid(h, w, K_work)
        feat = self.shared(self._input(flow_norm, grid))
        t, t_feat = self.t_head(feat)
        rho = F.interpolate(self.magnitude(feat), size=(h, w), mode="bilinear", align_corners=False)
        x, y = grid[:, 0], grid[:, 1]
        induced = torch.stack([-t[:, 0, None, None] + x * t[:, 2, None, None],
                               -t[:, 1, None, None] + y * t[:, 2, None, None]], 1)
        residual = flow_norm - rho * induced
        raw, r_feat = self.r_head(self.shared(self._input(residual, grid)))
        if self.config["rot_repr"] == "6d":
            R = rotation_from_6d(raw)
        else:
            R = raw.view(b, 3, 3)
        out = {"t": t, "rot_raw": raw, "R": R, "residual": residual}
        if self.uncertainty is not None:
            out["log_var"] = self.uncertainty(torch.cat([t_feat, r_feat], 1).detach()).clamp(*LOG_VAR_RANGE)
        return out


def geodesic_angle(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Angle [rad] between rotations (B, 3, 3), stable near 0 (acos clamp with margin)."""
    cos = ((R_a.transpose(1, 2) @ R_b).diagonal(dim1=1, dim2=2).sum(-1) - 1.0) / 2.0
    return torch.acos(cos.clamp(-1.0 + 1e-6, 1.0 - 1e-6))


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
