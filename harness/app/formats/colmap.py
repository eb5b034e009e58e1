"""COLMAP sparse models, text (`cameras.txt`, `images.txt`, `points3D.txt`) and binary (`.bin`), read and written.

Convention: COLMAP stores `cam_from_world` per image (x_cam = R(q) X + t, quaternion QW QX QY QZ, scalar first) with
OpenCV camera axes; the harness converts it once (harness.core.geometry.world_from_cam_from_colmap). COLMAP puts the
centre of the top-left pixel at (0.5, 0.5), the harness at (0, 0): principal points and keypoints are shifted by 0.5.

Reading:
- PATH is a model folder (cameras + images, points3D optional), a folder of sub-models (`sparse/` with `0/`, `1/`,
  ...: COLMAP's mapper writes one per disconnected reconstruction), a scene folder with such a `sparse/`, or one of
  the model's files. Binary files are read where both exist (as COLMAP does). COLMAP 4's rigs/frames files are not
  needed: images.txt / images.bin hold every registered image's cam_from_world.
- Sub-models: the one with the most images by default (ties: the lowest number); `model=N` takes folder N. Which
  was taken is in the stats (`colmap_model`, `colmap_models`: images per sub-model) and in a note to the user.
- Any camera model (CAMERA_MODELS, COLMAP 4.x's list): its focal lengths and principal point give the harness K,
  rescaled to the scene's image size where the camera's WIDTH / HEIGHT differ (a model of the full-resolution images
  of a downsampled LLFF scene); distortion parameters are not used (the harness's K is pinhole). Models without a
  focal length (EQUIRECTANGULAR) give no K for their images.
- Matching by image NAME (harness.app.formats.common "name": path, path without extension, file name, stem).
- points3D: points, colours, and tracks (point, image, u, v) from each point's (IMAGE_ID, POINT2D_IDX) list.

Writing (`write`): cameras (PINHOLE, one per distinct K and size), images (IMAGE_ID = scene index + 1, NAME = the
scene's image name; registered images only) and points3D with their tracks where the run has them; text by default,
binary with `binary=True`. The legacy three-file layout, which pycolmap 4 and COLMAP 3 both read.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from harness.app.formats.common import Estimate, PoseFile, check_quaternion, numbers
from harness.core.atomic import atomic_write_bytes
from harness.core.errors import HarnessError
from harness.core.geometry import invert_pose, quat_wxyz_from_rotation, world_from_cam_from_colmap
from datasets.common import check_finite, check_positive, read_text

NAME = "colmap"
PIXEL_OFFSET = 0.5  # COLMAP pixel (0.5, 0.5) is the centre of the top-left pixel; the harness's is (0, 0)

# COLMAP camera models (src/colmap/sensor/models.h): id -> (name, parameter names). The focal and principal point
# are the first parameters: (f, cx, cy) or (fx, fy, cx, cy).
CAMERA_MODELS: dict[int, tuple[str, tuple[str, ...]]] = {
    0: ("SIMPLE_PINHOLE", ("f", "cx", "cy")),
    1: ("PINHOLE", ("fx", "fy", "cx", "cy")),
    2: ("SIMPLE_RADIAL", ("f", "cx", "cy", "k")),
    3: ("RADIAL", ("f", "cx", "cy", "k1", "k2")),
    4: ("OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2")),
    5: ("OPENCV_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "k3", "k4")),
    6: ("FULL_OPENCV", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")),
    7: ("FOV", ("fx", "fy", "cx", "cy", "omega")),
    8: ("SIMPLE_RADIAL_FISHEYE", ("f", "cx", "cy", "k")),
    9: ("RADIAL_FISHEYE", ("f", "cx", "cy", "k1", "k2")),
    10: ("THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "sx1", "sy1")),
    11: ("RAD_TAN_THIN_PRISM_FISHEYE", ("fx", "fy", "cx", "cy", "k0", "k1", "k2", "k3", "k4", "k5", "p0", "p1",
                                        "s0", "s1", "s2", "s3")),
    12: ("SIMPLE_DIVISION", ("f", "cx", "cy", "k")),
    13: ("DIVISION", ("fx", "fy", "cx", "cy", "k")),
    14: ("SIMPLE_FISHEYE", ("f", "cx", "cy")),
    15: ("FISHEYE", ("fx", "fy", "cx", "cy")),
    16: ("EUCM", ("fx", "fy", "cx", "cy", "alpha", "beta")),
    17: ("EQUIRECTANGULAR", ("w", "h")),
}
MODEL_IDS = {name: model_id for model_id, (name, _) in CAMERA_MODELS.items()}
FILES = ("cameras", "images", "points3D")


# --------------------------------------------------------------------------------------------------
# Finding the model(s)


def _has_file(folder: Path, stem: str) -> bool:
    return (folder / f"{stem}.bin").is_file() or (folder / f"{stem}.txt").is_file()


def _any_model_file(folder: Path) -> bool:
    return any(_has_file(folder, stem) for stem in FILES)


def model_folders(path: Path) -> list[tuple[str, Path]]:
    """[(label, folder)] of the COLMAP models at `path` (module docstring); [] when there is none.

    A folder with some but not all of the needed files counts (reading it names what is missing)."""
    path = Path(path)
    if path.is_file():
        path = path.parent
    if not path.is_dir():
        return []
    if _any_model_file(path):
        return [(path.name, path)]
    for base in (path, path / "sparse"):
        if not base.is_dir():
            continue
        subs = [p for p in base.iterdir() if p.is_dir() and _any_model_file(p)]
        if subs:
            subs.sort(key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else 0, p.name))
            return [(p.name, p) for p in subs]
    return []


def _model_file(folder: Path, stem: str, required: bool) -> Path | None:
    binary, text = folder / f"{stem}.bin", folder / f"{stem}.txt"
    if binary.is_file():
        return binary
    if text.is_file():
        return text
    if required:
        present = sorted(p.name for p in folder.iterdir() if p.is_file() and p.stem in FILES)
        raise HarnessError(f"{folder}: COLMAP model lacks {stem}.txt / {stem}.bin "
                           f"(found: {', '.join(present) or 'none of cameras, images, points3D'})")
    return None


# --------------------------------------------------------------------------------------------------
# Binary files


class _Binary:
    """A cursor over a COLMAP .bin file; reading past its end raises one line naming the file and what was read."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        self.pos = 0
        if not self.data:
            raise HarnessError(f"{path}: empty file")

    def take(self, fmt: str, what: str) -> tuple:
        size = struct.calcsize(fmt)
        if self.pos + size > len(self.data):
            raise HarnessError(f"{self.path}: truncated at byte {self.pos} while reading {what} "
                               f"(file has {len(self.data)} bytes)")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += size
        return out

    def string(self, what: str) -> str:
        end = self.data.find(b"\0", self.pos)
        if end < 0:
            raise HarnessError(f"{self.path}: truncated at byte {self.pos} while reading {what}")
        text = self.data[self.pos:end].decode("utf-8", errors="replace")
        self.pos = end + 1
        return text

    def count(self, what: str, item_size: int) -> int:
        """A uint64 count, refused when the rest of the file cannot hold that many items of `item_size` bytes."""
        (n,) = self.take("<Q", f"the number of {what}")
        if n * item_size > len(self.data) - self.pos:
            raise HarnessError(f"{self.path}: byte {self.pos - 8}: {n} {what} cannot fit in the "
                               f"{len(self.data) - self.pos} bytes left (a damaged file?)")
        return n

    def end(self) -> None:
        if self.pos != len(self.data):
            raise HarnessError(f"{self.path}: {len(self.data) - self.pos} bytes left over after the last record")


