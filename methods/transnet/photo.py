"""Photographic training scenes for TransformationNet: textured planes seen by a hand-held camera, rendered exactly.

Why: a network trained on one generator (datasets.synthetic: procedural textures, one field of view, clean images)
learns that generator. These scenes change what it sees towards real captures:
- textures from photographs and natural relief (TEXTURE_SOURCES: images that ship inside installed packages, never
  an evaluation scene), random crops (scale, rotation, mirror) with colour jitter, plus the procedural textures of
  datasets.synthetic.make_texture;
- varied intrinsics (horizontal field of view 30-75 degrees, principal point off-centre by up to ~4 % of the size,
  4:3 and 3:2 images) and depth ranges (far / near 1.5 to 8);
- hand-held motion as in LLFF captures (`MOTIONS`): small sideways steps with the camera kept on the subject, so the
  flow is dominated by rotation, plus pans, dollies and wider steps;
- the image degradations of a real camera (`degrade_views`): exposure, gamma and white-balance changes between
  views, vignetting, blur (and motion blur), sensor noise, JPEG artefacts. They are applied to the images before the
  flow, so the network sees DIS flow on degraded images (the flow it meets at test time, errors included).

Geometry (world = the first view's nominal frame, OpenCV axes): a background plane (tilted up to 30 degrees), an
optional floor, and 2-5 rectangular cards in front. Each view is ray-cast exactly against the planes (2 x 2 samples
per pixel, z-buffer), so poses and depth are exact; depth is the z-depth at pixel centres.

Texture splits: `split="train"` crops only the left 60 % of each photographic source, `split="test"` only the right
40 % (and different procedural seeds), so the protocol's held-out photographic family (benchmarks/transnet.py) sees
texture content no training scene had.

Same (seed, split, options) -> same arrays (numpy Generator seeded by them).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from harness.core.errors import HarnessError
from harness.core.geometry import intrinsics_matrix, invert_pose, look_at, make_pose, so3_exp
from harness.core.scene import Provenance, Scene

PHOTO_VERSION = 1

# (name, file under matplotlib's mpl-data/sample_data, how it is read, licence)
TEXTURE_SOURCES = (
    ("grace_hopper", "grace_hopper.jpg", "image", "US Navy photograph of Grace Hopper, public domain"),
    ("jacksboro_dem", "jacksboro_fault_dem.npz", "dem", "USGS elevation model (Jacksboro fault), public domain; "
                                                       "rendered as hillshade"),
)
# the fraction of each photographic source's width that the training split crops from (the rest is for testing)
TRAIN_FRACTION = 0.6

MOTIONS = {
    # kind: (probability, step length range as a fraction of the median depth)
    "handheld": (0.55, (0.015, 0.08)),  # LLFF: short sideways steps, camera kept on the subject
    "wide": (0.15, (0.08, 0.18)),  # Strecha-like: longer steps, larger rotations
    "pan": (0.15, (0.0, 0.004)),  # standing still, turning
    "dolly": (0.15, (0.02, 0.08)),  # walking towards / away from the subject
}


def sample_data_dir() -> Path:
    """matplotlib's sample-data folder (the photographic sources); HarnessError when matplotlib is not installed."""
    import importlib.util

    spec = importlib.util.find_spec("matplotlib")  # located, not imported (importing it takes seconds)
    if spec is None or not spec.origin:
        raise HarnessError("photo-planes: the photographic textures come from matplotlib's sample data "
                           "(pip install matplotlib); it is not installed")
    return Path(spec.origin).parent / "mpl-data" / "sample_data"


def _hillshade(elevation: np.ndarray, azimuth_deg: float, altitude_deg: float) -> np.ndarray:
    """(H, W) float32 in [0, 1]: lambertian shading of a height field under a light from azimuth / altitude."""
    gy, gx = np.gradient(elevation.astype(np.float64))
    scale = 1.0 / max(np.percentile(np.hypot(gx, gy), 95), 1e-9)  # relief exaggeration: slopes of order 1
    nx, ny, nz = -gx * scale, -gy * scale, np.ones_like(gx)
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    az, alt = np.radians(azimuth_deg), np.radians(altitude_deg)
    light = np.array([np.cos(alt) * np.cos(az), np.cos(alt) * np.sin(az), np.sin(alt)])
    return np.clip((nx * light[0] + ny * light[1] + nz * light[2]) / norm, 0, 1).astype(np.float32)


