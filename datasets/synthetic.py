"""Synthetic scenes with exact poses: textured boxes and spheres rendered by vectorised ray casting.

Three trajectories (registered as synthetic-forward / -orbit / -walk):
  forward  LLFF-like: views on a small jittered ellipse facing a room's back wall with objects in front
           (depth about 3-12 units, baseline about 7% of the far depth, slight rotations).
  orbit    a ring around a cluster of objects on the floor of a room, looking at the centre, with elevation.
  walk     sideways walk past a facade with relief (pillars, ledges, ornaments), small jitter.
Every scene sits inside a textured room (an inside-out box), so every pixel hits a surface (finite depth).
Textures are non-repeating: multi-octave value noise plus random discs, rings, lines and rectangles, baked
per surface at a texel density about matching the pixel footprint where it is seen closest, with mip levels
sampled trilinearly by each pixel's footprint (so distant and grazing surfaces do not alias). Shading is lambertian
with fixed lights (view independent: brightness constancy holds). Pixels at surface edges get 2 x 2 extra
colour samples (adaptive antialiasing); depth is the z-depth at pixel centres.

Same options -> same arrays (numpy Generator seeded by `seed`). Results are cached on disk by a hash of
(GENERATOR_VERSION, options) under $HARNESS_CACHE/synthetic (default ~/.cache/pose-harness/synthetic).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import cv2
import numpy as np

from datasets.raycast import (Box, Sphere, TextureAtlas, cast_rays, flow_from_depth, image_rect, pixel_grid,
                              rows_times, surface_coordinates)
from harness.core.atomic import atomic_write_npz
from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, look_at, scale_intrinsics, so3_exp
from harness.core.options import coerce_like
from harness.core.scene import Provenance, Scene

# Bump when the rendered output for the same options changes (invalidates caches).
GENERATOR_VERSION = 3

TRAJECTORIES = ("forward", "orbit", "walk")

# Defaults of the loader options; `load` coerces strings to these types.
DEFAULT_OPTIONS = {
    "n_views": 20,
    "width": 504,
    "height": 378,
    "seed": 0,
    "pose_noise": 0.0,
    "fov": 60.0,
    "focal": 0.0,
    "supersample": 2,
    "n_points": 2000,
    "cache": True,
}

_LIGHTS = np.array([[0.45, -0.35, 0.82], [-0.6, 0.5, 0.62]])
_LIGHTS = _LIGHTS / np.linalg.norm(_LIGHTS, axis=1, keepdims=True)
_LIGHT_WEIGHTS = np.array([0.45, 0.2])
_AMBIENT = 0.45
# mip level bias: < 0 keeps some texture detail (SIFT) at the cost of a little aliasing (flow)
_MIP_BIAS = 0.5

# --------------------------------------------------------------------------------------------------
# Textures


def make_texture(rng: np.random.Generator, width: int, height: int) -> np.ndarray:
    """A non-repeating colour texture (height, width, 3) uint8: value noise over octaves plus random shapes.

    Texels are about pixel-sized where the surface is seen closest, so shape sizes are log-uniform in texels
    (1.5 to 24, a few up to 80): features at the scales SIFT and flow look at; every placement is random, so no
    two patches look alike.
    """
    size = max(width, height)
    tex = np.zeros((height, width, 3), np.float32)
    palette = rng.uniform(0.15, 0.85, size=(3, 3)).astype(np.float32)
    # low-frequency mixture of three colours, then luminance noise over octaves
    weights = []
    for _ in range(3):
        g = rng.random((4, 4), dtype=np.float32)
        weights.append(cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC))
    weights = np.maximum(np.stack(weights, -1), 0.0) + 1e-3
    weights /= weights.sum(-1, keepdims=True)
    tex += weights @ palette
    lum = np.zeros((height, width), np.float32)
    cells = 3
    amp = 1.0
    total = 0.0
    while cells < size / 1.5:
        gw = max(2, int(round(cells * width / size)))
        gh = max(2, int(round(cells * height / size)))
        g = rng.random((gh, gw), dtype=np.float32) - 0.5
        lum += amp * cv2.resize(g, (width, height), interpolation=cv2.INTER_CUBIC)
        total += amp
        cells *= 2
        amp *= 0.85
    tex *= (1.0 + 1.2 * lum / max(total, 1e-6))[..., None]
    # random shapes: about one per 250 texels^2
    n_shapes = int(width * height / 250) + 8
    img = np.clip(tex * 255.0, 0, 255).astype(np.uint8)
    kinds = rng.integers(0, 5, n_shapes)
    radii = np.exp(rng.uniform(np.log(1.5), np.log(24.0), n_shapes))
    radii[rng.random(n_shapes) < 0.03] *= 3.0
    centres = rng.uniform([0, 0], [width, height], size=(n_shapes, 2))
    colours = rng.integers(0, 256, size=(n_shapes, 3))
    angles = rng.uniform(0, 2 * np.pi, n_shapes)
    aspect = rng.uniform(0.3, 1.0, n_shapes)
    thick = rng.integers(1, 4, n_shapes)
    for k in range(n_shapes):
        c = (int(centres[k, 0]), int(centres[k, 1]))
        col = tuple(int(x) for x in colours[k])
        r = float(radii[k])
        if kinds[k] == 0:
            cv2.circle(img, c, max(1, int(r)), col, -1, cv2.LINE_AA)
        elif kinds[k] == 1:
            cv2.circle(img, c, max(2, int(r)), col, int(thick[k]), cv2.LINE_AA)
        elif kinds[k] == 2:
            d = (int(r * 2 * np.cos(angles[k])), int(r * 2 * np.sin(angles[k])))
            cv2.line(img, (c[0] - d[0], c[1] - d[1]), (c[0] + d[0], c[1] + d[1]), col, int(thick[k]), cv2.LINE_AA)
        elif kinds[k] == 3:
            cv2.ellipse(img, c, (max(1, int(r)), max(1, int(r * aspect[k]))), float(np.degrees(angles[k])), 0, 360, col, -1, cv2.LINE_AA)
        else:
            box = ((float(c[0]), float(c[1])), (2 * r, 2 * r * float(aspect[k])), float(np.degrees(angles[k])))
            pts = cv2.boxPoints(box).astype(np.int32)
            cv2.fillConvexPoly(img, pts, col, cv2.LINE_AA)
    # a light blur keeps minified texels from aliasing between views
    return cv2.GaussianBlur(img, (0, 0), 0.6)


# --------------------------------------------------------------------------------------------------
# Scene layouts and trajectories


def _rot_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return so3_exp(rng.normal(size=3) * 2.0)


def _look_poses(centres: np.ndarray, targets: np.ndarray, rng: np.random.Generator, roll_deg: float) -> np.ndarray:
    poses = []
    for c, t in zip(centres, targets):
        pose = look_at(c, t, up=(0.0, 0.0, 1.0))
        roll = so3_exp(np.array([0.0, 0.0, np.radians(rng.normal() * roll_deg)]))
        pose[:3, :3] = pose[:3, :3] @ roll
        poses.append(pose)
    return np.array(poses)


def _apply_pose_noise(poses: np.ndarray, rng: np.random.Generator, pose_noise: float, scale: float) -> np.ndarray:
    """Extra trajectory jitter: rotation std `pose_noise` degrees, centre std `pose_noise` % of `scale`."""
    if pose_noise <= 0:
        return poses
    out = poses.copy()
    for k in range(len(out)):
        out[k, :3, :3] = out[k, :3, :3] @ so3_exp(np.radians(pose_noise) * rng.normal(size=3))
        out[k, :3, 3] += rng.normal(size=3) * pose_noise * 0.01 * scale
    return out


def _layout_forward(rng: np.random.Generator, n_views: int):
    room = Box(np.array([0.0, 3.0, 4.0]), np.eye(3), np.array([12.0, 9.0, 4.0]), inside=True)  # back wall y = 12
    prims = [room]
    for _ in range(7):
        y = rng.uniform(3.5, 9.5)
        x = rng.uniform(-0.45, 0.45) * y
        if rng.random() < 0.6:
            half = rng.uniform(0.3, 1.0, 3) * np.array([1.0, 1.0, 1.2])
            z = half[2] if rng.random() < 0.6 else rng.uniform(0.8, 2.2)
            prims.append(Box(np.array([x, y, z]), _rot_z(rng.uniform(-0.8, 0.8)), half))
        else:
            r = rng.uniform(0.3, 0.9)
            z = r if rng.random() < 0.5 else rng.uniform(0.8, 2.2)
            prims.append(Sphere(np.array([x, y, z]), r, _random_rotation(rng)))
    angles = 2 * np.pi * np.arange(n_views) / n_views + rng.uniform(0, 2 * np.pi)
    radii = 1.0 + 0.15 * rng.normal(size=(n_views, 2))
    centres = np.column_stack(
        [0.40 * radii[:, 0] * np.cos(angles), 0.1 * rng.normal(size=n_views), 1.5 + 0.25 * radii[:, 1] * np.sin(angles)]
    )
    targets = np.array([0.0, 9.0, 1.3]) + rng.normal(size=(n_views, 3)) * np.array([0.12, 0.0, 0.08])
    poses = _look_poses(centres, targets, rng, roll_deg=0.7)
    return prims, poses, 12.0


def _layout_orbit(rng: np.random.Generator, n_views: int):
    room = Box(np.array([0.0, 0.0, 7.0]), np.eye(3), np.array([16.0, 16.0, 7.0]), inside=True)
    prims = [room]
    for k in range(7):
        a = 2 * np.pi * k / 7 + rng.uniform(-0.3, 0.3)
        rad = rng.uniform(0.0, 2.0) if k else 0.0
        x, y = rad * np.cos(a), rad * np.sin(a)
        if rng.random() < 0.6:
            half = rng.uniform(0.3, 0.8, 3) * np.array([1.0, 1.0, 1.4])
            prims.append(Box(np.array([x, y, half[2]]), _rot_z(rng.uniform(0, np.pi)), half))
        else:
            r = rng.uniform(0.35, 0.8)
            prims.append(Sphere(np.array([x, y, r + rng.uniform(0.0, 0.8)]), r, _random_rotation(rng)))
    angles = 2 * np.pi * np.arange(n_views) / n_views + rng.uniform(0, 2 * np.pi)
    angles += rng.normal(size=n_views) * 0.02
    radius = 7.0 + 0.2 * rng.normal(size=n_views)
    height = 3.2 + 0.8 * np.sin(2 * angles) + 0.1 * rng.normal(size=n_views)
    centres = np.column_stack([radius * np.cos(angles), radius * np.sin(angles), height])
    targets = np.array([0.0, 0.0, 0.7]) + rng.normal(size=(n_views, 3)) * 0.1
    poses = _look_poses(centres, targets, rng, roll_deg=1.0)
    return prims, poses, 10.0


def _layout_walk(rng: np.random.Generator, n_views: int):
    room = Box(np.array([0.0, -4.0, 7.0]), np.eye(3), np.array([25.0, 10.0, 7.0]), inside=True)  # facade y = 6
    prims = [room]
    # pillars and windows-like slabs protruding from the facade, a ledge, ornaments
    x = -9.0
    while x < 9.0:
        w = rng.uniform(0.2, 0.45)
        depth = rng.uniform(0.15, 0.5)
        prims.append(Box(np.array([x, 6.0 - depth, 3.5]), np.eye(3), np.array([w, depth, 3.5])))
        x += rng.uniform(1.6, 2.6)
    for _ in range(10):
        cx, cz = rng.uniform(-8, 8), rng.uniform(0.6, 4.5)
        half = np.array([rng.uniform(0.3, 0.9), rng.uniform(0.05, 0.35), rng.uniform(0.2, 0.6)])
        prims.append(Box(np.array([cx, 6.0 - half[1], cz]), np.eye(3), half))
    prims.append(Box(np.array([0.0, 5.75, 3.2]), np.eye(3), np.array([10.0, 0.25, 0.12])))
    for _ in range(4):
        r = rng.uniform(0.2, 0.45)
        prims.append(Sphere(np.array([rng.uniform(-7, 7), 6.0 - 0.3 * r, rng.uniform(1.0, 4.0)]), r, _random_rotation(rng)))
    s = np.linspace(-3.0, 3.0, n_views)
    centres = np.column_stack([s + 0.03 * rng.normal(size=n_views), 0.15 * rng.normal(size=n_views), 1.7 + 0.05 * rng.normal(size=n_views)])
    targets = centres + np.array([0.0, 5.0, 0.3]) + rng.normal(size=(n_views, 3)) * np.array([0.2, 0.0, 0.1])
    poses = _look_poses(centres, targets, rng, roll_deg=0.8)
    return prims, poses, 6.0


_LAYOUTS = {"forward": _layout_forward, "orbit": _layout_orbit, "walk": _layout_walk}


def build_textures(rng: np.random.Generator, prims, K: np.ndarray, world_from_cam: np.ndarray, width: int,
                   height: int) -> TextureAtlas:
    """One texture per surface, about one texel per pixel where the surface is seen closest.

    A geometry-only pass at 1/4 resolution finds each surface's smallest z-depth over all views; the texel
    density is focal / z_min (texels per world unit). Surfaces it never sees get a small texture.
    """
    n_surfaces = sum(p.n_surfaces for p in prims)
    z_min = np.full(n_surfaces, np.inf)
    scale = 0.25
    w_lo, h_lo = max(8, int(width * scale)), max(8, int(height * scale))
    for i in range(len(world_from_cam)):
        K_lo = scale_intrinsics(K[i], w_lo / width, h_lo / height)
        _, depth, surface = render_view(prims, None, K_lo, world_from_cam[i], w_lo, h_lo)
        hit = surface >= 0
        np.minimum.at(z_min, surface[hit], depth[hit])
    focal = float(K[0, 0, 0])
    textures = []
    sid = 0
    for prim in prims:
        for eu, ev in prim.surface_extents():
            if np.isfinite(z_min[sid]):
                # texels per world unit; the 0.8 keeps some margin for surfaces nearer than the coarse pass saw
                density = focal / max(0.8 * z_min[sid], 1e-3)
                w = int(np.clip(eu * density, 16, 2048))
                h = int(np.clip(ev * density, 16, 2048))
            else:
                w = h = 16
            textures.append(make_texture(rng, w, h))
            sid += 1
    return TextureAtlas.from_textures(textures)


# --------------------------------------------------------------------------------------------------
# Rendering


def _shade(normals: np.ndarray) -> np.ndarray:
    """View-independent lambertian factor (M,) from unit normals (M, 3)."""
    lam = rows_times(np.maximum(rows_times(normals, _LIGHTS.T), 0.0), _LIGHT_WEIGHTS)
    return _AMBIENT + lam


def _camera_rays(K: np.ndarray, world_from_cam: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """float32 world directions (M, 3) = R K^-1 [u, v, 1] for pixel positions uv (M, 2) (camera z = 1)."""
    M = (world_from_cam[:3, :3] @ np.linalg.inv(K)).astype(np.float32)
    return rows_times(uv.astype(np.float32), M[:, :2].T) + M[:, 2]


def _cull(rects, uv: np.ndarray) -> list[np.ndarray | None]:
    """Per primitive the indices of samples uv (M, 2) inside its projected rectangle (None: all)."""
    out = []
    for r in rects:
        if r is None:
            out.append(None)
            continue
        u0, v0, u1, v1 = r
        out.append(np.nonzero((uv[:, 0] >= u0 - 1) & (uv[:, 0] <= u1 + 1) & (uv[:, 1] >= v0 - 1) & (uv[:, 1] <= v1 + 1))[0])
    return out


def _hits(prims, surface_base, origin, dirs, t, prim_idx, atlas: TextureAtlas | None, focal: float = 1.0):
    """Global surface id (M,) and shaded colour (M, 3) float32 (None without atlas) of cast rays.

    The mip level is log2 of the pixel footprint in texels: z / focal world units across, stretched by
    1 / sqrt(cos) of the incidence angle (a compromise between aliasing and blur at grazing angles).
    """
    surface = np.full(len(dirs), -1, np.int64)
    colour = None if atlas is None else np.zeros((len(dirs), 3), np.float32)
    for k, prim in enumerate(prims):
        idx = np.nonzero(prim_idx == k)[0]
        if len(idx) == 0:
            continue
        pts = origin.astype(np.float32) + t[idx, None] * dirs[idx]
        surf, u, v, normal = surface_coordinates(pts, prim)
        surface[idx] = surface_base[k] + surf
        if atlas is not None:
            d = dirs[idx]
            cos = np.abs((normal * d).sum(axis=1)) / np.sqrt((d * d).sum(axis=1))
            extents = np.asarray(prim.surface_extents(), dtype=np.float64)[surf]
            footprint = atlas.texels_per_unit(surface[idx], extents) * t[idx] / (focal * np.sqrt(np.maximum(cos, 0.02)))
            level = np.log2(np.maximum(footprint, 1e-6)) - _MIP_BIAS
            colour[idx] = atlas.sample(surface[idx], u, v, level) * _shade(normal)[:, None]
    return surface, colour


def render_view(prims, atlas: TextureAtlas | None, K: np.ndarray, world_from_cam: np.ndarray, width: int, height: int,
                supersample: int = 2) -> tuple[np.ndarray | None, np.ndarray, np.ndarray]:
    """Render one view: image (height, width, 3) uint8, z-depth (height, width) float32 at pixel centres, and
    the global surface id per pixel (height, width) int64.

    Antialiasing is adaptive: pixels whose surface differs from a 4-neighbour's get `supersample`^2 extra
    samples averaged with the centre sample (textures are prefiltered, so only edges alias). atlas None:
    geometry only (image None).
    """
    surface_base = np.cumsum([0] + [p.n_surfaces for p in prims])
    origin = world_from_cam[:3, 3]
    rects = [image_rect(K, world_from_cam, p) for p in prims]
    uv = pixel_grid(width, height, 1).reshape(-1, 2)
    dirs = _camera_rays(K, world_from_cam, uv)
    t, prim_idx = cast_rays(origin, dirs, prims, _cull(rects, uv))
    focal = float(np.sqrt(K[0, 0] * K[1, 1]))
    surface, colour = _hits(prims, surface_base, origin, dirs, t, prim_idx, atlas, focal)
    depth = t.reshape(height, width).astype(np.float32)
    surface = surface.reshape(height, width)
    if atlas is None:
        return None, depth, surface
    colour = colour.reshape(height, width, 3)
    ss = max(1, int(supersample))
    if ss > 1:
        edge = np.zeros((height, width), bool)
        dv = surface[1:] != surface[:-1]
        dh = surface[:, 1:] != surface[:, :-1]
        edge[1:] |= dv
        edge[:-1] |= dv
        edge[:, 1:] |= dh
        edge[:, :-1] |= dh
        rows, cols = np.nonzero(edge)
        if len(rows):
            offs = (np.arange(ss) + 0.5) / ss - 0.5
            ou, ov = np.meshgrid(offs, offs)
            sub_uv = (np.stack([cols, rows], -1)[:, None, :] + np.stack([ou.ravel(), ov.ravel()], -1)[None]).reshape(-1, 2)
            sub_dirs = _camera_rays(K, world_from_cam, sub_uv)
            ts, ps = cast_rays(origin, sub_dirs, prims, _cull(rects, sub_uv))
            _, sub_colour = _hits(prims, surface_base, origin, sub_dirs, ts, ps, atlas, focal)
            mean = sub_colour.reshape(len(rows), ss * ss, 3).sum(1)
            colour[rows, cols] = (mean + colour[rows, cols]) / (ss * ss + 1)
    image = np.clip(np.round(colour), 0, 255).astype(np.uint8)
    return image, depth, surface


def _sample_points(rng, depth, K, world_from_cam, n_points: int) -> np.ndarray:
    """Reference points (n_points, 3): pixel centres of random views back-projected with their depth."""
    n, h, w = depth.shape
    views = rng.integers(0, n, n_points)
    us = rng.integers(0, w, n_points)
    vs = rng.integers(0, h, n_points)
    pts = np.zeros((n_points, 3))
    for k in range(n_points):
        i = views[k]
        z = float(depth[i, vs[k], us[k]])
        p_cam = np.linalg.inv(K[i]) @ np.array([us[k], vs[k], 1.0]) * z
        pts[k] = world_from_cam[i, :3, :3] @ p_cam + world_from_cam[i, :3, 3]
    return pts


def scene_geometry(trajectory: str, options: dict):
    """The generator's random state after layout, the primitives, K (N, 3, 3) and world_from_cam (N, 4, 4).

    Deterministic in (trajectory, options); tests use it to cast exact rays against the same geometry.
    """
    rng = np.random.default_rng([options["seed"], TRAJECTORIES.index(trajectory)])
    n, w, h = options["n_views"], options["width"], options["height"]
    focal = options["focal"] if options["focal"] > 0 else 0.5 * w / np.tan(np.radians(options["fov"]) / 2)
    prims, poses, scale = _LAYOUTS[trajectory](rng, n)
    poses = _apply_pose_noise(poses, rng, options["pose_noise"], scale)
    K = np.repeat(intrinsics_matrix(focal, focal, (w - 1) / 2, (h - 1) / 2)[None], n, axis=0)
    return rng, prims, K, poses


def generate(trajectory: str, options: dict, views: list[int] | None = None) -> dict[str, np.ndarray]:
    """Render a scene: images (V, H, W, 3) uint8, depth (V, H, W) float32, K (V, 3, 3), world_from_cam (V, 4, 4)
    and points (n_points, 3) float64. `views`: render only these indices of the trajectory (default all);
    the textures and poses do not depend on it.
    """
    rng, prims, K, poses = scene_geometry(trajectory, options)
    w, h = options["width"], options["height"]
    atlas = build_textures(rng, prims, K, poses, w, h)
    views = list(range(len(poses))) if views is None else [int(v) for v in views]
    K, poses = K[views], poses[views]
    images = np.zeros((len(views), h, w, 3), np.uint8)
    depth = np.zeros((len(views), h, w), np.float32)
    for k in range(len(views)):
        images[k], depth[k], _ = render_view(prims, atlas, K[k], poses[k], w, h, options["supersample"])
    points = _sample_points(rng, depth, K, poses, options["n_points"])
    return {"images": images, "depth": depth, "K": K, "world_from_cam": poses, "points": points}


# --------------------------------------------------------------------------------------------------
# Loader


def cache_dir() -> Path:
    base = os.environ.get("HARNESS_CACHE")
    return (Path(base) if base else Path.home() / ".cache" / "pose-harness") / "synthetic"


def cache_key(trajectory: str, options: dict) -> str:
    payload = json.dumps({"version": GENERATOR_VERSION, "trajectory": trajectory,
                          **{k: v for k, v in options.items() if k != "cache"}}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:20]


def _coerce_options(trajectory: str, given: dict) -> dict:
    if trajectory not in TRAJECTORIES:
        raise HarnessError(f"synthetic: unknown trajectory '{trajectory}'; choose one of {', '.join(TRAJECTORIES)}")
    options = {}
    for key, default in DEFAULT_OPTIONS.items():
        value = coerce_like(f"dataset.{key}", given[key], default)
        if isinstance(default, bool):
            value = bool(value)
        elif isinstance(default, int):
            if isinstance(value, float) and not value.is_integer():
                raise HarnessError(f"synthetic: option {key}={value} must be an integer")
            value = int(value)
        else:
            value = float(value)
            if not np.isfinite(value):
                raise HarnessError(f"synthetic: option {key}={value} must be a finite number")
        options[key] = value
    if options["n_views"] < 2:
        raise HarnessError(f"synthetic: n_views={options['n_views']} must be at least 2")
    if options["width"] < 8 or options["height"] < 8:
        raise HarnessError(f"synthetic: image size {options['width']}x{options['height']} is too small (min 8x8)")
    if options["focal"] <= 0 and not 1.0 <= options["fov"] <= 170.0:
        raise HarnessError(f"synthetic: fov={options['fov']} must be in [1, 170] degrees")
    if options["supersample"] < 1 or options["supersample"] > 4:
        raise HarnessError(f"synthetic: supersample={options['supersample']} must be 1..4")
    if options["n_points"] < 0 or options["pose_noise"] < 0:
        raise HarnessError("synthetic: n_points and pose_noise must be non-negative")
    return options


def load(
    trajectory: str = "forward",
    n_views: int = 20,
    width: int = 504,
    height: int = 378,
    seed: int = 0,
    pose_noise: float = 0.0,
    fov: float = 60.0,
    focal: float = 0.0,
    supersample: int = 2,
    n_points: int = 2000,
    cache: bool = True,
) -> Scene:
    """Generate (or load from cache) a synthetic scene with exact poses, depth and reference points.

    trajectory: forward | orbit | walk. n_views images of width x height. seed: scene layout, textures and
    trajectory jitter. pose_noise: extra random jitter added to the generated trajectory (rotation std
    `pose_noise` degrees, centre std `pose_noise` % of the scene depth); the reference poses ARE the jittered
    poses, so they stay exact. fov: horizontal field of view [deg], unless focal [px] > 0. supersample:
    s x s extra colour samples in pixels at surface edges (1 = no antialiasing). n_points: reference 3D points on visible surfaces.
    cache: reuse / write $HARNESS_CACHE/synthetic/<key>.npz (default ~/.cache/pose-harness/synthetic).
    String values (from `--set`) are coerced to these types.
    """
    options = _coerce_options(trajectory, dict(n_views=n_views, width=width, height=height, seed=seed,
                                               pose_noise=pose_noise, fov=fov, focal=focal, supersample=supersample,
                                               n_points=n_points, cache=cache))
    key = cache_key(trajectory, options)
    path = cache_dir() / f"{key}.npz"
    arrays = None
    if options["cache"] and path.is_file():
        arrays = _read_cache(path, options)
    if arrays is None:
        arrays = generate(trajectory, options)
        if options["cache"]:
            _write_atomic(path, arrays)
    n = options["n_views"]
    return Scene(
        name=f"synthetic-{trajectory}",
        image_names=[f"view_{i:03d}.png" for i in range(n)],
        images=[arrays["images"][i] for i in range(n)],
        K=arrays["K"],
        world_from_cam=arrays["world_from_cam"],
        provenance=Provenance(format="synthetic", path=str(path) if options["cache"] else "", pose_quality="exact",
                              notes=f"generator v{GENERATOR_VERSION}, trajectory {trajectory}",
                              params={"trajectory": trajectory, **options}),
        depth=arrays["depth"],
        points=arrays["points"],
    )


def _read_cache(path: Path, options: dict) -> dict | None:
    """The cached arrays, or None (regenerate) when the file is unreadable, of the wrong shapes or not finite.

    Depth may hold inf (a ray that hit nothing) but never nan; every other float array must be finite.
    """
    n, h, w = options["n_views"], options["height"], options["width"]
    shapes = {"images": (n, h, w, 3), "depth": (n, h, w), "K": (n, 3, 3), "world_from_cam": (n, 4, 4)}
    try:
        with np.load(path) as f:
            arrays = {k: f[k] for k in ("images", "depth", "K", "world_from_cam", "points")}
    except Exception:  # numpy raises ValueError/OSError/EOFError/BadZipFile depending on the damage
        return None
    if any(arrays[k].shape != shape for k, shape in shapes.items()) or arrays["images"].dtype != np.uint8:
        return None
    if np.isnan(arrays["depth"]).any() or not all(np.isfinite(arrays[k]).all() for k in ("K", "world_from_cam", "points")):
        return None
    return arrays


def _write_atomic(path: Path, arrays: dict) -> None:
    try:
        atomic_write_npz(path, **arrays)
    except OSError:
        pass  # an unwritable cache only costs a re-render next time


def gt_flow(scene: Scene, i: int, j: int, rel_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth optical flow from view i to view j: flow (H, W, 2) float32 [px], valid (H, W) bool.

    See `datasets.raycast.flow_from_depth`; needs a scene with depth and reference poses.
    """
    if scene.depth is None or scene.world_from_cam is None:
        raise HarnessError(f"{scene.name}: ground-truth flow needs depth and reference poses")
    return flow_from_depth(scene.depth[i], scene.K[i], scene.world_from_cam[i], scene.K[j], scene.world_from_cam[j],
                           scene.depth[j], rel_tol)
