"""Vectorised ray casting of analytic primitives and depth-based optical flow, pure numpy (no I/O).

Conventions: poses are `world_from_cam` (4, 4) float64 with OpenCV camera axes (x right, y down, z forward);
K (3, 3) in pixels with pixel (0, 0) centred at (0, 0). Rays are `origin + t * dirs` with `dirs` NOT normalised:
camera rays are built as R @ K^-1 [u, v, 1], so their camera-frame z component is 1 and the hit parameter `t`
is the z-depth along the optical axis directly.

Primitives: oriented boxes (seen from outside, or from inside for an enclosing room, which makes every
background closed) and spheres. Each primitive owns one or more textured surfaces (a box has six, a sphere
one); a surface's texture is a (h, w, 3) uint8 image packed into a flat atlas and sampled bilinearly by the
surface coordinates (u, v) in [0, 1]^2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.core.geometry import invert_pose

_T_MIN = 1e-6  # ignore hits at the ray origin (z-depth units)


def rows_times(a: np.ndarray, m: np.ndarray) -> np.ndarray:
    """a @ m for many rows a (N, k) and a small matrix m (k, n) or vector m (k,), as a sum of k broadcasts.

    numpy's matmul is several times slower than this for such thin shapes (measured 6x for (190k, 3) @ (3, 3)).
    """
    m = np.asarray(m, dtype=a.dtype)
    out = a[:, 0:1] * m[0] if m.ndim == 2 else a[:, 0] * m[0]
    for k in range(1, a.shape[1]):
        out = out + (a[:, k : k + 1] * m[k] if m.ndim == 2 else a[:, k] * m[k])
    return out


@dataclass(frozen=True)
class Box:
    """Oriented box: points x with |R^T (x - centre)|_k <= half_k. `inside`: seen from inside (a room).

    centre: (3,), rotation: (3, 3) world_from_box, half: (3,) half extents.
    Surfaces: face f = 2 * axis + (1 if on the + side else 0); on face of axis a the texture u runs along
    axis (a + 1) % 3 and v along axis (a + 2) % 3 of the box frame.
    """

    centre: np.ndarray
    rotation: np.ndarray
    half: np.ndarray
    inside: bool = False

    n_surfaces = 6

    def bounding_radius(self) -> float:
        return float(np.linalg.norm(self.half))

    def surface_extents(self) -> list[tuple[float, float]]:
        """(size along u, size along v) of each face, in world units."""
        h = np.asarray(self.half)
        return [(2 * h[(a + 1) % 3], 2 * h[(a + 2) % 3]) for a in range(3) for _ in (0, 1)]

    def surface_centres(self) -> np.ndarray:
        """(6, 3) world centres of the faces."""
        out = []
        for a in range(3):
            for s in (-1.0, 1.0):
                local = np.zeros(3)
                local[a] = s * self.half[a]
                out.append(self.centre + self.rotation @ local)
        return np.array(out)


@dataclass(frozen=True)
class Sphere:
    """Sphere with a rotation that orients its longitude/latitude texture. centre (3,), rotation (3, 3)."""

    centre: np.ndarray
    radius: float
    rotation: np.ndarray

    n_surfaces = 1

    def bounding_radius(self) -> float:
        return float(self.radius)

    def surface_extents(self) -> list[tuple[float, float]]:
        return [(2 * np.pi * self.radius, np.pi * self.radius)]

    def surface_centres(self) -> np.ndarray:
        return np.asarray(self.centre, dtype=np.float64)[None]


Primitive = Box | Sphere


def intersect_box(origin: np.ndarray, dirs: np.ndarray, box: Box) -> np.ndarray:
    """Ray parameters t (M,) of the first hit with `box` (inf where none). origin (3,), dirs (M, 3).

    Slab method in the box frame; from inside (`box.inside`) the exit point is the hit. Computes in the
    dtype of `dirs` (float32 is plenty for rendering: relative error ~1e-7).
    """
    dt = dirs.dtype
    o = (box.rotation.T @ (np.asarray(origin, dtype=np.float64) - box.centre)).astype(dt)
    half = np.asarray(box.half, dtype=dt)
    d = dirs if np.array_equal(box.rotation, np.eye(3)) else rows_times(dirs, box.rotation)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d  # a zero component gives +-inf, which the slab logic below handles
        if box.inside:
            # from inside only the exit matters: per axis the plane the ray moves towards
            t = np.where(d > 0, (half - o) * inv, np.where(d < 0, (-half - o) * inv, np.inf)).min(axis=1)
            return np.where(np.isfinite(t) & (t > _T_MIN), t, np.inf)
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
        t_near = np.fmin(t1, t2).max(axis=1)
        t_far = np.fmax(t1, t2).min(axis=1)
        return np.where((t_far >= t_near) & (t_near > _T_MIN), t_near, np.inf)


def intersect_sphere(origin: np.ndarray, dirs: np.ndarray, sphere: Sphere) -> np.ndarray:
    """Ray parameters t (M,) of the first hit with `sphere` from outside (inf where none)."""
    dt = dirs.dtype
    oc = (np.asarray(origin, dtype=np.float64) - sphere.centre).astype(dt)
    a = (dirs * dirs).sum(axis=1)
    b = rows_times(dirs, oc)
    c = dt.type(oc.astype(np.float64) @ oc.astype(np.float64) - sphere.radius**2)
    disc = b * b - a * c
    hit = disc >= 0.0
    t = (-b - np.sqrt(np.where(hit, disc, 0.0))) / a
    return np.where(hit & (t > _T_MIN), t, np.inf)


def cast_rays(
    origin: np.ndarray,
    dirs: np.ndarray,
    primitives: list[Primitive],
    candidates: list[np.ndarray | None] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hits of rays `origin + t dirs` with the primitives.

    origin: (3,) shared ray origin (a camera centre), dirs: (M, 3) (float32 or float64).
    candidates: optional per primitive the indices of the rays that can hit it (a cull computed by the
    caller, e.g. from the primitive's projected bounding box); None = all rays.
    Returns t (M,) in the dtype of dirs (inf where nothing is hit) and the primitive index (M,) int32 (-1).
    """
    origin = np.asarray(origin, dtype=np.float64)
    m = len(dirs)
    best_t = np.full(m, np.inf, dtype=dirs.dtype)
    best_p = np.full(m, -1, dtype=np.int32)
    for k, prim in enumerate(primitives):
        idx = None if candidates is None else candidates[k]
        sub = dirs if idx is None else dirs[idx]
        if len(sub) == 0:
            continue
        t = intersect_box(origin, sub, prim) if isinstance(prim, Box) else intersect_sphere(origin, sub, prim)
        if idx is None:
            closer = t < best_t
            best_t[closer] = t[closer]
            best_p[closer] = k
        else:
            closer = t < best_t[idx]
            best_t[idx[closer]] = t[closer]
            best_p[idx[closer]] = k
    return best_t, best_p


