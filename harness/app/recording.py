"""Rerun recordings of a run: one entity layout for every method (docs/design.md "Recording layout").

A `Recorder` wraps one explicit `rerun.RecordingStream` (never the global stream, never a viewer) that
streams to a .rrd file as it goes. `Recorder(None, ...)` is a no-op on every call, so methods can log
unconditionally.

What a person sees first is the comparison: the reference cameras and, in the same frame, the estimate
Sim(3)-aligned onto them (cameras, trajectory, points), with a segment from each reference centre to its estimated
centre coloured by that camera's error. The method's own frame has a 3D view of its own. Layout (`<m>` is the
method name):

    world                         ViewCoordinates.RDF, static (world axes follow the OpenCV camera convention)
    world/gt/cam_<i>              reference camera: Transform3D (parent-from-child = world_from_cam) + Pinhole, static
    world/gt/trajectory           LineStrips3D through the reference centres in capture order, static; sequences only
    world/gt/points               the scene's reference points (synthetic scenes), static
    world/<m>/aligned/cameras     the estimate Sim(3)-aligned onto the reference (align_sim3, as ate_rel): one
                                  LineStrips3D frustum per registered camera, at the time of each estimate
    world/<m>/aligned/errors      LineStrips3D reference centre -> aligned centre per camera, coloured by its error
    world/<m>/aligned/trajectory  the aligned centres in capture order; sequences only
    world/<m>/aligned/points      the final points, aligned, within a robust radius of the cameras, at the end
    raw                           ViewCoordinates.RDF, static
    raw/<m>/cameras               the estimate in the method's own frame (frusta), at the current time
    raw/<m>/trajectory            its centres in capture order; sequences only
    raw/<m>/<name>                Points3D in the method's frame (default name "points"), current time
    images/<i>                    input image, JPEG (EncodedImage), static
    images/<i>/<name>             Points2D overlay (keypoints), current time
    render/...                    whatever `log_image` / `log_depth` get (JPEG or raw Image, DepthImage)
    metrics/<name>                Scalars at the current time (metrics/eval/...: the runner's probe)
    log                           TextLog
    config                        TextDocument (markdown JSON), static
    summary                       TextDocument with the result metrics, static
The method families add their own views through `log`, `log_image`, `log_camera_at` and `add_view`
(methods/sfm/visual.py: matches/; methods/flow/visual.py: flow/, pair/; methods/nerf/visual.py: render/).

Estimated cameras are drawn as line frusta, all cameras of one estimate in one LineStrips3D row: one chunk per
estimate instead of one per camera (a chunk costs ~4 KB on disk whatever it holds; per-camera Pinhole entities made a
6000-step NeRF run 25 MB). Frusta are `FRUSTUM_FRACTION` of the RMS spread of the reference centres deep (of the
estimate's own spread in the raw view), and have a small triangle on the image's top edge (which way is up).

Sequences: the reference and estimated trajectories are drawn only where the capture order means something (the
formats in `ORDERED_FORMATS`: synthetic walks and orbits, LLFF, Strecha and Middlebury rings); Blender's 100 views of
nerf_synthetic and the course's matches folders are unordered sets, where a line through them is a tangle.

With `overlay=True` (benches) the per-method 2D entities get the method inserted so that several runs written
with one recording id do not collide: metrics/<m>/<name>, images/<i>/<m>/<name>, matches/<m>/<i>_<j>/...,
flow/<m>/<i>_<j>, and `log_image`/`log_depth` entities become `<first>/<m>/<rest>` (render/<m>/<view>/rgb).
The input images and world/gt stay shared (they are identical across runs).

Timelines: `frame` (image index / registration order) and `step` (optimiser iteration), both sequences, set with
`set_frame` / `set_step` and sticky until changed. Rerun also adds its own `log_time` timeline. Rerun keeps the
current time per thread: log from the thread that called set_frame/set_step. Every run ends up with data on `frame`:
a method that logged no camera along it (colmap, glomap, the NeRF family) gets its final estimate logged along
`frame` in image order by `log_comparison`. The default blueprint binds the time panel to the timeline the method's
cameras moved along (`step` for the NeRF family, else `frame`), and never to a timeline without data.

Saving: `RecordingStream.save(path)` is called before anything is logged, so the SDK's file sink streams each
batch (micro-batches of ~200 ms) straight to the final path; there is no temporary file. After `flush()` the file
on disk holds complete messages and `rerun.chunk.RrdReader(path).stream()` reads it (tested), without a footer.
`close()` (or leaving the `with` block, also on KeyboardInterrupt) flushes and writes the footer/manifest, after
which `RrdReader(path).store()` works too. A process killed in the middle of a write can leave a truncated last
message: the viewer and `rerun rrd print` still read everything before it, RrdReader refuses the file, and
`repair_rrd(src, dst)` rewrites the readable part.

Blueprint: sent with `send_blueprint(..., make_active=True, make_default=True)` at the end of `log_scene()` (so an
interrupted run opens with the comparison view, image grid and metrics) and again in `close()` with every view logged
by then (flow/matches/render tabs); the viewer uses the last one. Each costs ~50-100 KB of file.

Rerun stores float32: numbers read back from a .rrd are for looking at; metrics come from the .npz.

rerun 0.41 calls used: RecordingStream(application_id=, recording_id=), .save(path), .set_time(name, sequence=),
.log(path, archetype, static=), .send_blueprint(blueprint, make_active=True, make_default=True), .flush(),
.disconnect(); archetypes ViewCoordinates.RDF, Transform3D(translation=, mat3x3=,
relation=TransformRelation.ParentFromChild), Pinhole(image_from_camera=, resolution=, camera_xyz=,
image_plane_distance=, color=, line_width=), LineStrips3D(radii=, colors=), Points3D, EncodedImage(contents=,
media_type=), Image, DepthImage(meter=), Points2D, Scalars, TextLog(level=), TextDocument(media_type=),
Clear(recursive=False); rerun.blueprint Blueprint/Horizontal/Vertical/Tabs/Grid/Spatial3DView(eye_controls=,
line_grid=)/Spatial2DView/TimeSeriesView/TextLogView/TextDocumentView/TimePanel(timeline=, state=)/BlueprintPanel/
SelectionPanel, EyeControls3D(position=, look_target=, eye_up=), LineGrid3D(plane=).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

APPLICATION_ID = "pose-harness"
JPEG_QUALITY = 85
# the longest a flush of the recording may take (a healthy local disk needs well under a second for a run's few MB;
# a full disk can leave Rerun's file sink unacknowledging, and an unlimited flush then hangs the run for good)
FLUSH_TIMEOUT_S = 120.0
# the longest the footer and the file's release may take after that flush: on a full disk Rerun's disconnect() has
# been seen to block for good (about 1 in 15 of tests/test_faults.py's full-disk runs on a loaded CPU), so close()
# waits for it this long in a helper thread and then gives up on the file (the runner removes it)
DISCONNECT_TIMEOUT_S = 30.0
# At most this many 2D views per blueprint tab (a 190-pair flow run would otherwise open 190 views).
MAX_VIEWS_PER_TAB = 24
# Frustum depth as a fraction of the RMS spread of the camera centres: visible, not overlapping.
FRUSTUM_FRACTION = 0.15
# The aligned estimate's frusta are this much deeper than the reference's (an exact estimate hides no camera).
ALIGNED_FRUSTUM_SCALE = 1.25
# A final estimate logged along `frame` after the fact (methods that logged none) takes at most this many rows.
MAX_FRAME_ROWS = 20
# Capture order means something for these Provenance.format values (see the module docstring).
ORDERED_FORMATS = frozenset({"synthetic", "llff", "strecha", "middlebury"})
# Error segments: green at <= 0.1% of the reference spread, yellow at ~1%, red at >= 10% (log scale).
ERROR_COLOR_RANGE = (1e-3, 1e-1)
# The own-frame view is narrower than the comparison: its eye stands this many camera spreads back (view_eye).
RAW_VIEW_SPREADS = 5.0
# Aligned points are shown within this many times the median distance of the points from the cameras' centre.
POINT_RADIUS_MEDIANS = 3.0

GT_COLOR = (150, 150, 150)
# Method colours: one each for the registered methods, so that the methods of a bench never share one; the
# families that meet in benches most (sfm, the baselines, the flow family) avoid the error colours (green to red).
_METHOD_COLORS = {
    "sfm": (31, 119, 180), "colmap": (255, 127, 14), "glomap": (140, 86, 75), "flow-essential": (148, 103, 189),
    "transnet": (23, 190, 207), "barf": (227, 119, 194), "nerfmm": (188, 189, 34), "nerf": (44, 160, 44),
}  # fmt: skip
# Other names (methods outside the registry) get one of these by a stable hash of the name.
_METHOD_PALETTE = [(31, 119, 180), (255, 127, 14), (148, 103, 189), (140, 86, 75), (227, 119, 194), (23, 190, 207)]

_ENTITY_PART = re.compile(r"[^A-Za-z0-9_\-.]")


def method_color(method: str) -> tuple[int, int, int]:
    """A fixed colour per method name (stable across processes, unlike hash())."""
    import zlib

    return _METHOD_COLORS.get(method) or _METHOD_PALETTE[zlib.crc32(method.encode()) % len(_METHOD_PALETTE)]


def entity_part(name: str) -> str:
    """`name` made safe as one entity-path component (anything but [A-Za-z0-9_-.] becomes '_')."""
    return _ENTITY_PART.sub("_", str(name)) or "_"


def is_ordered(provenance: Any) -> bool:
    """True when the scene's images are a sequence (capture order means something), from Provenance.format."""
    return getattr(provenance, "format", None) in ORDERED_FORMATS