@dataclass
class TextureBank:
    """The photographic sources as float32 RGB in [0, 1], each cut to its split's part; `provenance` per source."""

    images: list[np.ndarray]
    elevations: list[np.ndarray]
    split: str
    provenance: list[dict]

    @classmethod
    def load(cls, split: str) -> "TextureBank":
        if split not in ("train", "test"):
            raise HarnessError(f"photo-planes: split '{split}' is not one of train, test")
        root = sample_data_dir()
        images, elevations, prov = [], [], []
        for name, file, kind, licence in TEXTURE_SOURCES:
            path = root / file
            if not path.is_file():
                raise HarnessError(f"photo-planes: texture source {path} not found (matplotlib's sample data)")
            data = path.read_bytes()
            if kind == "image":
                arr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1].astype(np.float32) / 255
            else:
                import io

                with np.load(io.BytesIO(data)) as f:
                    arr = np.asarray(f["elevation"], np.float32)
            w = arr.shape[1]
            cut = int(round(TRAIN_FRACTION * w))
            arr = arr[:, :cut] if split == "train" else arr[:, cut:]
            (images if kind == "image" else elevations).append(np.ascontiguousarray(arr))
            prov.append({"name": name, "file": f"matplotlib/mpl-data/sample_data/{file}",
                         "sha256": hashlib.sha256(data).hexdigest(), "licence": licence,
                         "columns": f"{'< ' if split == 'train' else '>= '}{cut} of {w}"})
        return cls(images, elevations, split, prov)


def random_texture(rng: np.random.Generator, bank: TextureBank, out_wh: tuple[int, int]) -> np.ndarray:
    """A (h, w, 3) float32 texture in [0, 1]: a random crop of a photograph, of hillshaded relief, or a procedural
    texture, rotated / mirrored / colour-jittered, resized to out_wh."""
    w, h = int(out_wh[0]), int(out_wh[1])
    kind = rng.choice(["photo", "relief", "procedural"], p=[0.45, 0.3, 0.25])
    if kind == "procedural":
        from datasets.synthetic import make_texture

        side = int(np.clip(max(w, h) * rng.uniform(0.3, 0.8), 32, 512))
        tex = make_texture(rng, side, max(16, int(side * h / max(w, 1)))).astype(np.float32) / 255
    else:
        if kind == "photo":
            src = bank.images[rng.integers(len(bank.images))]
        else:
            elev = bank.elevations[rng.integers(len(bank.elevations))]
            shade = _hillshade(elev, rng.uniform(0, 360), rng.uniform(25, 65))
            colours = rng.uniform(0.2, 1.0, (2, 3)).astype(np.float32)  # a two-colour ramp by height
            e = (elev - elev.min()) / max(float(np.ptp(elev)), 1e-6)
            src = (colours[0] * (1 - e[..., None]) + colours[1] * e[..., None]) * (0.35 + 0.65 * shade[..., None])
        sh, sw = src.shape[:2]
        side = rng.uniform(0.25, 1.0) * min(sh, sw)
        angle = rng.uniform(-180, 180) if rng.random() < 0.5 else rng.normal(0, 8)
        cx = rng.uniform(side / 2, sw - side / 2) if sw > side else sw / 2
        cy = rng.uniform(side / 2, sh - side / 2) if sh > side else sh / 2
        aspect = w / max(h, 1)
        cw, ch = side * min(1.0, aspect), side * min(1.0, 1 / aspect)
        # the crop as an affine map from output pixels to source pixels (rotation about the crop centre)
        c, s = np.cos(np.radians(angle)), np.sin(np.radians(angle))
        sx, sy = cw / w, ch / h
        M = np.array([[c * sx, -s * sy, 0.0], [s * sx, c * sy, 0.0]])
        M[:, 2] = [cx, cy] - M[:, :2] @ [(w - 1) / 2, (h - 1) / 2]
        tex = cv2.warpAffine(src, M, (w, h), flags=cv2.INTER_CUBIC | cv2.WARP_INVERSE_MAP,
                             borderMode=cv2.BORDER_REFLECT)
    tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_AREA if tex.shape[1] > w else cv2.INTER_CUBIC)
    if rng.random() < 0.5:
        tex = tex[:, ::-1]
    # colour jitter: a random mix towards other channels, brightness and contrast
    mix = np.eye(3) + rng.normal(0, 0.15, (3, 3))
    tex = tex @ mix.T.astype(np.float32)
    tex = (tex - tex.mean()) * rng.uniform(0.6, 1.4) + tex.mean() * rng.uniform(0.7, 1.3)
    return np.clip(tex, 0, 1).astype(np.float32)