def image_rect(K: np.ndarray, world_from_cam: np.ndarray, prim: Primitive) -> tuple[float, float, float, float] | None:
    """Pixel rectangle (u0, v0, u1, v1) that contains the projection of `prim`, or None if it may cover
    the whole image (some of it lies behind the camera) -- a conservative cull for `cast_rays`.

    Uses the 8 corners of the box (of the sphere's bounding cube): a convex body in front of the camera
    projects inside the hull of its corners.
    """
    if isinstance(prim, Box):
        if prim.inside:
            return None
        R, c, h = prim.rotation, prim.centre, prim.half
    else:
        R, c, h = np.eye(3), prim.centre, np.full(3, prim.radius)
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64)
    corners = c + (signs * h) @ R.T
    cam_from_world = invert_pose(world_from_cam)
    p = corners @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    if np.any(p[:, 2] <= 1e-6):
        return None
    uv = (p @ np.asarray(K).T)[:, :2] / p[:, 2:3]
    return float(uv[:, 0].min()), float(uv[:, 1].min()), float(uv[:, 0].max()), float(uv[:, 1].max())


def surface_coordinates(points: np.ndarray, prim: Primitive) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Surface index (M,) int, texture coordinates u, v (M,) in [0, 1], and unit normals (M, 3) of points on `prim`.

    points: (M, 3) world points on the primitive's surface. Box normals point out of the box, or into the
    room for `inside` boxes (towards the viewer in both cases).
    """
    dt = points.dtype
    if isinstance(prim, Box):
        local = rows_times(points - prim.centre.astype(dt), prim.rotation)
        half = prim.half.astype(dt)
        ratio = np.abs(local) / half
        axis = np.argmax(ratio, axis=1)
        rows = np.arange(len(points))
        positive = local[rows, axis] > 0
        face = 2 * axis + positive
        b = (axis + 1) % 3
        c = (axis + 2) % 3
        u = np.clip((local[rows, b] + half[b]) / (2 * half[b]), 0.0, 1.0)
        v = np.clip((local[rows, c] + half[c]) / (2 * half[c]), 0.0, 1.0)
        n_local = np.zeros_like(local)
        n_local[rows, axis] = np.where(positive, 1.0, -1.0) * (-1.0 if prim.inside else 1.0)
        return face, u, v, rows_times(n_local, prim.rotation.T)
    normal = (points - prim.centre.astype(dt)) / dt.type(prim.radius)
    local = rows_times(normal, prim.rotation)
    u = (np.arctan2(local[:, 1], local[:, 0]) / (2 * np.pi)) % 1.0
    v = np.arccos(np.clip(local[:, 2], -1.0, 1.0)) / np.pi
    return np.zeros(len(points), dtype=np.int64), u, v, normal


@dataclass
class TextureAtlas:
    """Surface textures with mip levels packed in one flat array, so all samples gather in one vectorised step.

    texels: (T, 3) uint8; offset / width / height: (S * n_levels,) int64, entry s * n_levels + l is level l of
    surface s (row-major at offset; level l is level 0 downsampled by 2^l, at least 4 texels a side).
    """

    texels: np.ndarray
    offset: np.ndarray
    width: np.ndarray
    height: np.ndarray
    n_levels: int = 1

    @classmethod
    def from_textures(cls, textures: list[np.ndarray], n_levels: int = 4) -> "TextureAtlas":
        import cv2  # only for the pyramid (Gaussian 5-tap then decimation)

        levels = []
        for tex in textures:
            level = tex
            for _ in range(n_levels):
                levels.append(level)
                if min(level.shape[:2]) >= 8:
                    level = cv2.pyrDown(level)
        heights = np.array([t.shape[0] for t in levels], dtype=np.int64)
        widths = np.array([t.shape[1] for t in levels], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(heights * widths)[:-1]]).astype(np.int64)
        texels = np.concatenate([t.reshape(-1, 3) for t in levels])
        return cls(texels, offsets, widths, heights, n_levels)

    def texels_per_unit(self, surface: np.ndarray, extents: np.ndarray) -> np.ndarray:
        """Level-0 texel density (texels per world unit) of surfaces (M,) with world extents (M, 2) (u, v)."""
        k = surface * self.n_levels
        return 0.5 * (self.width[k] / extents[:, 0] + self.height[k] / extents[:, 1])

    def _bilinear(self, index: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        w = self.width[index]
        h = self.height[index]
        # texel centres at (i + 0.5) / w, clamped at the borders
        x = np.clip(u * w - 0.5, 0.0, w - 1)
        y = np.clip(v * h - 0.5, 0.0, h - 1)
        x0 = np.floor(x).astype(np.int64)
        y0 = np.floor(y).astype(np.int64)
        x1 = np.minimum(x0 + 1, w - 1)
        y1 = np.minimum(y0 + 1, h - 1)
        fx = (x - x0).astype(np.float32)[:, None]
        fy = (y - y0).astype(np.float32)[:, None]
        base = self.offset[index]
        tex = self.texels
        c00 = tex[base + y0 * w + x0].astype(np.float32)
        c01 = tex[base + y0 * w + x1].astype(np.float32)
        c10 = tex[base + y1 * w + x0].astype(np.float32)
        c11 = tex[base + y1 * w + x1].astype(np.float32)
        top = c00 + (c01 - c00) * fx
        bottom = c10 + (c11 - c10) * fx
        return top + (bottom - top) * fy

    def sample(self, surface: np.ndarray, u: np.ndarray, v: np.ndarray, level: np.ndarray | None = None) -> np.ndarray:
        """Colours (M, 3) float32 in [0, 255] at (u, v) in [0, 1]^2 of surfaces (M,).

        level: (M,) mip level (log2 of the pixel footprint in level-0 texels); trilinear between levels.
        None: bilinear on level 0.
        """
        if level is None or self.n_levels == 1:
            return self._bilinear(surface * self.n_levels, u, v)
        level = np.clip(level, 0.0, self.n_levels - 1)
        l0 = np.floor(level).astype(np.int64)
        l1 = np.minimum(l0 + 1, self.n_levels - 1)
        f = (level - l0).astype(np.float32)[:, None]
        base = surface * self.n_levels
        c0 = self._bilinear(base + l0, u, v)
        blend = f[:, 0] > 0
        if np.any(blend):
            c0[blend] += (self._bilinear(base[blend] + l1[blend], u[blend], v[blend]) - c0[blend]) * f[blend]
        return c0


def pixel_rays(K: np.ndarray, world_from_cam: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixels uv (M, 2): origin (3,) and dirs (M, 3) = R K^-1 [u, v, 1] (camera z = 1)."""
    rays_cam = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K).T
    return world_from_cam[:3, 3].copy(), rays_cam @ world_from_cam[:3, :3].T