# --------------------------------------------------------------------------------------------------
# Pure image helpers (no Rerun, no I/O)


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """uint8 RGB (H, W, 3) or grey (H, W) -> JPEG bytes (cv2.imencode)."""
    import cv2

    img = _as_rgb_uint8(image, allow_grey=True)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    if not ok:
        raise ValueError(f"JPEG encoding failed for an image of shape {image.shape}")
    return buf.tobytes()


def _as_rgb_uint8(image: np.ndarray, allow_grey: bool = False) -> np.ndarray:
    """uint8 as is; float taken as [0, 1] and clipped; RGBA drops alpha; grey (H, W[,1]) kept or made RGB."""
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = (np.clip(np.nan_to_num(img.astype(np.float32)), 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[..., 0]
    if img.ndim == 2 and not allow_grey:
        img = np.repeat(img[..., None], 3, axis=2)
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] == 3)):
        raise ValueError(f"image has shape {np.shape(image)}, expected (H, W), (H, W, 3) or (H, W, 4)")
    return np.ascontiguousarray(img)


# --------------------------------------------------------------------------------------------------
# Pure geometry of the 3D views (no Rerun)


def camera_spread(centres: np.ndarray) -> float:
    """RMS distance of the finite camera centres (N, 3) from their mean (0 for fewer than 2)."""
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    c = c[np.isfinite(c).all(axis=1)]
    if len(c) < 2:
        return 0.0
    return float(np.sqrt(np.mean(np.sum((c - c.mean(axis=0)) ** 2, axis=1))))