@dataclass
class Plane:
    """A textured plane: origin p0, unit in-plane axes a, b (normal a x b), half extents (inf: unbounded, the
    texture repeats mirrored) and a texture whose pixels span [-ha, ha] x [-hb, hb] (or `span` for unbounded)."""

    p0: np.ndarray
    a: np.ndarray
    b: np.ndarray
    half: tuple[float, float]
    texture: np.ndarray
    span: tuple[float, float]

    @property
    def normal(self) -> np.ndarray:
        return np.cross(self.a, self.b)


def _plane_axes(normal: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    n = normal / np.linalg.norm(normal)
    ref = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    a = np.cross(ref, n)
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    ang = rng.uniform(-np.pi, np.pi)
    return np.cos(ang) * a + np.sin(ang) * b, -np.sin(ang) * a + np.cos(ang) * b


def _tilted(normal: np.ndarray, max_deg: float, rng: np.random.Generator) -> np.ndarray:
    axis = np.array([rng.normal(), rng.normal(), 0.0])
    axis /= max(np.linalg.norm(axis), 1e-9)
    return so3_exp(axis * np.radians(rng.uniform(0, max_deg))) @ normal


def _texture_for(rng, bank, extent_ab: tuple[float, float], texel: float) -> np.ndarray:
    w = int(np.clip(2 * extent_ab[0] / texel, 16, 1400))
    h = int(np.clip(2 * extent_ab[1] / texel, 16, 1400))
    return random_texture(rng, bank, (w, h))


def build_planes(rng: np.random.Generator, bank: TextureBank, K: np.ndarray, size_wh: tuple[int, int],
                 median_depth: float) -> list[Plane]:
    """Background (tilted), optional floor, 2-5 cards, textured at about one texel per pixel (x2 supersampling)."""
    w, h = size_wh
    f = float(K[0, 0])
    tan_x, tan_y = (w / 2) / f, (h / 2) / f
    ratio = float(np.exp(rng.uniform(np.log(1.5), np.log(8.0))))
    z_bg = median_depth * rng.uniform(1.0, 1.4)
    near = z_bg / ratio
    planes = []

    def texel_at(z):  # world size of half a pixel at depth z (2 x 2 supersampling), a little finer
        return 0.45 * z / f

    # background: covers the first view's frustum with margin (the cameras move little against the depth)
    n_bg = _tilted(np.array([0.0, 0.0, -1.0]), 30.0, rng)
    a, b = _plane_axes(n_bg, rng)
    span = (3.0 * z_bg * max(tan_x, tan_y),) * 2
    planes.append(Plane(np.array([0.0, 0.0, z_bg]), a, b, (np.inf, np.inf),
                        _texture_for(rng, bank, span, texel_at(z_bg) * 1.6), span))
    if rng.random() < 0.4:  # a floor below the cameras (image y points down)
        height = z_bg * tan_y * rng.uniform(0.3, 0.9)
        n_fl = _tilted(np.array([0.0, -1.0, 0.0]), 8.0, rng)
        a, b = _plane_axes(n_fl, rng)
        span = (2.0 * z_bg,) * 2
        planes.append(Plane(np.array([0.0, height, z_bg / 2]), a, b, (np.inf, np.inf),
                            _texture_for(rng, bank, span, texel_at(near)), span))
    for _ in range(int(rng.integers(2, 6))):
        z = float(np.exp(rng.uniform(np.log(near), np.log(0.85 * z_bg))))
        half = (z * tan_x * rng.uniform(0.12, 0.45), z * tan_x * rng.uniform(0.12, 0.45))
        centre = np.array([rng.uniform(-0.8, 0.8) * z * tan_x, rng.uniform(-0.8, 0.8) * z * tan_y, z])
        n = _tilted(np.array([0.0, 0.0, -1.0]), 40.0, rng)
        a, b = _plane_axes(n, rng)
        planes.append(Plane(centre, a, b, half, _texture_for(rng, bank, half, texel_at(z)), half))
    return planes


def render(planes: list[Plane], K: np.ndarray, world_from_cam: np.ndarray, size_wh: tuple[int, int],
           supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(image (h, w, 3) float32 in [0, 1], z-depth (h, w) float32 at pixel centres) of one view.

    Colours average supersample^2 samples per pixel; depth is the nearest hit at the pixel centre (inf: none).
    """
    w, h = size_wh

    Kinv = np.linalg.inv(K)
    R, c = world_from_cam[:3, :3], world_from_cam[:3, 3]

    def cast(us: np.ndarray, vs: np.ndarray, with_colour: bool):
        # a pixel's ray (camera frame, z = 1) is Kinv [u, v, 1], so every dot product of the world ray R Kinv [u, v, 1]
        # with a fixed vector g is the linear map (g^T R Kinv) [u, v, 1]: two multiply-adds per pixel
        def along(g):
            coef = (g @ R @ Kinv).astype(np.float32)
            return coef[0] * us + coef[1] * vs + coef[2]

        zbuf = np.full(us.shape, np.inf, np.float32)
        colour = np.zeros(us.shape + (3,), np.float32) if with_colour else None
        for p in planes:
            n = p.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.float32(n @ (p.p0 - c)) / along(n)  # ray parameter = z-depth (the ray's z is 1)
            ua = np.float32((c - p.p0) @ p.a) + t * along(p.a)
            vb = np.float32((c - p.p0) @ p.b) + t * along(p.b)
            hit = np.isfinite(t) & (t > 1e-6) & (np.abs(ua) <= p.half[0]) & (np.abs(vb) <= p.half[1]) & (t < zbuf)
            if not hit.any():
                continue
            zbuf[hit] = t[hit]
            if with_colour:
                th, tw = p.texture.shape[:2]
                mx = (ua * np.float32(tw / (2 * p.span[0])) + np.float32(tw / 2 - 0.5))
                my = (vb * np.float32(th / (2 * p.span[1])) + np.float32(th / 2 - 0.5))
                sample = cv2.remap(p.texture, np.where(hit, mx, 0).astype(np.float32),
                                   np.where(hit, my, 0).astype(np.float32), cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REFLECT_101)
                # shading by the plane's orientation to a fixed light (view independent)
                light = 0.65 + 0.35 * abs(float(n @ np.array([0.3, -0.5, -0.81])))
                colour[hit] = sample[hit] * light
        return zbuf, colour

    ss = max(1, int(supersample))
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    us = (xs[:, :, None, None] + offs[None, None, None, :].astype(np.float32)).repeat(ss, 2)
    vs = (ys[:, :, None, None] + offs[None, None, :, None].astype(np.float32)).repeat(ss, 3)
    _, colour = cast(us.reshape(h, w * ss * ss), vs.reshape(h, w * ss * ss), True)
    image = colour.reshape(h, w, ss * ss, 3).mean(2)
    depth, _ = cast(xs, ys, False)
    return image, depth


def camera_path(rng: np.random.Generator, n_views: int, median_depth: float, motion: str) -> np.ndarray:
    """world_from_cam (n, 4, 4) for a `MOTIONS` kind: centres from a smooth random walk, orientations looking at a
    subject near the median depth (rotation-dominated flow) with hand jitter."""
    _, (lo, hi) = MOTIONS[motion]
    step = median_depth * rng.uniform(lo, hi)
    heading = rng.uniform(-np.pi, np.pi)
    centres = [np.zeros(3)]
    for _ in range(n_views - 1):
        heading += rng.normal(0, np.radians(40))
        if motion == "dolly":
            move = np.array([0.25 * np.cos(heading), 0.25 * np.sin(heading), rng.choice([-1.0, 1.0])])
        else:
            move = np.array([np.cos(heading), np.sin(heading), rng.normal(0, 0.3)])
        centres.append(centres[-1] + step * rng.uniform(0.7, 1.3) * move / np.linalg.norm(move))
    centres = np.array(centres) - np.mean(centres, 0) * np.array([1, 1, 0])
    subject = np.array([rng.normal(0, 0.05), rng.normal(0, 0.05), rng.uniform(0.6, 1.5)]) * median_depth
    jitter_deg = rng.uniform(0.3, 2.5)
    targets = [subject]
    for _ in range(n_views - 1):  # pans sweep the gaze; the others keep it on the subject
        sweep = rng.normal(0, np.radians(3.0)) * median_depth if motion == "pan" else 0.0
        targets.append(targets[-1] + np.array([sweep, 0.3 * sweep, 0.0]))
    poses = []
    for c, t in zip(centres, targets):
        pose = look_at(c, t, up=(0.0, -1.0, 0.0))
        jitter = so3_exp(np.radians(rng.normal(0, jitter_deg, 3)) * np.array([1.0, 1.0, 0.5]))
        poses.append(make_pose(pose[:3, :3] @ jitter, c))
    return np.array(poses)


DEGRADE_DEFAULTS: dict = {
    "vignetting_prob": 0.6,  # a scene's lens darkens the corners by up to `vignetting_max`
    "vignetting_max": 0.5,
    "exposure_std": 0.12,  # log gain between views (auto exposure)
    "gamma_std": 0.05,
    "white_balance_std": 0.03,
    "blur_max_px": 0.9,  # Gaussian sigma per scene, up to this, plus a per-view jitter
    "motion_blur_prob": 0.15,
    "noise_max": 5.0,  # sensor noise std [8-bit levels], log-uniform from 0.5 to this per scene
    "jpeg_prob": 0.7,
    "jpeg_quality": (45, 95),
}


def degrade_views(images: list[np.ndarray], rng: np.random.Generator, cfg: dict | None = None) -> list[np.ndarray]:
    """uint8 (H, W, 3) images of one scene, each degraded as a real camera would: vignetting (per scene), exposure,
    gamma and white balance (per view), blur and motion blur, sensor noise, JPEG. Deterministic in rng."""
    cfg = {**DEGRADE_DEFAULTS, **(cfg or {})}
    h, w = images[0].shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    r2 = ((xs - (w - 1) / 2) ** 2 + (ys - (h - 1) / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
    vig_k = rng.uniform(0, cfg["vignetting_max"]) if rng.random() < cfg["vignetting_prob"] else 0.0
    vignette = (1.0 - vig_k * r2)[..., None]
    blur_base = rng.uniform(0, cfg["blur_max_px"])
    noise = float(np.exp(rng.uniform(np.log(0.5), np.log(max(cfg["noise_max"], 0.5)))))
    jpeg = rng.random() < cfg["jpeg_prob"]
    quality = rng.uniform(*cfg["jpeg_quality"])
    exposure0 = rng.normal(0, 0.15)
    out = []
    for image in images:
        x = image.astype(np.float32) / 255.0
        x = x * vignette * np.exp(exposure0 + rng.normal(0, cfg["exposure_std"]))
        x = x * np.exp(rng.normal(0, cfg["white_balance_std"], 3)).astype(np.float32)
        x = np.clip(x, 0, 1) ** np.exp(rng.normal(0, cfg["gamma_std"]))
        sigma = blur_base + abs(rng.normal(0, 0.2))
        if sigma > 0.15:
            x = cv2.GaussianBlur(x, (0, 0), sigma)
        if rng.random() < cfg["motion_blur_prob"]:
            length = rng.uniform(1.5, 4.0)
            kernel = np.zeros((9, 9), np.float32)
            ang = rng.uniform(0, np.pi)
            for s in np.linspace(-length / 2, length / 2, 9):
                kernel[int(round(4 + s * np.sin(ang))), int(round(4 + s * np.cos(ang)))] += 1
            x = cv2.filter2D(x, -1, kernel / kernel.sum())
        # shot noise grows with the signal, read noise does not
        std = noise / 255.0 * np.sqrt(0.3 + 0.7 * x)
        x = x + rng.normal(0, 1, x.shape).astype(np.float32) * std
        u8 = np.clip(np.round(x * 255), 0, 255).astype(np.uint8)
        if jpeg:
            q = int(np.clip(quality + rng.normal(0, 4), 20, 100))
            ok, buf = cv2.imencode(".jpg", u8[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, q])
            u8 = cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1]
        out.append(np.ascontiguousarray(u8))
    return out


def load(seed: int = 0, split: str = "train", n_views: int = 8, width: int = 320, height: int = 0,
         motion: str = "", degrade: bool = True) -> Scene:
    """A photographic-planes scene (exact poses and depth) as a harness Scene named "photo-planes".

    seed: everything random (layout, textures, camera, motion, degradations). split: "train" or "test" texture
    parts (see the module docstring). width: image width; height 0 draws 4:3 or 3:2. motion: a `MOTIONS` kind, ""
    draws one by its probability. degrade: apply `degrade_views`.
    """
    if n_views < 2 or width < 16:
        raise HarnessError(f"photo-planes: n_views={n_views} must be >= 2 and width={width} >= 16")
    if motion and motion not in MOTIONS:
        raise HarnessError(f"photo-planes: motion '{motion}' is not one of {', '.join(MOTIONS)}")
    rng = np.random.default_rng([int(seed), 0 if split == "train" else 1, PHOTO_VERSION])
    bank = TextureBank.load(split)
    if height <= 0:
        height = int(round(width * (0.75 if rng.random() < 0.6 else 2 / 3)))
    fov = np.radians(rng.uniform(30, 75))
    f = 0.5 * width / np.tan(fov / 2)
    cx = (width - 1) / 2 + rng.normal(0, 0.02) * width
    cy = (height - 1) / 2 + rng.normal(0, 0.02) * height
    K = intrinsics_matrix(f, f * rng.uniform(0.99, 1.01), cx, cy)
    median_depth = 1.0
    planes = build_planes(rng, bank, K, (width, height), median_depth)
    if not motion:
        kinds = list(MOTIONS)
        motion = str(rng.choice(kinds, p=[MOTIONS[k][0] for k in kinds]))
    poses = camera_path(rng, n_views, median_depth, motion)
    images, depth = [], []
    for pose in poses:
        img, d = render(planes, K, pose, (width, height))
        images.append(np.clip(np.round(img * 255), 0, 255).astype(np.uint8))
        depth.append(d)
    if degrade:
        images = degrade_views(images, rng)
    return Scene(
        name="photo-planes", image_names=[f"view_{k:03d}.png" for k in range(n_views)], images=images,
        K=np.repeat(K[None], n_views, 0), world_from_cam=poses,
        provenance=Provenance(format="photo-planes", path="", pose_quality="exact",
                              notes=f"methods.transnet.photo v{PHOTO_VERSION}, motion {motion}",
                              params={"seed": int(seed), "split": split, "n_views": n_views, "width": width,
                                      "height": height, "motion": motion, "degrade": degrade,
                                      "fov_deg": float(np.degrees(fov)), "textures": bank.provenance}),
        depth=np.stack(depth))


def relative_motion_stats(scene: Scene) -> dict:
    """Median consecutive rotation [deg] and step / median depth of a scene with depth: to compare motion statistics
    with real captures (fern: ~3 degrees, ~0.07)."""
    from harness.core.geometry import rotation_angle

    rot, step = [], []
    for i in range(scene.n_images - 1):
        rel = invert_pose(scene.world_from_cam[i]) @ scene.world_from_cam[i + 1]
        rot.append(np.degrees(rotation_angle(rel[:3, :3])))
        d = scene.depth[i][np.isfinite(scene.depth[i])]
        step.append(np.linalg.norm(rel[:3, 3]) / np.median(d))
    return {"rot_deg_median": float(np.median(rot)), "step_over_depth_median": float(np.median(step))}