# --------------------------------------------------------------------------------------------------
# Cameras, images, points


class _Camera:
    __slots__ = ("model", "width", "height", "params", "where")

    def __init__(self, model: str, width: float, height: float, params: np.ndarray, where: str) -> None:
        self.model, self.width, self.height, self.params, self.where = model, width, height, params, where

    def K(self) -> np.ndarray | None:
        """Harness K (pixel-centre convention) for the camera's own WIDTH x HEIGHT, or None without a focal."""
        names = CAMERA_MODELS[MODEL_IDS[self.model]][1]
        if names[0] == "f":
            f, cx, cy = self.params[:3]
            fx = fy = f
        elif names[0] == "fx":
            fx, fy, cx, cy = self.params[:4]
        else:
            return None
        return np.array([[fx, 0.0, cx - PIXEL_OFFSET], [0.0, fy, cy - PIXEL_OFFSET], [0.0, 0.0, 1.0]])


def _check_camera(where: str, model: str, width: float, height: float, params: np.ndarray) -> _Camera:
    check_positive(where, np.array([width, height]), "camera WIDTH HEIGHT")
    check_finite(where, params, f"{model} camera parameters")
    camera = _Camera(model, width, height, params, where)
    K = camera.K()
    if K is not None and not (K[0, 0] > 0 and K[1, 1] > 0):
        raise HarnessError(f"{where}: {model} camera focal lengths must be positive, got {K[0, 0]:g}, {K[1, 1]:g}")
    return camera