def plane_distance_for(centres: np.ndarray, default: float = 1.0) -> float:
    """Frustum depth for drawing cameras: FRUSTUM_FRACTION (15%) of the RMS spread of the centres (N, 3), less for
    more than 20 cameras (x sqrt(20 / N): 100 cameras on a dome would otherwise overlap).

    Keeps frusta visible but not overlapping whatever the scene's units. `default` for < 2 distinct centres.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    spread = camera_spread(c)
    crowd = min(1.0, float(np.sqrt(20.0 / max(len(c), 1))))
    return FRUSTUM_FRACTION * crowd * spread if spread > 1e-9 else default


# Pixel corners of the image (top-left, top-right, bottom-right, bottom-left) and the tip of the "up" triangle, as
# fractions of (width, height); the polyline visits apex and corners so that one strip draws the whole frustum:
# every apex-corner edge, the image rectangle, and the triangle on the top edge.
_FRUSTUM_PIXELS = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, -0.3]])
_FRUSTUM_PATH = [0, "apex", 1, 2, "apex", 3, 0, 1, 2, 3, 0, 4, 1]


def frustum_strips(world_from_cam: np.ndarray, K: np.ndarray, sizes_wh: np.ndarray, depth: float) -> np.ndarray:
    """Camera frusta as polylines: (M, 13, 3) world points, one strip per camera.

    world_from_cam: (M, 4, 4) OpenCV axes; K: (M, 3, 3) pixels; sizes_wh: (M, 2) (width, height); depth: distance
    of the drawn image plane from the centre, in world units."""
    poses = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    Ks = np.broadcast_to(np.asarray(K, dtype=np.float64), (len(poses), 3, 3))
    wh = np.asarray(sizes_wh, dtype=np.float64).reshape(-1, 2)
    uv = _FRUSTUM_PIXELS[None] * wh[:, None, :]  # (M, 5, 2)
    fx, fy, cx, cy = Ks[:, 0, 0, None], Ks[:, 1, 1, None], Ks[:, 0, 2, None], Ks[:, 1, 2, None]
    cam = np.stack([(uv[..., 0] - cx) / fx * depth, (uv[..., 1] - cy) / fy * depth,
                    np.full(uv.shape[:2], float(depth))], axis=-1)  # (M, 5, 3) in camera coordinates
    pts = np.einsum("mij,mkj->mki", poses[:, :3, :3], cam) + poses[:, None, :3, 3]
    apex = poses[:, None, :3, 3]
    return np.concatenate([apex if k == "apex" else pts[:, k : k + 1] for k in _FRUSTUM_PATH], axis=1)


def error_colors(relative_errors: np.ndarray) -> np.ndarray:
    """(M,) errors as fractions of the reference spread -> (M, 3) uint8: green, yellow, red on a log scale over
    ERROR_COLOR_RANGE (non-finite: red)."""
    e = np.asarray(relative_errors, dtype=np.float64)
    lo, hi = np.log10(ERROR_COLOR_RANGE[0]), np.log10(ERROR_COLOR_RANGE[1])
    with np.errstate(divide="ignore", invalid="ignore"):
        x = (np.log10(np.maximum(e, 1e-12)) - lo) / (hi - lo)
    x = np.where(np.isfinite(x), np.clip(x, 0.0, 1.0), 1.0)
    green, yellow, red = np.array([40, 200, 60.0]), np.array([240, 210, 40.0]), np.array([230, 40, 40.0])
    lower = green + (yellow - green) * np.clip(2 * x, 0, 1)[:, None]
    upper = yellow + (red - yellow) * np.clip(2 * x - 1, 0, 1)[:, None]
    return np.where((x <= 0.5)[:, None], lower, upper).round().astype(np.uint8)


def colors_from_tracks(n_points: int, tracks: np.ndarray | None, images: list[np.ndarray]) -> np.ndarray | None:
    """Point colours (n_points, 3) uint8 sampled from the images at each point's first observation.

    tracks: (T, 4) rows (point index, image index, u, v) in pixels (MethodResult.tracks), or None. Points without an
    observation are grey; None when there are no tracks."""
    if tracks is None or n_points == 0:
        return None
    t = np.asarray(tracks, dtype=np.float64).reshape(-1, 4)
    t = t[np.isfinite(t).all(axis=1)]
    if len(t) == 0:
        return None
    colors = np.full((n_points, 3), 128, np.uint8)
    point = t[:, 0].astype(np.int64)
    keep = (point >= 0) & (point < n_points)
    t, point = t[keep], point[keep]
    _, first = np.unique(point, return_index=True)  # one observation per point
    for p, i, u, v in t[first]:
        image = np.asarray(images[int(i)]) if 0 <= int(i) < len(images) else None
        if image is None:
            continue
        h, w = image.shape[:2]
        x, y = int(np.clip(round(u), 0, w - 1)), int(np.clip(round(v), 0, h - 1))
        pixel = image[y, x]
        colors[int(p)] = _as_rgb_uint8(np.asarray(pixel).reshape(1, 1, -1))[0, 0]
    return colors


def points_near_cameras(points: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(M,) bool: finite points within POINT_RADIUS_MEDIANS x their median distance from the cameras' centre, or
    within three camera spreads of it (a scene that surrounds the cameras). Drops the far outliers that would
    otherwise set the 3D view's bounds."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    finite = np.isfinite(pts).all(axis=1)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    c = c[np.isfinite(c).all(axis=1)]
    if not finite.any() or len(c) == 0:
        return finite
    d = np.linalg.norm(pts - c.mean(axis=0), axis=1)
    radius = max(POINT_RADIUS_MEDIANS * float(np.median(d[finite])), 3.0 * camera_spread(c))
    return finite & (d <= radius)


def view_eye(world_from_cam: np.ndarray, distance_spreads: float = 3.5, look_ahead: bool = True) -> dict | None:
    """Where the comparison view's eye starts, from the reference cameras (N, 4, 4): a dict of position,
    look_target and eye_up (world coordinates), or None for fewer than 2 finite cameras.

    Up is the cameras' mean image-up direction (-y of the OpenCV camera), so Blender's z-up world stands upright
    too. Forward-facing captures (the cameras look one way) are seen from behind, above and beside the cameras;
    rings and orbits from above at an angle. The eye is `distance_spreads` RMS camera spreads from its target: enough
    to frame the cameras with their frusta in a wide view (the own-frame view, narrower, takes 5). look_ahead: a
    forward-facing capture's eye looks one spread past the cameras, into the scene (the own-frame view, which
    frames the cameras alone, looks at their centre)."""
    poses = np.asarray(world_from_cam, dtype=np.float64).reshape(-1, 4, 4)
    poses = poses[np.isfinite(poses).all(axis=(1, 2))]  # (0, 4, 4) too: a run that registered nothing
    if len(poses) < 2:
        return None
    centres = poses[:, :3, 3]
    centre = centres.mean(axis=0)
    spread = camera_spread(centres)
    if spread < 1e-9:
        return None
    up = -poses[:, :3, 1].mean(axis=0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-6 else np.array([0.0, -1.0, 0.0])
    forward = poses[:, :3, 2].mean(axis=0)
    forward = forward - up * float(forward @ up)  # horizontal part: a dome of cameras looking down has little
    facing = float(np.linalg.norm(forward))
    if facing < 1e-6:
        forward = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward)
    side = np.cross(forward, up)
    distance = distance_spreads * spread
    if facing > 0.5:  # forward-facing: behind, above and beside the cameras, looking a little past them
        direction = -0.7 * forward + 0.55 * up + 0.45 * side
        target = centre + forward * spread if look_ahead else centre
    else:  # a ring or an orbit: from above at ~50 degrees, closer (the cameras spread across the whole view)
        direction = -0.6 * forward + 0.8 * up
        target = centre
        distance *= 0.8
    direction /= np.linalg.norm(direction)
    return {"position": target + direction * distance, "look_target": target, "eye_up": up}


# --------------------------------------------------------------------------------------------------
# Reading recordings back (tests, tools)


def read_rrd_rows(path: str | Path) -> dict[str, dict[str, int]]:
    """Rows per entity in a .rrd, for tests: {entity: {"static": n, "<timeline>": n, ...}}.

    Entity paths without the leading '/' ("world/gt/cam_0"). A temporal row counts once for every timeline it is
    on. Uses `rerun.chunk.RrdReader(path).stream()`, which also reads files without a footer (interrupted runs).
    Rerun's own bookkeeping entities (`__properties`, ...) are left out.
    """
    import warnings

    from rerun.chunk import RrdReader

    rows: dict[str, dict[str, int]] = {}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")  # expected for partial files
        reader = RrdReader(str(path))
        for chunk in reader.stream():
            entity = chunk.entity_path.lstrip("/")
            if entity.startswith("__"):
                continue
            counts = rows.setdefault(entity, {})
            if chunk.is_static:
                counts["static"] = counts.get("static", 0) + chunk.num_rows
            for timeline in chunk.timeline_names:
                counts[timeline] = counts.get(timeline, 0) + chunk.num_rows
    return rows


def repair_rrd(src: str | Path, dst: str | Path) -> int:
    """Rewrite the readable part of a truncated .rrd (a run killed mid-write) to `dst`; returns the chunks kept.

    Runs `python -m rerun_cli rrd merge --continue-on-error` (the Rerun CLI shipped in rerun-sdk) into a temporary
    file beside `dst`, which becomes `dst` only if it holds at least one chunk. A missing file, or input with no
    readable message (garbage, empty), is refused with one HarnessError line and nothing is written.
    """
    import os
    import tempfile

    from harness.core.errors import HarnessError

    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise HarnessError(f"{src}: no such recording")
    fd, tmp = tempfile.mkstemp(dir=dst.parent, prefix=f".{dst.name}.", suffix=".rrd")
    os.close(fd)
    try:
        cmd = [sys.executable, "-m", "rerun_cli", "rrd", "merge", "--continue-on-error", "-o", tmp, str(src)]
        result = subprocess.run(cmd, capture_output=True, text=True)
        n_chunks = 0
        if result.returncode == 0 and Path(tmp).stat().st_size > 0:
            try:
                n_chunks = sum(1 for _ in _stream_chunks(Path(tmp)))
            except Exception:  # noqa: BLE001 - nothing readable came out
                n_chunks = 0
        if n_chunks == 0:
            detail = (result.stderr.strip().splitlines() or ["no readable message"])[-1][:200]
            raise HarnessError(f"{src}: not a readable Rerun recording ({detail}); nothing written")
        os.replace(tmp, dst)
        return n_chunks
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _stream_chunks(path: Path):
    """Chunks of a .rrd, also of one without a footer, up to its last complete message."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*no footer.*")
        yield from RrdReader(str(path)).stream()


