"""Adaptation of TransformationNet to one scene without reference poses: fine-tuning on the scene's own flows with an
epipolar-consistency loss (test-time training; `transnet --set adapt=true`).

What it sees: the pairs the run estimates, each pair's dense flow (at the flow resolution) and the intrinsics, and
the network's own predictions before adaptation; no reference pose, depth or scale. What it changes: every weight of
a copy of the network (batch-norm statistics frozen), for a fixed number of Adam steps on all pairs at once.

Loss per pair (i, j), with the network's i_from_j = [R | t] (R made orthonormal by its polar factor, as at
inference) and correspondences x_i, x_j = K^-1 [u, 1] sampled on a grid of the flow (x_j = x_i + flow):
    epipolar:  mean over the correspondences of the Cauchy loss log(1 + (d / s)^2) of the Sampson distance d [px] to
               the epipolar geometry E = [t_ji]x R_ji of j_from_i (translation direction only: E is scale-free),
               s = `robust_px`; the Cauchy loss lets flow that failed (occlusions, periodic texture) pull little;
    prior:     prior_weight x (|R - R_0|_F^2 + |d - d_0|^2 + (log|t| - log|t_0|)^2) towards the unadapted
               prediction (R_0, direction d_0, length |t_0|): it holds the translation length, which the epipolar
               loss cannot see, and the network's answer where the flow constrains little.
The output stays the network's: a forward pass of the adapted weights, with its uncertainty head. With enough
steps and a weak prior each pair would approach its epipolar optimum (what flow-essential finds by RANSAC); the
defaults are a short adaptation, and the bench reports it on and off (benchmarks/transnet.py).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np

ADAPT_DEFAULTS: dict = {
    "steps": 60,
    "lr": 3e-4,
    "prior_weight": 0.05,
    "points": 256,  # correspondences per pair (grid of the flow)
    "robust_px": 2.0,
}


@dataclass
class AdaptResult:
    """The adapted model (eval mode) and what the adaptation did: losses before and after, steps, seconds."""

    model: object
    loss_before: float
    loss_after: float
    epipolar_px_before: float  # median Sampson distance [px] over all correspondences, before / after
    epipolar_px_after: float
    steps: int
    time_s: float


def grid_correspondences(flow: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, n_points: int):
    """(x_i, x_j) (n_points, 2) normalised coordinates (K^-1) of a regular grid of the flow i -> j (H, W, 2), and a
    (n_points,) weight (0 for padding where fewer points land inside image j)."""
    from methods.flow.dense import flow_correspondences

    h, w = flow.shape[:2]
    step = max(1, int(np.sqrt(h * w / max(n_points, 1))))
    uv_i, uv_j = flow_correspondences(flow, step=step)
    if len(uv_i) > n_points:
        keep = np.linspace(0, len(uv_i) - 1, n_points).round().astype(int)
        uv_i, uv_j = uv_i[keep], uv_j[keep]
    weight = np.zeros(n_points)
    weight[: len(uv_i)] = 1.0

    def normalise(uv, K):
        out = np.zeros((n_points, 2))
        out[: len(uv)] = (uv - K[:2, 2]) / np.diag(K)[:2]
        return out

    return normalise(uv_i, K_i), normalise(uv_j, K_j), weight


def polar_rotation(M, iterations: int = 6):
    """The orthonormal polar factor of (B, 3, 3) matrices near a rotation (Newton: X <- (X + X^-T) / 2), the same
    rotation as the SVD projection used at inference, with gradients that stay finite at repeated singular values."""
    import torch

    X = M
    for _ in range(iterations):
        X = 0.5 * (X + torch.linalg.inv(X).transpose(1, 2))
    return X


def sampson_px(R_ij, t_ij, x_i, x_j, focal):
    """Sampson distances [px] (B, M) of correspondences x_i, x_j (B, M, 2) under i_from_j = [R_ij | t_ij] (B, 3, 3),
    (B, 3); focal (B,) converts normalised units to pixels. Scale-free in t."""
    import torch

    R_ji = R_ij.transpose(1, 2)
    t_ji = -(R_ji @ t_ij[:, :, None])[:, :, 0]
    t_ji = t_ji / t_ji.norm(dim=1, keepdim=True).clamp_min(1e-12)
    tx = torch.zeros_like(R_ij)
    tx[:, 0, 1], tx[:, 0, 2], tx[:, 1, 2] = -t_ji[:, 2], t_ji[:, 1], -t_ji[:, 0]
    tx = tx - tx.transpose(1, 2)
    E = tx @ R_ji
    ones = torch.ones_like(x_i[..., :1])
    hi, hj = torch.cat([x_i, ones], -1), torch.cat([x_j, ones], -1)
    Ex = hi @ E.transpose(1, 2)  # (B, M, 3): E x_i
    Etx = hj @ E  # E^T x_j
    num = (hj * Ex).sum(-1)
    den = Ex[..., 0] ** 2 + Ex[..., 1] ** 2 + Etx[..., 0] ** 2 + Etx[..., 1] ** 2
    return num.abs() / den.clamp_min(1e-18).sqrt() * focal[:, None]


def adapt_to_scene(model, flows_work: np.ndarray, K_work: np.ndarray, flows: list[np.ndarray], K_i: np.ndarray,
                   K_j: np.ndarray, cfg: dict | None = None, device: str = "cpu") -> AdaptResult:
    """Fine-tune a copy of `model` on one scene's pairs (see the module docstring).

    flows_work: (E, 2, h, w) float32 network inputs (flow / focal at the working resolution), K_work (E, 3, 3);
    flows: E flows (H, W, 2) [px] at the flow resolution with their cameras K_i, K_j (E, 3, 3) for the
    correspondences. Deterministic for a fixed torch seed on the CPU.
    """
    import time

    import torch

    cfg = {**ADAPT_DEFAULTS, **(cfg or {})}
    t0 = time.perf_counter()
    model = copy.deepcopy(model).to(device).eval()  # eval: batch-norm statistics stay those of training
    xs_i, xs_j, ws = zip(*[grid_correspondences(f, ki, kj, int(cfg["points"])) for f, ki, kj in zip(flows, K_i, K_j)])
    tensor = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32, device=device)  # noqa: E731
    x_i, x_j, w = tensor(np.stack(xs_i)), tensor(np.stack(xs_j)), tensor(np.stack(ws))
    focal = tensor(0.25 * (K_i[:, 0, 0] + K_i[:, 1, 1] + K_j[:, 0, 0] + K_j[:, 1, 1]))
    inp, kw = tensor(flows_work), tensor(K_work)
    with torch.no_grad():
        out0 = model(inp, kw)
        R0 = polar_rotation(out0["R"])
        t0_vec = out0["t"]
        len0 = t0_vec.norm(dim=1).clamp_min(1e-9)
        d0 = t0_vec / len0[:, None]
    s = float(cfg["robust_px"])

    def losses():
        out = model(inp, kw)
        R = polar_rotation(out["R"])
        t = out["t"]
        length = t.norm(dim=1).clamp_min(1e-9)
        d = sampson_px(R, t, x_i, x_j, focal)
        epi = ((torch.log1p((d / s) ** 2) * w).sum(1) / w.sum(1).clamp_min(1)).mean()
        prior = (((R - R0) ** 2).sum((1, 2)) + ((t / length[:, None] - d0) ** 2).sum(1)
                 + (torch.log(length) - torch.log(len0)) ** 2).mean()
        return epi + float(cfg["prior_weight"]) * prior, d

    def median_px(d):
        return float(torch.median(d[w > 0]).detach()) if bool((w > 0).any()) else float("nan")

    opt = torch.optim.Adam(model.parameters(), lr=float(cfg["lr"]))
    with torch.no_grad():
        loss_before, d_before = losses()
    for _ in range(int(cfg["steps"])):
        loss, _ = losses()
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
    with torch.no_grad():
        loss_after, d_after = losses()
    return AdaptResult(model.eval(), float(loss_before), float(loss_after), median_px(d_before), median_px(d_after),
                       int(cfg["steps"]), time.perf_counter() - t0)