def _read_cameras_text(path: Path) -> dict[int, _Camera]:
    cameras: dict[int, _Camera] = {}
    for lineno, line in enumerate(read_text(path, "COLMAP cameras file").splitlines(), 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        at = f"{path}:{lineno}"
        if len(tokens) < 4:
            raise HarnessError(f"{at}: expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS[], got {len(tokens)} fields")
        model = tokens[1]
        if model not in MODEL_IDS:
            raise HarnessError(f"{at}: unknown camera model {model!r} (COLMAP's: {', '.join(MODEL_IDS)})")
        n_params = len(CAMERA_MODELS[MODEL_IDS[model]][1])
        camera_id = _int(tokens[0], at, "CAMERA_ID")
        values = numbers(tokens[2:], at, f"WIDTH HEIGHT and the {n_params} {model} parameters", 2 + n_params)
        if camera_id in cameras:
            raise HarnessError(f"{at}: duplicate CAMERA_ID {camera_id}")
        cameras[camera_id] = _check_camera(at, model, values[0], values[1], values[2:])
    return cameras


def _read_cameras_binary(path: Path) -> dict[int, _Camera]:
    f = _Binary(path)
    cameras: dict[int, _Camera] = {}
    for k in range(f.count("cameras", 24)):
        camera_id, model_id, width, height = f.take("<iiQQ", f"camera {k}")
        at = f"{path}: camera id {camera_id}"
        if model_id not in CAMERA_MODELS:
            raise HarnessError(f"{at}: unknown camera model id {model_id} (COLMAP's: 0-{max(CAMERA_MODELS)})")
        model, names = CAMERA_MODELS[model_id]
        params = np.array(f.take(f"<{len(names)}d", f"camera id {camera_id}'s parameters"))
        if camera_id in cameras:
            raise HarnessError(f"{at}: duplicate camera id")
        cameras[camera_id] = _check_camera(at, model, width, height, params)
    f.end()
    return cameras


class _Image:
    __slots__ = ("image_id", "name", "camera_id", "world_from_cam", "uv", "where")

    def __init__(self, image_id, name, camera_id, world_from_cam, uv, where) -> None:
        self.image_id, self.name, self.camera_id = image_id, name, camera_id
        self.world_from_cam, self.uv, self.where = world_from_cam, uv, where


def _pose(at: str, q_wxyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    check_finite(at, np.concatenate([q_wxyz, t]), "pose (QW QX QY QZ TX TY TZ)")
    check_quaternion(at, q_wxyz, "quaternion (QW QX QY QZ)")
    return world_from_cam_from_colmap(q_wxyz, t)


def _read_images_text(path: Path) -> list[_Image]:
    lines = read_text(path, "COLMAP images file").splitlines()
    images: list[_Image] = []
    k = 0
    while k < len(lines):
        tokens = lines[k].split()
        lineno = k + 1
        k += 1
        if not tokens or tokens[0].startswith("#"):
            continue
        at = f"{path}:{lineno}"
        if len(tokens) < 10:
            raise HarnessError(f"{at}: expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME, got {len(tokens)} "
                               f"fields (images.txt has two lines per image: the pose, then POINTS2D)")
        image_id = _int(tokens[0], at, "IMAGE_ID")
        values = numbers(tokens[1:8], at, "QW QX QY QZ TX TY TZ", 7)
        camera_id = _int(tokens[8], at, "CAMERA_ID")
        name = " ".join(tokens[9:])
        # The POINTS2D line follows directly (it may be empty: an image without keypoints).
        points_line = lines[k] if k < len(lines) else ""
        k += 1
        uv = _points2d_text(points_line.split(), f"{path}:{lineno + 1}")
        images.append(_Image(image_id, name, camera_id, _pose(at, values[:4], values[4:]), uv, at))
    return images


def _points2d_text(tokens: list[str], at: str) -> np.ndarray:
    """POINTS2D triples (X, Y, POINT3D_ID) -> (K, 3) float64."""
    if len(tokens) % 3:
        raise HarnessError(f"{at}: POINTS2D must be triples X Y POINT3D_ID, got {len(tokens)} numbers")
    if not tokens:
        return np.zeros((0, 3))
    values = numbers(tokens, at, "POINTS2D (X Y POINT3D_ID)", len(tokens))
    return values.reshape(-1, 3)


def _read_images_binary(path: Path) -> list[_Image]:
    f = _Binary(path)
    images: list[_Image] = []
    for k in range(f.count("images", 68)):
        image_id, qw, qx, qy, qz, tx, ty, tz, camera_id = f.take("<I7dI", f"image {k}")
        at = f"{path}: image id {image_id}"
        name = f.string(f"image id {image_id}'s name")
        n_points = f.count(f"points of image id {image_id}", 24)
        raw = f.data[f.pos:f.pos + 24 * n_points]
        f.pos += 24 * n_points
        records = np.frombuffer(raw, dtype=[("x", "<f8"), ("y", "<f8"), ("id", "<i8")])
        uv = np.column_stack([records["x"], records["y"], records["id"].astype(np.float64)])
        check_finite(at, uv[:, :2], "POINTS2D")
        images.append(_Image(image_id, name, camera_id, _pose(at, np.array([qw, qx, qy, qz]), np.array([tx, ty, tz])),
                             uv, at))
    f.end()
    return images


def _read_points_text(path: Path) -> tuple[np.ndarray, np.ndarray, list[tuple[int, np.ndarray, str]]]:
    """(xyz (P, 3), rgb (P, 3) uint8, [(point3D id, track (L, 2) [image id, point2D idx], where)])."""
    xyz, rgb, tracks = [], [], []
    for lineno, line in enumerate(read_text(path, "COLMAP points3D file").splitlines(), 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        at = f"{path}:{lineno}"
        if len(tokens) < 8 or (len(tokens) - 8) % 2:
            raise HarnessError(f"{at}: expected POINT3D_ID X Y Z R G B ERROR and (IMAGE_ID POINT2D_IDX) pairs, got "
                               f"{len(tokens)} fields")
        point_id = _int(tokens[0], at, "POINT3D_ID")
        values = numbers(tokens[1:8], at, "X Y Z R G B ERROR", 7)
        track = np.array([_int(t, at, "TRACK entry") for t in tokens[8:]], dtype=np.int64).reshape(-1, 2)
        xyz.append(values[:3])
        rgb.append(np.clip(values[3:6], 0, 255))
        tracks.append((point_id, track, at))
    return _stack_points(xyz, rgb), tracks


def _read_points_binary(path: Path):
    f = _Binary(path)
    xyz, rgb, tracks = [], [], []
    for k in range(f.count("points", 43)):
        point_id, x, y, z, r, g, b, _error = f.take("<Q3d3Bd", f"point {k}")
        at = f"{path}: point id {point_id}"
        length = f.count(f"track entries of point id {point_id}", 8)
        track = np.frombuffer(f.data[f.pos:f.pos + 8 * length], dtype="<u4").astype(np.int64).reshape(-1, 2)
        f.pos += 8 * length
        check_finite(at, np.array([x, y, z]), "X Y Z")
        xyz.append((x, y, z))
        rgb.append((r, g, b))
        tracks.append((point_id, track, at))
    f.end()
    return _stack_points(xyz, rgb), tracks


def _stack_points(xyz, rgb) -> tuple[np.ndarray, np.ndarray]:
    return (np.array(xyz, dtype=np.float64).reshape(-1, 3), np.array(rgb, dtype=np.uint8).reshape(-1, 3))


def _int(token: str, at: str, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise HarnessError(f"{at}: {what}: expected an integer, got {token!r}") from None


def _read_images(folder: Path) -> tuple[Path, list[_Image]]:
    path = _model_file(folder, "images", required=True)
    return path, (_read_images_binary(path) if path.suffix == ".bin" else _read_images_text(path))


# --------------------------------------------------------------------------------------------------
# Reading


def read(path: Path, model: int = -1) -> PoseFile:
    """A COLMAP model (module docstring) -> PoseFile (rule "name"). `model`: sub-model folder number, -1: largest."""
    path = Path(path)
    folders = model_folders(path)
    if not folders:
        raise HarnessError(f"{path}: not a COLMAP model: no cameras / images .txt or .bin files here, nor in "
                           f"numbered sub-model folders or sparse/")
    label, folder, notes, stats = _choose(path, folders, model)
    images_path, images = _read_images(folder)
    if not images:
        raise HarnessError(f"{images_path}: empty model (no registered images)")
    cameras_path = _model_file(folder, "cameras", required=True)
    cameras = _read_cameras_binary(cameras_path) if cameras_path.suffix == ".bin" else _read_cameras_text(cameras_path)

    by_id: dict[int, int] = {}
    Ks, sizes, models = [], [], set()
    for k, image in enumerate(images):
        if image.image_id in by_id:
            raise HarnessError(f"{image.where}: duplicate IMAGE_ID {image.image_id}")
        by_id[image.image_id] = k
        camera = cameras.get(image.camera_id)
        if camera is None:
            raise HarnessError(f"{image.where}: CAMERA_ID {image.camera_id} is not in {cameras_path.name}")
        models.add(camera.model)
        Ks.append(camera.K())
        sizes.append((camera.width, camera.height))
    if any(K is None for K in Ks):
        K, sizes_out = None, None  # a camera without a focal (EQUIRECTANGULAR): no intrinsics to report
        notes.append(f"{folder}: camera models {', '.join(sorted(models))}: not all have a focal length, "
                     f"so no intrinsics are taken from the file")
    else:
        K, sizes_out = np.stack(Ks), sizes

    points = colors = tracks = None
    points_path = _model_file(folder, "points3D", required=False)
    if points_path is not None:
        (points, colors), point_tracks = (_read_points_binary(points_path) if points_path.suffix == ".bin"
                                          else _read_points_text(points_path))
        tracks = _tracks(point_tracks, images, by_id, images_path)
    stats.update(colmap_files="binary" if images_path.suffix == ".bin" else "text",
                 camera_models=sorted(models), n_points=0 if points is None else int(len(points)))
    return PoseFile(
        path=path, format=NAME, keys=[im.name for im in images], match="name", where=[im.where for im in images],
        world_from_cam=np.stack([im.world_from_cam for im in images]), K=K, sizes=sizes_out, points=points,
        point_colors=colors, tracks=tracks, stats=stats, notes=notes)


def _choose(path: Path, folders: list[tuple[str, Path]], model: int) -> tuple[str, Path, list[str], dict]:
    """The sub-model to read: folder `model`, or the one with the most images; (label, folder, notes, stats)."""
    if len(folders) == 1 and folders[0][1] == (path if path.is_dir() else path.parent):
        if model >= 0:
            raise HarnessError(f"model={model}: {path} is a single COLMAP model, not a folder of numbered sub-models")
        return folders[0][0], folders[0][1], [], {"colmap_model": folders[0][0], "colmap_models": {}}
    counts = {label: _count_images(folder) for label, folder in folders}
    stats = {"colmap_models": counts}
    if model >= 0:
        chosen = [(label, folder) for label, folder in folders if label == str(model)]
        if not chosen:
            raise HarnessError(f"model={model}: {path} has sub-models {', '.join(counts)} (images: "
                               f"{', '.join(f'{k}: {v}' for k, v in counts.items())})")
        label, folder = chosen[0]
        why = "asked with model=N"
    else:
        label, folder = max(folders, key=lambda lf: counts[lf[0]])  # max keeps the first of equal counts
        why = "the largest; --set model=N takes another" if len(folders) > 1 else "the only one"
    stats["colmap_model"] = label
    others = ", ".join(f"{k}: {v}" for k, v in counts.items() if k != label)
    note = (f"{path}: took COLMAP sub-model {label} ({counts[label]} images; {why})"
            + (f"; others: {others}" if others else ""))
    return label, folder, [note], stats


def _count_images(folder: Path) -> int:
    path = _model_file(folder, "images", required=True)
    if path.suffix == ".bin":
        f = _Binary(path)
        return int(f.take("<Q", "the number of images")[0])
    return len(_read_images_text(path))


def _tracks(point_tracks, images: list[_Image], by_id: dict[int, int], images_path: Path) -> np.ndarray:
    """(T, 4) rows (point index, entry index, u, v) in the harness pixel convention, from points3D's tracks."""
    rows = []
    for p, (point_id, track, at) in enumerate(point_tracks):
        for image_id, idx in track:
            k = by_id.get(int(image_id))
            if k is None:
                raise HarnessError(f"{at}: point {point_id}'s track names IMAGE_ID {image_id}, which "
                                   f"{images_path.name} does not have")
            uv = images[k].uv
            if not 0 <= idx < len(uv):
                raise HarnessError(f"{at}: point {point_id}'s track names POINT2D_IDX {idx} of IMAGE_ID {image_id}, "
                                   f"which has {len(uv)} points")
            rows.append((p, k, uv[idx, 0] - PIXEL_OFFSET, uv[idx, 1] - PIXEL_OFFSET))
    return np.array(rows, dtype=np.float64).reshape(-1, 4)


# --------------------------------------------------------------------------------------------------
# Writing


def write(path: Path, estimate: Estimate, binary: bool = False) -> list[str]:
    """A COLMAP model folder at `path` (module docstring). Returns notes for the user."""
    folder = Path(path)
    reg = np.flatnonzero(estimate.registered)
    camera_of: dict[int, int] = {}
    cameras: list[tuple[int, int, np.ndarray]] = []  # (width, height, PINHOLE params fx fy cx cy)
    for i in reg:
        w, h = estimate.sizes[i]
        K = estimate.K[i]
        params = np.array([K[0, 0], K[1, 1], K[0, 2] + PIXEL_OFFSET, K[1, 2] + PIXEL_OFFSET])
        for c, (cw, ch, cp) in enumerate(cameras):
            if (cw, ch) == (w, h) and np.array_equal(cp, params):
                camera_of[i] = c + 1
                break
        else:
            cameras.append((int(w), int(h), params))
            camera_of[i] = len(cameras)

    # 2D observations per image from the tracks: POINTS2D (u, v, point3D id) with ids 1-based
    points2d: dict[int, list[tuple[float, float, int]]] = {int(i): [] for i in reg}
    track_of: list[list[tuple[int, int]]] = [] if estimate.points is None else [[] for _ in estimate.points]
    if estimate.points is not None and estimate.tracks is not None:
        for p, i, u, v in estimate.tracks:
            p, i = int(p), int(i)
            if i in points2d:  # observations in unregistered images have no image to live in
                track_of[p].append((i + 1, len(points2d[i])))
                points2d[i].append((u + PIXEL_OFFSET, v + PIXEL_OFFSET, p + 1))

    cam_from_world = invert_pose(estimate.world_from_cam[reg])
    quats = quat_wxyz_from_rotation(cam_from_world[:, :3, :3])
    images = [(int(i) + 1, quats[k], cam_from_world[k, :3, 3], camera_of[int(i)], estimate.image_names[i],
               points2d[int(i)]) for k, i in enumerate(reg)]
    points = [] if estimate.points is None else [
        (p + 1, estimate.points[p], (estimate.point_colors[p] if estimate.point_colors is not None
                                     else np.array([128, 128, 128])), track_of[p]) for p in range(len(estimate.points))]
    files = _binary_files(cameras, images, points) if binary else _text_files(cameras, images, points)
    for name, data in files.items():
        atomic_write_bytes(folder / name, data)
    return []


def _g(v: float) -> str:
    return f"{float(v):.17g}"


def _text_files(cameras, images, points) -> dict[str, bytes]:
    cam_lines = ["# Camera list with one line of data per camera:", "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
                 f"# Number of cameras: {len(cameras)}"]
    cam_lines += [f"{c} PINHOLE {w} {h} " + " ".join(map(_g, params)) for c, (w, h, params) in enumerate(cameras, 1)]
    img_lines = ["# Image list with two lines of data per image:",
                 "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME", "#   POINTS2D[] as (X, Y, POINT3D_ID)",
                 f"# Number of images: {len(images)}"]
    for image_id, q, t, camera_id, name, obs in images:
        img_lines.append(f"{image_id} " + " ".join(map(_g, [*q, *t])) + f" {camera_id} {name}")
        img_lines.append(" ".join(f"{_g(u)} {_g(v)} {pid}" for u, v, pid in obs))
    pt_lines = ["# 3D point list with one line of data per point:",
                "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
                f"# Number of points: {len(points)}"]
    for pid, xyz, rgb, track in points:
        pt_lines.append(f"{pid} " + " ".join(map(_g, xyz)) + " " + " ".join(str(int(c)) for c in rgb) + " -1"
                        + "".join(f" {image_id} {idx}" for image_id, idx in track))
    return {name: ("\n".join(lines) + "\n").encode()
            for name, lines in (("cameras.txt", cam_lines), ("images.txt", img_lines), ("points3D.txt", pt_lines))}


def _binary_files(cameras, images, points) -> dict[str, bytes]:
    cam = [struct.pack("<Q", len(cameras))]
    for c, (w, h, params) in enumerate(cameras, 1):
        cam.append(struct.pack("<iiQQ4d", c, MODEL_IDS["PINHOLE"], w, h, *params))
    img = [struct.pack("<Q", len(images))]
    for image_id, q, t, camera_id, name, obs in images:
        img.append(struct.pack("<I7dI", image_id, *q, *t, camera_id) + name.encode() + b"\0")
        img.append(struct.pack("<Q", len(obs)) + b"".join(struct.pack("<ddq", u, v, pid) for u, v, pid in obs))
    pts = [struct.pack("<Q", len(points))]
    for pid, xyz, rgb, track in points:
        pts.append(struct.pack("<Q3d3Bd", pid, *xyz, *(int(c) for c in rgb), -1.0) + struct.pack("<Q", len(track))
                   + b"".join(struct.pack("<II", image_id, idx) for image_id, idx in track))
    return {"cameras.bin": b"".join(cam), "images.bin": b"".join(img), "points3D.bin": b"".join(pts)}