# --------------------------------------------------------------------------------------------------
# The recorder


class Recorder:
    """Logs one run of one method to a .rrd file in the shared layout (see the module docstring).

    path:          the .rrd to write (parent folders are created), or None to discard everything cheaply.
    method:        method name, used as the namespace `world/<method>/...`, `raw/<method>/...` (must not be "gt").
    recording_id:  Rerun recording id; runs given the same id overlay when their files are opened together
                   (benches). Default: a fresh uuid4.
    overlay:       also namespace the 2D/metric entities by method (see module docstring); for benches.
    blueprint:     send the default blueprint (comparison view, own-frame view, 2D tabs, metrics, scores).

    Poses are `world_from_cam` (4, 4) float64, OpenCV axes; K (3, 3) in pixels; sizes are (width, height).
    Use as a context manager or call `close()`; both are safe to repeat.
    """

    def __init__(
        self,
        path: str | Path | None,
        *,
        method: str,
        recording_id: str | None = None,
        overlay: bool = False,
        blueprint: bool = True,
    ) -> None:
        self.path = None if path is None else Path(path)
        self.method = entity_part(method)
        if self.method == "gt":
            raise ValueError("Recorder: method name 'gt' is reserved for the reference cameras")
        self.recording_id = str(recording_id) if recording_id is not None else str(uuid.uuid4())
        self.overlay = overlay
        self._blueprint = blueprint
        self._stream: Any = None
        self._rr: Any = None
        # the reference, from log_scene (the recorder is the runner's: it draws the comparison, never scores)
        self._reference: np.ndarray | None = None
        self._gt_plane_distance: float | None = None
        self._gt_spread = 0.0
        self._ordered = False
        self._eye: dict | None = None  # the comparison view's eye (from the reference)
        self._raw_eye: dict | None = None  # the own-frame view's (from the final estimate)
        self._seen: set[str] = set()
        self._drawn: set[str] = set()  # temporal drawings (cameras, trajectories, error segments) now shown
        self._views: dict[str, list[str]] = {}  # blueprint tab -> 2D view origins, in first-logged order
        self._views3d: dict[str, list[str]] = {}  # tab -> origins of extra 3D views (the relative-pose view)
        self._time: set[str] = set()  # timelines set so far (set_time is sticky)
        self._data_timelines: set[str] = set()  # timelines something temporal was logged on
        # log_scalar names (without metrics/ and the overlay's method), in first-logged order -> their timelines
        self._metric_names: dict[str, set[str]] = {}
        self._camera_timelines: set[str] = set()  # timelines the method's own log_cameras calls were on
        self._has_documents = False
        if self.path is None:
            return

        import rerun as rr  # lazy: `harness --help` and path=None runs never import the SDK

        self._rr = rr
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = rr.RecordingStream(application_id=APPLICATION_ID, recording_id=self.recording_id)
        # Attach the file sink before logging anything: data logged earlier would only reach a memory buffer.
        self._stream.save(self.path)
        self._stream.log("world", rr.ViewCoordinates.RDF, static=True)
        self._stream.log("raw", rr.ViewCoordinates.RDF, static=True)

    # --- lifetime -------------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True while this recorder writes a file (path given and not closed)."""
        return self._stream is not None

    def flush(self) -> None:
        """Block until everything logged so far is in the file (readable without close, no footer yet); RuntimeError
        after FLUSH_TIMEOUT_S."""
        if self._stream is not None:
            self._stream.flush(timeout_sec=FLUSH_TIMEOUT_S)

    def close(self) -> None:
        """Send the final blueprint, flush, write the footer and release the file. Idempotent.

        Raises RuntimeError when the flush fails or does not finish within FLUSH_TIMEOUT_S (a full disk: Rerun's
        file sink can stop acknowledging, and a flush without a limit then waits forever), or when the footer and
        release do not finish within DISCONNECT_TIMEOUT_S more (the helper thread doing them is left behind)."""
        if self._stream is None:
            return
        stream, self._stream = self._stream, None
        failures: list[BaseException] = []

        def finish() -> None:
            try:
                if self._blueprint:
                    self._send_blueprint(stream)
                stream.flush(timeout_sec=FLUSH_TIMEOUT_S)
            except BaseException as exc:  # handed to the caller's thread below
                failures.append(exc)
            finally:
                # disconnect() finalises file sinks (writes the RRD footer) and closes the file.
                stream.disconnect()

        # a daemon thread: one stuck in Rerun's disconnect must not keep the process alive
        worker = threading.Thread(target=finish, name="recording-close", daemon=True)
        worker.start()
        worker.join(FLUSH_TIMEOUT_S + DISCONNECT_TIMEOUT_S)
        if worker.is_alive():
            raise RuntimeError(f"Rerun did not finish the recording within {FLUSH_TIMEOUT_S + DISCONNECT_TIMEOUT_S:.0f}"
                               " s (its file sink stopped: a full disk?)")
        if failures:
            raise failures[0]

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- time -----------------------------------------------------------------------------------

    def set_frame(self, i: int) -> None:
        """Set the `frame` timeline (image index or registration order) for what is logged next."""
        if self._stream is not None:
            self._time.add("frame")
            self._stream.set_time("frame", sequence=int(i))

    def set_step(self, s: int) -> None:
        """Set the `step` timeline (optimiser iteration) for what is logged next."""
        if self._stream is not None:
            self._time.add("step")
            self._stream.set_time("step", sequence=int(s))

    def _log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        """Every log goes through here, so the blueprint knows which timelines hold data."""
        if not static:
            self._data_timelines |= self._time
        self._stream.log(entity, *archetypes, static=static)

    # --- 3D -------------------------------------------------------------------------------------

    def log_scene(self, scene: Any) -> None:
        """Log a harness.core.scene.Scene: reference cameras, trajectory (sequences only) and points if any, and the
        input images, all static. Keeps the reference poses for the comparison view (see log_cameras)."""
        if self._stream is None:
            return
        rr = self._rr
        self._ordered = is_ordered(getattr(scene, "provenance", None))
        if scene.world_from_cam is not None:
            poses = np.asarray(scene.world_from_cam, dtype=np.float64)
            centres = poses[:, :3, 3]
            self._reference = poses
            self._gt_spread = camera_spread(centres)
            self._gt_plane_distance = plane_distance_for(centres)
            self._eye = view_eye(poses)
            for i in range(scene.n_images):
                if np.isfinite(poses[i]).all():
                    self.log_camera_at(f"world/gt/cam_{i}", poses[i], scene.K[i], scene.image_size(i),
                                       self._gt_plane_distance, GT_COLOR, static=True)
            finite = np.isfinite(centres).all(axis=1)
            if self._ordered and finite.sum() >= 2:
                self._log("world/gt/trajectory", rr.LineStrips3D([centres[finite]], colors=[GT_COLOR]), static=True)
        if getattr(scene, "points", None) is not None and len(scene.points):
            self._log("world/gt/points", rr.Points3D(np.asarray(scene.points), colors=[GT_COLOR]), static=True)
        for i, image in enumerate(scene.images):
            self._log(f"images/{i}", _encoded(rr, image), static=True)
            self._add_view("images", f"images/{i}")
        self._send_blueprint()

    def log_cameras(
        self,
        world_from_cam: np.ndarray,
        K: np.ndarray,
        sizes_wh: Iterable[tuple[int, int]],
        registered: np.ndarray | None = None,
        *,
        image_plane_distance: float | None = None,
    ) -> None:
        """Log the current estimate at the current time: its cameras in the method's frame (`raw/<method>`) and,
        when the scene's reference is known (log_scene) and >= 3 images are registered, Sim(3)-aligned onto the
        reference with the error segments (`world/<method>/aligned`).

        world_from_cam: (N, 4, 4); K: (N, 3, 3) or (3, 3) shared; sizes_wh: N (width, height); registered: (N,)
        bool (default: poses that are finite). Each call replaces the whole estimate (unregistered cameras vanish).
        image_plane_distance: frustum depth in the method's frame (default: from its camera spread).
        """
        if self._stream is None:
            return
        self._camera_timelines |= self._time
        self._log_estimate(world_from_cam, K, list(sizes_wh), registered, image_plane_distance)

    def _log_estimate(self, world_from_cam: np.ndarray, K: np.ndarray, sizes: list, registered: np.ndarray | None,
                      image_plane_distance: float | None = None, sim3: tuple | None = None) -> None:
        """Raw and aligned frusta, trajectories and error segments of one estimate (see log_cameras). sim3: the
        alignment (R, t, s) to use instead of fitting one to `registered` (a final estimate shown in parts)."""
        poses = np.asarray(world_from_cam, dtype=np.float64)
        n = len(poses)
        Ks = np.asarray(K, dtype=np.float64)
        Ks = np.broadcast_to(Ks, (n, 3, 3)) if Ks.ndim == 2 else Ks
        ok = np.isfinite(poses).reshape(n, -1).all(axis=1)
        if registered is not None:
            ok &= np.asarray(registered, dtype=bool)
        wh = np.asarray(sizes, dtype=np.float64).reshape(n, 2)
        depth = image_plane_distance or plane_distance_for(poses[ok, :3, 3], default=self._gt_plane_distance or 1.0)
        self._log_frusta(f"raw/{self.method}", poses, Ks, wh, ok, depth)
        if self._reference is None or len(self._reference) != n:
            return
        base = f"world/{self.method}/aligned"
        both = ok & np.isfinite(self._reference).reshape(n, -1).all(axis=1)
        if sim3 is None and both.sum() >= 3:
            from harness.core.metrics import align_sim3

            try:
                sim3 = align_sim3(poses, self._reference, both)
            except (ValueError, np.linalg.LinAlgError):  # degenerate (all centres on one point)
                sim3 = None
        if sim3 is None:  # too few cameras to align: the comparison shows none of this estimate
            for part in ("cameras", "trajectory", "errors"):
                self._clear(f"{base}/{part}")
            return
        from harness.core.geometry import apply_sim3_to_poses

        aligned = apply_sim3_to_poses(np.where(np.isfinite(poses), poses, 0.0), *sim3)
        # a little deeper than the reference's: where the estimate is right, both frusta stay visible, nested
        self._log_frusta(base, aligned, Ks, wh, both, ALIGNED_FRUSTUM_SCALE * (self._gt_plane_distance or depth))
        if both.any():
            ref_c, est_c = self._reference[both, :3, 3], aligned[both, :3, 3]
            rel = np.linalg.norm(est_c - ref_c, axis=1) / max(self._gt_spread, 1e-12)
            self._draw(f"{base}/errors", self._rr.LineStrips3D(np.stack([ref_c, est_c], axis=1),
                                                              colors=error_colors(rel),
                                                              radii=self._rr.components.Radius.ui_points(2.5)))
        else:
            self._clear(f"{base}/errors")

    def _log_frusta(self, base: str, poses: np.ndarray, K: np.ndarray, wh: np.ndarray, ok: np.ndarray,
                    depth: float) -> None:
        """`base`/cameras (one frustum strip per camera in `ok`) and `base`/trajectory (sequences, >= 2 cameras)."""
        rr = self._rr
        color = method_color(self.method)
        if ok.any():
            strips = frustum_strips(poses[ok], K[ok], wh[ok], depth)
            self._draw(f"{base}/cameras", rr.LineStrips3D(strips, colors=[color],
                                                          radii=rr.components.Radius.ui_points(1.5)))
        else:
            self._clear(f"{base}/cameras")
        if self._ordered and ok.sum() >= 2:
            self._draw(f"{base}/trajectory", rr.LineStrips3D([poses[ok, :3, 3]], colors=[color]))
        else:
            self._clear(f"{base}/trajectory")

    def _draw(self, entity: str, archetype: Any) -> None:
        """Log a temporal drawing at `entity` and remember it (so that `_clear` knows there is one to clear)."""
        self._drawn.add(entity)
        self._log(entity, archetype)

    def _clear(self, entity: str) -> None:
        """Clear `entity` from the current time on, if something was drawn there (a Clear of nothing costs a chunk)."""
        if entity in self._drawn:
            self._drawn.discard(entity)
            self._log(entity, self._rr.Clear(recursive=False))

    def log_comparison(self, scene: Any, result: Any) -> None:
        """The final estimate (a harness.core.method.MethodResult) in both 3D views, after scoring (the runner).

        A run that logged no camera along `frame` (colmap, glomap, the NeRF family) gets its final estimate logged
        along `frame` in image order (at most MAX_FRAME_ROWS rows), so every run can be scrubbed along `frame`.
        The points go to the method's frame and, Sim(3)-aligned (align_sim3 over the registered images, the
        alignment of ate_rel) and within a robust radius of the cameras, to the comparison; in the colours the
        method gave them (point_colors), else sampled from the images at their tracks (MethodResult.tracks), else
        in the method's colour."""
        if self._stream is None:
            return
        rr = self._rr
        poses = np.asarray(result.world_from_cam, dtype=np.float64)
        registered = np.asarray(result.registered, dtype=bool) & np.isfinite(poses).reshape(len(poses), -1).all(1)
        sizes = [scene.image_size(i) for i in range(scene.n_images)]
        K = result.K if result.K is not None else scene.K
        self._raw_eye = view_eye(poses[registered], distance_spreads=RAW_VIEW_SPREADS, look_ahead=False)
        sim3 = None
        if self._reference is not None and registered.sum() >= 3:
            from harness.core.metrics import align_sim3

            try:
                sim3 = align_sim3(poses, self._reference, registered)
            except (ValueError, np.linalg.LinAlgError):
                sim3 = None
        if "frame" not in self._camera_timelines and registered.any():
            order = np.flatnonzero(registered)
            ranks = np.unique(np.linspace(0, len(order) - 1, min(len(order), MAX_FRAME_ROWS)).round().astype(int))
            for k in ranks:
                self.set_frame(int(k))
                upto = np.zeros(len(poses), bool)
                upto[order[: k + 1]] = True
                self._log_estimate(poses, K, sizes, upto, sim3=sim3)
        else:
            self._log_estimate(poses, K, sizes, registered, sim3=sim3)
        if result.points is None or len(result.points) == 0:
            return
        points = np.asarray(result.points, dtype=np.float64).reshape(-1, 3)
        colors = result.point_colors
        if colors is None:
            colors = colors_from_tracks(len(points), getattr(result, "tracks", None), scene.images)
        self.log_points(points, colors)
        if sim3 is not None:
            R, t, s = sim3
            aligned = s * points @ R.T + t
            keep = points_near_cameras(aligned, self._reference[registered, :3, 3])
            cols = [method_color(self.method)] if colors is None else np.asarray(colors, np.uint8).reshape(-1, 3)[keep]
            self._log(f"world/{self.method}/aligned/points", rr.Points3D(aligned[keep], colors=cols))

    def log_points(self, points: np.ndarray, colors: np.ndarray | None = None, name: str = "points") -> None:
        """Log 3D points (M, 3) in the method's frame with optional (M, 3) uint8 RGB colours at
        `raw/<method>/<name>`, current time."""
        if self._stream is None:
            return
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        keep = np.isfinite(pts).all(axis=1)
        cols = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)[keep]
        self._log(f"raw/{self.method}/{entity_part(name)}", self._rr.Points3D(pts[keep], colors=cols))

    def log_camera_at(
        self,
        entity: str,
        world_from_cam: np.ndarray,
        K: np.ndarray,
        size_wh: tuple[int, int],
        plane_distance: float,
        color: tuple[int, int, int],
        static: bool = False,
    ) -> None:
        """A camera at `entity` (not namespaced): Transform3D (world_from_cam, parent-from-child) and Pinhole with
        frustum depth `plane_distance`, in `color`, at the current time (or static)."""
        if self._stream is None:
            return
        rr = self._rr
        w, h = size_wh
        self._log(
            entity,
            # world_from_cam maps camera coordinates into the parent (world) frame: parent-from-child.
            rr.Transform3D(
                translation=world_from_cam[:3, 3],
                mat3x3=world_from_cam[:3, :3],
                relation=rr.TransformRelation.ParentFromChild,
            ),
            rr.Pinhole(
                image_from_camera=np.asarray(K, dtype=np.float64),
                resolution=[float(w), float(h)],
                camera_xyz=rr.ViewCoordinates.RDF,
                image_plane_distance=float(plane_distance),
                color=color,
                line_width=rr.components.Radius.ui_points(1.5) if static else rr.components.Radius.ui_points(2.0),
            ),
            # no axis triad at each camera: with tens of cameras the triads hide the frusta and error segments
            rr.TransformAxes3D(0.0),
            static=static,
        )

    # --- 2D -------------------------------------------------------------------------------------

    def log_image(self, entity: str, image: np.ndarray, jpeg: bool = True, *, tab: str | None = None,
                  opacity: float | None = None, draw_order: float | None = None, view: bool = True,
                  static: bool = False, namespace: bool = True) -> None:
        """Log an image at `entity` (e.g. "render/<view>/rgb") at the current time.

        image: (H, W, 3) / (H, W, 4) / (H, W) uint8, or float in [0, 1]. jpeg=True stores a JPEG (quality 85),
        jpeg=False the raw pixels (exact, ~30x larger). The entity gets a 2D view in tab `tab` (default: the
        entity's first part) unless view=False (an image drawn under another one, as flow over its source image).
        opacity, draw_order: Rerun's, for layered images. namespace=False: `entity` is already namespaced.
        """
        if self._stream is None:
            return
        entity = self._namespaced(entity) if namespace else entity
        style = {k: v for k, v in (("opacity", opacity), ("draw_order", draw_order)) if v is not None}
        if jpeg:
            archetype = self._rr.EncodedImage(contents=encode_jpeg(image), media_type="image/jpeg", **style)
        else:
            archetype = self._rr.Image(_as_rgb_uint8(image, allow_grey=True), **style)
        self._log(entity, archetype, static=static)
        if view:
            self._add_view(tab or entity.split("/")[0], entity)

    def log_depth(self, entity: str, depth: np.ndarray, meter: float = 1.0) -> None:
        """Log a depth image (H, W) float at `entity` at the current time; non-finite depths become 0 (= no data).

        The colour map spans the 2nd to 98th percentile of the positive depths (DEPTH_PERCENTILES), clamped outside:
        left to the viewer it spans them all, and a few far pixels (a NeRF's background in NDC, out to the far
        bound) left fern's whole plant in one shade below a red patch."""
        if self._stream is None:
            return
        entity = self._namespaced(entity)
        d = np.asarray(depth, dtype=np.float32).squeeze()
        d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
        self._log(entity, self._rr.DepthImage(d, meter=meter, depth_range=depth_display_range(d)))
        self._add_view(entity.split("/")[0], entity)

    def log_keypoints(
        self, i: int, uv: np.ndarray, colors: np.ndarray | None = None, name: str = "keypoints"
    ) -> None:
        """Log 2D points uv (N, 2) pixels over image i at `images/<i>/<name>`, current time."""
        if self._stream is None:
            return
        entity = f"images/{int(i)}/{self.method}/{name}" if self.overlay else f"images/{int(i)}/{name}"
        cols = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        self._log(entity, self._rr.Points2D(np.asarray(uv, dtype=np.float32).reshape(-1, 2), colors=cols))

    # --- scalars and text -----------------------------------------------------------------------

    def log_scalar(self, name: str, value: float) -> None:
        """Log a scalar at `metrics/<name>` at the current time (name may contain '/': "loss/photo")."""
        if self._stream is None:
            return
        entity = f"metrics/{self.method}/{name}" if self.overlay else f"metrics/{name}"
        self._metric_names.setdefault(name, set()).update(self._time)
        self._log(entity, self._rr.Scalars(float(value)))

    def log_text(self, message: str, level: str = "INFO") -> None:
        """Log one line to the `log` TextLog at the current time (level: TRACE/DEBUG/INFO/WARN/ERROR/CRITICAL)."""
        if self._stream is None:
            return
        self._log("log", self._rr.TextLog(str(message), level=str(level).upper()))

    def log_config(self, config: dict) -> None:
        """Log the resolved config as a static markdown TextDocument at `config`."""
        if self._stream is None:
            return
        text = "```json\n" + json.dumps(config, indent=2, sort_keys=True, default=str) + "\n```\n"
        self._log("config", self._rr.TextDocument(text, media_type=self._rr.MediaType.MARKDOWN), static=True)
        self._has_documents = True

    def log_result_summary(self, metrics: dict) -> None:
        """Log the result metrics as a static markdown table at `summary` (and one `log` line)."""
        if self._stream is None:
            return
        lines = [f"## {self.method}", "", "| metric | value |", "|---|---|"]
        for key, value in metrics.items():
            shown = f"{value:.6g}" if isinstance(value, float) else ("–" if value is None else str(value))
            lines.append(f"| {key} | {shown} |")
        document = self._rr.TextDocument("\n".join(lines) + "\n", media_type=self._rr.MediaType.MARKDOWN)
        self._log(self._namespaced("summary"), document, static=True)
        self._has_documents = True
        self.log_text("result: " + ", ".join(f"{k}={v}" for k, v in metrics.items()))

    # --- blueprint ------------------------------------------------------------------------------

    def log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        """Log Rerun archetypes at `entity` as given (already namespaced by the caller, see `namespaced`).

        The escape hatch for the method families' own views (methods/<family>/visual.py)."""
        if self._stream is None:
            return
        self._log(entity, *archetypes, static=static)

    @property
    def color(self) -> tuple[int, int, int]:
        """This method's colour in every view."""
        return method_color(self.method)

    def first_time(self, key: str) -> bool:
        """True the first time `key` is asked about (static things logged once: a pair's canvas, a view's axes)."""
        if key in self._seen:
            return False
        self._seen.add(key)
        return True

    def namespaced(self, entity: str) -> str:
        """`entity` with the method inserted after its first part in benches (`flow/3_4` -> `flow/sfm/3_4`)."""
        return self._namespaced(entity)

    def add_view(self, tab: str, origin: str, kind: str = "2d") -> None:
        """Show `origin` in the layout: a 2D view in blueprint tab `tab`, or (kind="3d") a 3D view in tab `tab`."""
        if kind == "3d":
            if origin not in self._views3d.setdefault(tab, []):
                self._views3d[tab].append(origin)
        else:
            self._add_view(tab, origin)

    def _namespaced(self, entity: str) -> str:
        entity = entity.strip("/")
        if not self.overlay:
            return entity
        head, _, rest = entity.partition("/")
        return f"{head}/{self.method}/{rest}" if rest else f"{head}/{self.method}"

    def _add_view(self, tab: str, origin: str) -> None:
        # Views are collected here and sent with the blueprint in log_scene() and close(): each blueprint costs
        # ~50-100 KB in the file, so it is not re-sent whenever a view appears.
        origins = self._views.setdefault(tab, [])
        if origin not in origins:
            origins.append(origin)

    def timeline(self) -> str | None:
        """The timeline the viewer opens on: `step` when the method's cameras moved along step only (the NeRF
        family), else `frame` if it has data, else `step` if it has data, else None (nothing temporal yet)."""
        if "step" in self._camera_timelines and "frame" not in self._camera_timelines:
            return "step"
        for name in ("frame", "step"):
            if name in self._data_timelines:
                return name
        return None

    def build_blueprint(self) -> Any:
        """The default blueprint for what has been logged so far (rerun.blueprint.Blueprint).

        Left: the comparison (reference and aligned estimate; the method's own frame where there is no reference)
        above the scores and, when the chosen timeline has metrics, the probe's pose-error plots. Right: tabs with
        the method's own frame, the images and the families' views, the method's own metrics (one plot each), the
        log and the config. The time panel is bound to
        `timeline()` (never to a timeline without data)."""
        timeline = self.timeline()
        return comparison_blueprint([self.method], reference=self._reference is not None, eye=self._eye,
                                    raw_eyes={self.method: self._raw_eye},
                                    views=self._views, views3d=self._views3d, documents=self._has_documents,
                                    timeline=timeline,
                                    metrics=[n for n, tl in self._metric_names.items() if timeline in tl],
                                    overlay=self.overlay)

    def _send_blueprint(self, stream: Any = None) -> None:
        stream = stream or self._stream
        if stream is None or not self._blueprint:
            return
        stream.send_blueprint(self.build_blueprint(), make_active=True, make_default=True)


