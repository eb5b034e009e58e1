"""Camera rays and samples along them, pure torch (no I/O).

Convention: poses are `world_from_cam` (..., 4, 4) with OpenCV camera axes (x right, y down, z forward);
K (3, 3) in pixels with the pixel-centre convention of harness.core.geometry (pixel (0, 0) is centred at
uv = (0, 0)). Ray directions are returned *unnormalised* with unit depth along the camera's z axis, so a
sample at parameter t lies at depth t in its camera: `point = origin + t * direction`.
"""

from __future__ import annotations

import torch


def pixel_grid(height: int, width: int, device=None) -> torch.Tensor:
    """Pixel centres (H*W, 2) as (u, v) = (column, row), row-major, float32."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=torch.float32, device=device),
        torch.arange(width, dtype=torch.float32, device=device),
        indexing="ij",
    )
    return torch.stack([u.reshape(-1), v.reshape(-1)], -1)


def camera_directions(uv: torch.Tensor, K: torch.Tensor) -> torch.Tensor:
    """Camera-frame directions (R, 3) with z = 1 for pixels uv (R, 2) and intrinsics K (3, 3) or (R, 3, 3).

    d = K^-1 [u, v, 1]^T, written out for a pinhole with skew so that gradients reach fx, fy, cx, cy.
    """
    if K.dim() == 2:
        K = K.expand(uv.shape[0], 3, 3)
    fx, fy, cx, cy, skew = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2], K[:, 0, 1]
    y = (uv[:, 1] - cy) / fy
    x = (uv[:, 0] - cx - skew * y) / fx
    return torch.stack([x, y, torch.ones_like(x)], -1)


def rays_world(dirs_cam: torch.Tensor, world_from_cam: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Rays in world coordinates from camera-frame directions (R, 3) and poses (R, 4, 4) or (4, 4).

    Returns origins (R, 3) (the camera centres) and directions (R, 3) = R_wc @ d (still unit camera depth).
    """
    if world_from_cam.dim() == 2:
        world_from_cam = world_from_cam.expand(dirs_cam.shape[0], 4, 4)
    dirs = torch.einsum("rij,rj->ri", world_from_cam[:, :3, :3], dirs_cam)
    return world_from_cam[:, :3, 3], dirs


def intersect_box(origins: torch.Tensor, dirs: torch.Tensor, bound: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Entry and exit parameters of rays (R, 3) with the axis-aligned cube [-bound, bound]^3.

    Returns t_near (R,), t_far (R,) (t_near >= 0) and hit (R,) bool.
    """
    safe = torch.where(dirs.abs() < 1e-9, torch.full_like(dirs, 1e-9), dirs)
    t0 = (-bound - origins) / safe
    t1 = (bound - origins) / safe
    t_near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    t_far = torch.maximum(t0, t1).amin(-1)
    hit = t_far > t_near
    return t_near, torch.where(hit, t_far, t_near + 1e-3), hit


def stratified_s(n_rays: int, n_samples: int, perturb: bool, generator: torch.Generator | None = None,
                 device=None) -> torch.Tensor:
    """Positions (R, S) in [0, 1] along the rays' sampling interval: one per equal bin, jittered inside it if
    `perturb`, else the bins' midpoints."""
    offsets = torch.rand(n_rays, n_samples, generator=generator, device=device) if perturb else \
        torch.full((n_rays, n_samples), 0.5, device=device)
    return (torch.arange(n_samples, device=device, dtype=torch.float32)[None] + offsets) / n_samples


def t_from_s(t_near: torch.Tensor, t_far: torch.Tensor, s: torch.Tensor, inverse_depth: bool = False) -> torch.Tensor:
    """Ray parameters (R, S) of positions s (R, S) in [0, 1] between t_near and t_far (R,): linear in t, or
    (inverse_depth) linear in 1/t (disparity, for forward-facing scenes; needs t_near > 0)."""
    if inverse_depth:
        return 1.0 / (1.0 / t_near[:, None] * (1 - s) + 1.0 / t_far[:, None] * s)
    return t_near[:, None] + (t_far - t_near)[:, None] * s


def importance_s(weights: torch.Tensor, n_samples: int, perturb: bool,
                 generator: torch.Generator | None = None, uniform_mix: float = 0.01) -> torch.Tensor:
    """NeRF's hierarchical sampling in s: positions (R, n) in [0, 1] drawn from the piecewise-constant density
    whose S equal bins of [0, 1] carry `weights` (R, S) (the rendering weights of samples at those bins).

    A share `uniform_mix` of the mass is spread evenly, so empty rays (all weights ~0) still sample the whole
    interval and a surface the coarse pass missed can be found. Inverse-CDF sampling with stratified u
    (jittered if `perturb`, else midpoints), so the n draws also cover the distribution evenly.
    """
    R, S = weights.shape
    w = weights.clamp_min(0.0)
    # the sample s_i is the first to see a surface that lies anywhere in (s_i-1, s_i]: widen each bin's weight to
    # its neighbours (mip-NeRF 360's max "blur" of the proposal weights), or the draws land behind the surface
    pad = torch.nn.functional.pad(w, (1, 1))
    w = torch.maximum(torch.maximum(pad[:, :-2], pad[:, 1:-1]), pad[:, 2:])
    total = w.sum(-1, keepdim=True)
    # a ray with no weight at all samples uniformly (not 1 - uniform_mix of its mass lost)
    pdf = torch.where(total > 1e-12, w / total.clamp_min(1e-12), torch.full_like(w, 1.0 / S))
    pdf = (1.0 - uniform_mix) * pdf + uniform_mix / S
    cdf = torch.cat([torch.zeros_like(pdf[:, :1]), torch.cumsum(pdf, -1)], -1)  # (R, S + 1), cdf[:, -1] = 1
    u = stratified_s(R, n_samples, perturb, generator, weights.device).contiguous()
    bin_ = torch.searchsorted(cdf, u, right=True).clamp(1, S) - 1  # cdf[bin] <= u < cdf[bin + 1]
    lo = cdf.gather(1, bin_)
    mass = pdf.gather(1, bin_)
    return ((bin_.to(u.dtype) + ((u - lo) / mass.clamp_min(1e-12)).clamp(0.0, 1.0)) / S).detach()


def ndc_from_points(points_ref: torch.Tensor, focal: float, width: int, height: int, near: float) -> torch.Tensor:
    """Normalised device coordinates (..., 3) of points (..., 3) given in a reference camera's OpenCV frame.

    Maps the reference frustum (depth near..inf) to [-1, 1]^3 like NeRF's LLFF NDC (x/z, y/z scaled by the
    focal over the half image size; depth -> 1 - 2 near / z), so a bounded field covers a forward-facing scene.
    """
    z = points_ref[..., 2].clamp_min(1e-3)
    x = points_ref[..., 0] / z * (2.0 * focal / width)
    y = points_ref[..., 1] / z * (2.0 * focal / height)
    d = 1.0 - 2.0 * near / z
    return torch.stack([x, y, d], -1)