def pixel_grid(width: int, height: int, samples: int = 1) -> np.ndarray:
    """Sample positions (height * samples, width * samples, 2) as (u, v) pixel coordinates.

    samples = s places an s x s grid inside each pixel (offsets (k + 0.5) / s - 0.5); s = 1 is pixel centres.
    Row r * s + a, column c * s + b is sample (a, b) of pixel (r, c), so a reshape + mean downsamples.
    """
    offs = (np.arange(samples) + 0.5) / samples - 0.5
    u = (np.arange(width)[:, None] + offs[None, :]).reshape(-1)
    v = (np.arange(height)[:, None] + offs[None, :]).reshape(-1)
    uu, vv = np.meshgrid(u, v)
    return np.stack([uu, vv], -1)


def bilinear_sample(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear samples of image (H, W) or (H, W, C) at uv (M, 2); NaN outside the image area
    [-0.5, W-0.5] x [-0.5, H-0.5] (the outer half-pixel border samples clamp to the edge pixels).

    Neighbours that are inf or NaN propagate (depth maps: a sample next to a miss is not trusted).
    """
    h, w = image.shape[:2]
    x, y = uv[:, 0], uv[:, 1]
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    xc = np.clip(x, 0, w - 1)
    yc = np.clip(y, 0, h - 1)
    x0 = np.minimum(np.floor(xc).astype(np.int64), w - 2) if w > 1 else np.zeros(len(x), np.int64)
    y0 = np.minimum(np.floor(yc).astype(np.int64), h - 2) if h > 1 else np.zeros(len(y), np.int64)
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx = xc - x0
    fy = yc - y0
    img = image.astype(np.float64)
    if img.ndim == 3:
        fx = fx[:, None]
        fy = fy[:, None]
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bottom = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    out = top * (1 - fy) + bottom * fy
    out[~inside] = np.nan
    return out


def flow_from_depth(
    depth_i: np.ndarray,
    K_i: np.ndarray,
    world_from_cam_i: np.ndarray,
    K_j: np.ndarray,
    world_from_cam_j: np.ndarray,
    depth_j: np.ndarray,
    rel_tol: float = 0.01,
) -> tuple[np.ndarray, np.ndarray]:
    """Optical flow from view i to view j given i's z-depth and both cameras.

    depth_i: (H_i, W_i) z-depth of view i (inf where no hit); depth_j: (H_j, W_j) z-depth of view j.
    Pixel centres (u, v) of view i are back-projected with their depth, moved into camera j and projected:
    flow[v, u] = uv_j - (u, v), in pixels, (H_i, W_i, 2) float32.
    valid (H_i, W_i) bool: finite depth, in front of camera j, inside image j, and not occluded there: the
    point's z in camera j agrees with depth_j bilinearly interpolated at the target to `rel_tol` (relative).
    Invalid pixels hold the geometric flow where it is finite, else 0.
    """
    h, w = depth_i.shape
    uv = pixel_grid(w, h).reshape(-1, 2)
    z = depth_i.reshape(-1).astype(np.float64)
    finite = np.isfinite(z) & (z > 0)
    z_safe = np.where(finite, z, 1.0)
    p_cam_i = (np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(K_i).T) * z_safe[:, None]
    j_from_i = invert_pose(world_from_cam_j) @ world_from_cam_i
    p_cam_j = p_cam_i @ j_from_i[:3, :3].T + j_from_i[:3, 3]
    z_j = p_cam_j[:, 2]
    in_front = z_j > 1e-9
    proj = p_cam_j @ np.asarray(K_j, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv_j = proj[:, :2] / np.where(in_front, z_j, 1.0)[:, None]
    d_j = bilinear_sample(depth_j, uv_j)
    with np.errstate(invalid="ignore"):
        visible = np.isfinite(d_j) & (np.abs(d_j - z_j) <= rel_tol * np.abs(z_j))
    valid = finite & in_front & visible
    flow = uv_j - uv
    flow[~(finite & in_front)] = 0.0
    return flow.reshape(h, w, 2).astype(np.float32), valid.reshape(h, w)