def _metric_grid(metrics: list[str], methods: list[str] | None, name: str) -> Any:
    """A grid of time-series views, one per scalar name: each metric on a y axis of its own (on one shared axis a
    translation error near 300 x100 at the start flattened a loss near 0.01 and every other curve to a line).
    methods: the overlay's method entity parts (one series per method in each plot), None for a single run."""
    import rerun as rr
    import rerun.blueprint as rrb

    # The whole run on the x axis. Left to the viewer (Rerun 0.41), a plot opens on about the last 1000 steps at
    # the time cursor (a 12000-step run showed 11000-12600); an independent axis with infinite bounds frames every
    # step (tests/test_snapshot.py::test_metrics_plot_frames_the_whole_run).
    whole_run = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
    views = []
    for metric in metrics:
        where = ({"origin": f"metrics/{metric}"} if methods is None else
                 {"origin": "metrics", "contents": [f"+ metrics/{m}/{metric}" for m in methods]})
        # an overlay's series are named by method (else the legend shows each entity path, cut short)
        series_names = None if methods is None else {f"metrics/{m}/{metric}": rr.SeriesLines(names=m)
                                                     for m in methods}
        views.append(rrb.TimeSeriesView(**where, name=metric, overrides=series_names,
                                        axis_x=rrb.TimeAxis(link="Independent", view_range=whole_run),
                                        # one series a plot: the title names it; the overlay's legend names methods
                                        plot_legend=rrb.PlotLegend(visible=methods is not None)))
    # in two rows beyond three plots: one row of five or more left no room for their names
    return rrb.Grid(contents=views, name=name, grid_columns=len(views) if len(views) <= 3 else -(-len(views) // 2))


DEPTH_PERCENTILES = (2.0, 98.0)


def depth_display_range(depth: np.ndarray) -> tuple[float, float] | None:
    """(lo, hi) for a depth image's colour map: DEPTH_PERCENTILES of its positive finite values; None (the
    viewer's own range) when fewer than two differ."""
    d = np.asarray(depth, np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size < 2:
        return None
    lo, hi = np.percentile(d, DEPTH_PERCENTILES)
    return (float(lo), float(hi)) if hi > lo else None


def _eye_controls(eye: dict | None) -> Any:
    import rerun.blueprint as rrb

    if eye is None:
        return None
    return rrb.EyeControls3D(position=eye["position"], look_target=eye["look_target"], eye_up=eye["eye_up"])


def _line_grid(eye: dict | None) -> Any:
    """The ground grid through the eye's target, perpendicular to its up (Rerun's default plane follows the view
    coordinates' up, which is not the scene's for a z-up world)."""
    import rerun as rr
    import rerun.blueprint as rrb

    if eye is None:
        return True
    up = np.asarray(eye["eye_up"], dtype=np.float64)
    return rrb.LineGrid3D(visible=True, plane=rr.components.Plane3D(
        normal=up, distance=-float(np.dot(up, eye["look_target"]))))


def comparison_blueprint(methods: list[str], *, reference: bool, eye: dict | None = None,
                         raw_eyes: dict[str, dict | None] | None = None,
                         views: dict[str, list[str]] | None = None, views3d: dict[str, list[str]] | None = None,
                         documents: bool = True, timeline: str | None = None, metrics: list[str] | None = None,
                         overlay: bool = False) -> Any:
    """The layout of one run (or of a bench's runs overlaid: several `methods`, overlay=True), see build_blueprint.

    eye: view_eye() of the reference cameras (None: the viewer frames the view itself); raw_eyes: per method, the
    view_eye() of its own-frame view (from its final estimate); views / views3d: 2D and
    extra 3D view origins per tab; documents: show config and summary; timeline: what the time panel binds to;
    metrics: the scalar names logged on that timeline (log_scalar's, e.g. "loss", "eval/barf_rot_deg"), one plot
    each: the probe's pose errors (eval/...) under the comparison, the method's own in a "metrics" tab (a single
    run without the probe has its own under the comparison; an overlay keeps them in the tab, its score tables
    filling that row)."""
    import rerun.blueprint as rrb

    names = [entity_part(m) for m in methods]
    raw_views = [rrb.Spatial3DView(origin=f"raw/{m}", name=f"{m}: own frame",
                                   eye_controls=_eye_controls((raw_eyes or {}).get(m)),
                                   line_grid=_line_grid((raw_eyes or {}).get(m))) for m in names]
    if reference:
        main = rrb.Spatial3DView(origin="world", name="reference (grey) vs " + ", ".join(names) + " (aligned)",
                                 eye_controls=_eye_controls(eye), line_grid=_line_grid(eye))
        side = list(raw_views)
    else:
        main, side = raw_views[0], raw_views[1:]
    summaries = [f"summary/{m}" for m in names] if overlay else ["summary"]
    scores = ([rrb.TextDocumentView(origin=o, name="scores" if len(summaries) == 1 else o) for o in summaries]
              if documents else [])
    below = [n for n in metrics or [] if n.startswith("eval/")]  # plotted under the comparison: the probe's
    in_tab = [n for n in metrics or [] if not n.startswith("eval/")]  # the method's own, in the metrics tab
    if not below and not overlay:
        # a single run without the probe: its own curves under the comparison (an overlay's scores fill that row)
        below, in_tab = in_tab, []
    bottom: list[Any] = list(scores)
    shares = None
    if below:
        grid = _metric_grid(below, names if overlay else None, "pose error" if in_tab else "metrics")
        # the methods' score tables side by side (in one container), then the plots; a table needs about a third
        # of the row, an overlay's three of them three fifths
        bottom = ([rrb.Horizontal(contents=scores)] if len(scores) > 1 else scores) + [grid]
        shares = [len(scores), 2] if scores else None
    left = rrb.Vertical(main, rrb.Horizontal(contents=bottom, column_shares=shares), row_shares=[3, 1]) if bottom else main
    tabs: list[Any] = list(side)
    for tab, origins in (views or {}).items():
        tabs.append(rrb.Grid(contents=[rrb.Spatial2DView(origin=o, name=o) for o in origins[:MAX_VIEWS_PER_TAB]],
                             name=tab))
    for tab, origins in (views3d or {}).items():
        tabs.append(rrb.Grid(contents=[rrb.Spatial3DView(origin=o, name=o) for o in origins], name=tab))
    if in_tab:
        tabs.append(_metric_grid(in_tab, names if overlay else None, "metrics"))
    tabs.append(rrb.TextLogView(origin="log", name="log"))
    if documents:
        tabs.append(rrb.TextDocumentView(origin="config", name="config"))
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Tabs(contents=tabs), column_shares=[3, 2]),
        # collapsed: the time controls and the timeline's scrubber, without the streams list (room for the views)
        rrb.TimePanel(timeline=timeline, state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def _encoded(rr: Any, image: np.ndarray) -> Any:
    return rr.EncodedImage(contents=encode_jpeg(image), media_type="image/jpeg")
