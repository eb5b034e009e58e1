"""Rerun recordings of a run: one entity layout for every method (DESIGN.md "Recording layout").

A `Recorder` wraps one explicit `rerun.RecordingStream` (never the global stream, never a viewer) that
streams to a .rrd file as it goes. `Recorder(None, ...)` is a no-op on every call, so methods can log
unconditionally.

Layout (entity paths; `<m>` is the method name):

    world                         ViewCoordinates.RDF, static (world axes follow the OpenCV camera convention)
    world/gt/cam_<i>              reference camera: Transform3D (parent-from-child = world_from_cam) + Pinhole, static
    world/gt/trajectory           LineStrips3D through the reference camera centres, static
    world/<m>/cam_<i>             estimated camera at the current time (frame/step)
    world/<m>/trajectory          LineStrips3D through the registered estimated centres, current time
    world/<m>/<name>              Points3D (default name "points"), current time
    images/<i>                    input image, JPEG (EncodedImage), static
    images/<i>/<name>             Points2D overlay (keypoints), current time
    matches/<i>_<j>               side-by-side image i | j, JPEG, static (logged once per pair)
    matches/<i>_<j>/<stage>       LineStrips2D i -> j (green inliers, red outliers, yellow if unknown)
    flow/<i>_<j>                  flow as an HSV colour JPEG (hue = direction, value = magnitude)
    flow/<i>_<j>/arrows           Arrows2D on a coarse grid;  flow/<i>_<j>/image: optional source image
    render/...                    whatever `log_image` / `log_depth` get (JPEG or raw Image, DepthImage)
    metrics/<name>                Scalars at the current time
    log                           TextLog
    config                        TextDocument (markdown JSON), static
    summary                       TextDocument with the result metrics, static

With `overlay=True` (benches) the per-method 2D entities get the method inserted so that several runs written
with one recording id do not collide: metrics/<m>/<name>, images/<i>/<m>/<name>, matches/<m>/<i>_<j>/...,
flow/<m>/<i>_<j>, and `log_image`/`log_depth` entities become `<first>/<m>/<rest>` (render/<m>/<view>/rgb).
The input images and world/gt stay shared (they are identical across runs).

Timelines: `frame` (image index / registration order) and `step` (optimiser iteration), both sequences, set with
`set_frame` / `set_step` and sticky until changed. Rerun also adds its own `log_time` timeline. Rerun keeps the
current time per thread: log from the thread that called set_frame/set_step.

Saving: `RecordingStream.save(path)` is called before anything is logged, so the SDK's file sink streams each
batch (micro-batches of ~200 ms) straight to the final path; there is no temporary file. After `flush()` the file
on disk holds complete messages and `rerun.chunk.RrdReader(path).stream()` reads it (tested), without a footer.
`close()` (or leaving the `with` block, also on KeyboardInterrupt) flushes and writes the footer/manifest, after
which `RrdReader(path).store()` works too. A process killed in the middle of a write can leave a truncated last
message: the viewer and `rerun rrd print` still read everything before it, RrdReader refuses the file, and
`repair_rrd(src, dst)` rewrites the readable part.

Blueprint: sent with `send_blueprint(..., make_active=True, make_default=True)` at the end of `log_scene()` (so an
interrupted run opens with the 3D view, image grid and metrics) and again in `close()` with every view logged by
then (flow/matches/render tabs); the viewer uses the last one. Each costs ~50-100 KB of file.

Rerun stores float32: numbers read back from a .rrd are for looking at; metrics come from the .npz.

rerun 0.41 calls used: RecordingStream(application_id=, recording_id=), .save(path), .set_time(name, sequence=),
.log(path, archetype, static=), .send_blueprint(blueprint, make_active=True, make_default=True), .flush(),
.disconnect(); archetypes ViewCoordinates.RDF, Transform3D(translation=, mat3x3=,
relation=TransformRelation.ParentFromChild), Pinhole(image_from_camera=, resolution=, camera_xyz=,
image_plane_distance=, color=, line_width=), LineStrips3D, Points3D, EncodedImage(contents=, media_type=), Image,
DepthImage(meter=), Points2D, LineStrips2D, Arrows2D(origins=, vectors=), Scalars, TextLog(level=),
TextDocument(media_type=), Clear(recursive=False); rerun.blueprint Blueprint/Horizontal/Vertical/Tabs/Grid/
Spatial3DView/Spatial2DView/TimeSeriesView/TextLogView/TextDocumentView/TimePanel(timeline=).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import uuid
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

APPLICATION_ID = "pose-harness"
JPEG_QUALITY = 85
# At most this many 2D views per blueprint tab (a 190-pair flow run would otherwise open 190 views).
MAX_VIEWS_PER_TAB = 24

GT_COLOR = (150, 150, 150)
_METHOD_PALETTE = [
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207),
]  # fmt: skip

_ENTITY_PART = re.compile(r"[^A-Za-z0-9_\-.]")


def method_color(method: str) -> tuple[int, int, int]:
    """A fixed colour per method name (stable across processes, unlike hash())."""
    return _METHOD_PALETTE[sum(method.encode()) % len(_METHOD_PALETTE)]


def entity_part(name: str) -> str:
    """`name` made safe as one entity-path component (anything but [A-Za-z0-9_-.] becomes '_')."""
    return _ENTITY_PART.sub("_", str(name)) or "_"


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


def plane_distance_for(centres: np.ndarray, default: float = 1.0) -> float:
    """Frustum depth for drawing cameras: 15% of the RMS spread of the camera centres (N, 3) about their mean.

    Keeps frusta visible but not overlapping whatever the scene's units. `default` for < 2 distinct centres.
    """
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    c = c[np.isfinite(c).all(axis=1)]
    if len(c) < 2:
        return default
    spread = float(np.sqrt(np.mean(np.sum((c - c.mean(axis=0)) ** 2, axis=1))))
    return 0.15 * spread if spread > 1e-9 else default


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
    method:        method name, used as the namespace `world/<method>/...` (must not be "gt").
    recording_id:  Rerun recording id; runs given the same id overlay when their files are opened together
                   (benches). Default: a fresh uuid4.
    overlay:       also namespace the 2D/metric entities by method (see module docstring); for benches.
    blueprint:     send the default blueprint (3D view, image/flow/matches/render tabs, metrics time series).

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
        self._gt_plane_distance: float | None = None
        self._est_plane_distance: float | None = None
        self._logged_cams: set[int] = set()
        self._logged_named: dict[str, set[int]] = {}
        self._seen: set[str] = set()
        self._views: dict[str, list[str]] = {}  # blueprint tab -> 2D view origins, in first-logged order
        self._views3d: dict[str, list[str]] = {}  # tab -> origins of extra 3D views (the relative-pose view)
        self._used_step = False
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

    # --- lifetime -------------------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        """True while this recorder writes a file (path given and not closed)."""
        return self._stream is not None

    def flush(self) -> None:
        """Block until everything logged so far is in the file (readable without close, no footer yet)."""
        if self._stream is not None:
            self._stream.flush()

    def close(self) -> None:
        """Send the final blueprint, flush, write the footer and release the file. Idempotent."""
        if self._stream is None:
            return
        stream, self._stream = self._stream, None
        try:
            if self._blueprint:
                self._send_blueprint(stream)
            stream.flush()
        finally:
            # disconnect() finalises file sinks (writes the RRD footer) and closes the file.
            stream.disconnect()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- time -----------------------------------------------------------------------------------

    def set_frame(self, i: int) -> None:
        """Set the `frame` timeline (image index or registration order) for what is logged next."""
        if self._stream is not None:
            self._stream.set_time("frame", sequence=int(i))

    def set_step(self, s: int) -> None:
        """Set the `step` timeline (optimiser iteration) for what is logged next."""
        if self._stream is not None:
            self._used_step = True
            self._stream.set_time("step", sequence=int(s))

    # --- 3D -------------------------------------------------------------------------------------

    def log_scene(self, scene: Any) -> None:
        """Log a harness.core.scene.Scene: reference cameras + trajectory (if any) and the input images, all static."""
        if self._stream is None:
            return
        rr = self._rr
        if scene.world_from_cam is not None:
            poses = np.asarray(scene.world_from_cam, dtype=np.float64)
            centres = poses[:, :3, 3]
            self._gt_plane_distance = plane_distance_for(centres)
            for i in range(scene.n_images):
                self.log_camera_at(
                    f"world/gt/cam_{i}", poses[i], scene.K[i], scene.image_size(i),
                    self._gt_plane_distance, GT_COLOR, static=True,
                )  # fmt: skip
            finite = np.isfinite(centres).all(axis=1)
            if finite.sum() >= 2:
                self._stream.log(
                    "world/gt/trajectory", rr.LineStrips3D([centres[finite]], colors=[GT_COLOR]), static=True
                )
        if getattr(scene, "points", None) is not None and len(scene.points):
            self._stream.log("world/gt/points", rr.Points3D(np.asarray(scene.points), colors=[GT_COLOR]), static=True)
        for i, image in enumerate(scene.images):
            self._stream.log(f"images/{i}", _encoded(rr, image), static=True)
            self._add_view("images", f"images/{i}")
        self._send_blueprint()

    def log_camera(
        self,
        i: int,
        world_from_cam: np.ndarray,
        K: np.ndarray,
        size_wh: tuple[int, int],
        *,
        image_plane_distance: float | None = None,
    ) -> None:
        """Log estimated camera i at `world/<method>/cam_<i>` at the current time. Non-finite poses are skipped.

        image_plane_distance: frustum depth; default: from the last `log_cameras` spread, else the reference's.
        """
        if self._stream is None:
            return
        pose = np.asarray(world_from_cam, dtype=np.float64)
        if not np.isfinite(pose).all():
            return
        d = image_plane_distance or self._est_plane_distance or self._gt_plane_distance or 1.0
        self.log_camera_at(f"world/{self.method}/cam_{int(i)}", pose, K, size_wh, d, method_color(self.method))
        self._logged_cams.add(int(i))

    def log_cameras(
        self,
        world_from_cam: np.ndarray,
        K: np.ndarray,
        sizes_wh: Iterable[tuple[int, int]],
        registered: np.ndarray | None = None,
        *,
        image_plane_distance: float | None = None,
        name: str | None = None,
    ) -> None:
        """Log all estimated cameras and `world/<method>/trajectory` at the current time.

        name: log under `world/<method>/<name>/` instead (the runner logs the final estimate aligned to the
        reference as `aligned`, beside the method's own-frame cameras).

        world_from_cam: (N, 4, 4); K: (N, 3, 3) or (3, 3) shared; sizes_wh: N (width, height);
        registered: (N,) bool (default: poses that are finite). Cameras logged before and now unregistered are
        cleared so the viewer does not keep showing a stale estimate.
        """
        if self._stream is None:
            return
        rr = self._rr
        poses = np.asarray(world_from_cam, dtype=np.float64)
        n = len(poses)
        Ks = np.asarray(K, dtype=np.float64)
        Ks = np.broadcast_to(Ks, (n, 3, 3)) if Ks.ndim == 2 else Ks
        sizes = list(sizes_wh)
        ok = np.isfinite(poses).reshape(n, -1).all(axis=1)
        if registered is not None:
            ok &= np.asarray(registered, dtype=bool)
        centres = poses[:, :3, 3]
        self._est_plane_distance = image_plane_distance or plane_distance_for(
            centres[ok], default=self._gt_plane_distance or 1.0
        )
        color = method_color(self.method)
        base = f"world/{self.method}" if name is None else f"world/{self.method}/{entity_part(name)}"
        logged = self._logged_cams if name is None else self._logged_named.setdefault(base, set())
        for i in range(n):
            entity = f"{base}/cam_{i}"
            if ok[i]:
                self.log_camera_at(entity, poses[i], Ks[i], sizes[i], self._est_plane_distance, color)
                logged.add(i)
            elif i in logged:
                self._stream.log(entity, rr.Clear(recursive=False))
                logged.discard(i)
        if ok.sum() >= 2:
            self._stream.log(f"{base}/trajectory", rr.LineStrips3D([centres[ok]], colors=[color]))
        else:
            self._stream.log(f"{base}/trajectory", rr.Clear(recursive=False))

    def log_comparison(self, scene: Any, result: Any) -> None:
        """The final estimate (a MethodResult) Sim(3)-aligned onto the scene's reference cameras, at
        `world/<method>/aligned`, so it overlays `world/gt`. Needs at least 3 registered images."""
        if self._stream is None or result.registered.sum() < 3:
            return
        from harness.core.geometry import apply_sim3_to_poses
        from harness.core.metrics import align_sim3

        R, t, s = align_sim3(result.world_from_cam, scene.world_from_cam, result.registered)
        aligned = apply_sim3_to_poses(result.world_from_cam, R, t, s)
        sizes = [scene.image_size(i) for i in range(scene.n_images)]
        K = result.K if result.K is not None else scene.K
        self.log_cameras(aligned, K, sizes, result.registered, name="aligned")

    def log_points(self, points: np.ndarray, colors: np.ndarray | None = None, name: str = "points") -> None:
        """Log 3D points (M, 3) with optional (M, 3) uint8 RGB colours at `world/<method>/<name>`, current time."""
        if self._stream is None:
            return
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        keep = np.isfinite(pts).all(axis=1)
        cols = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)[keep]
        self._stream.log(f"world/{self.method}/{name}", self._rr.Points3D(pts[keep], colors=cols))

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
        self._stream.log(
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
        self._stream.log(entity, archetype, static=static)
        if view:
            self._add_view(tab or entity.split("/")[0], entity)

    def log_depth(self, entity: str, depth: np.ndarray, meter: float = 1.0) -> None:
        """Log a depth image (H, W) float at `entity` at the current time; non-finite depths become 0 (= no data)."""
        if self._stream is None:
            return
        entity = self._namespaced(entity)
        d = np.asarray(depth, dtype=np.float32).squeeze()
        d = np.where(np.isfinite(d), d, 0.0).astype(np.float32)
        self._stream.log(entity, self._rr.DepthImage(d, meter=meter))
        self._add_view(entity.split("/")[0], entity)

    def log_keypoints(
        self, i: int, uv: np.ndarray, colors: np.ndarray | None = None, name: str = "keypoints"
    ) -> None:
        """Log 2D points uv (N, 2) pixels over image i at `images/<i>/<name>`, current time."""
        if self._stream is None:
            return
        entity = f"images/{int(i)}/{self.method}/{name}" if self.overlay else f"images/{int(i)}/{name}"
        cols = None if colors is None else np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
        self._stream.log(entity, self._rr.Points2D(np.asarray(uv, dtype=np.float32).reshape(-1, 2), colors=cols))

    # --- scalars and text -----------------------------------------------------------------------

    def log_scalar(self, name: str, value: float) -> None:
        """Log a scalar at `metrics/<name>` at the current time (name may contain '/': "loss/photo")."""
        if self._stream is None:
            return
        entity = f"metrics/{self.method}/{name}" if self.overlay else f"metrics/{name}"
        self._stream.log(entity, self._rr.Scalars(float(value)))

    def log_text(self, message: str, level: str = "INFO") -> None:
        """Log one line to the `log` TextLog at the current time (level: TRACE/DEBUG/INFO/WARN/ERROR/CRITICAL)."""
        if self._stream is None:
            return
        self._stream.log("log", self._rr.TextLog(str(message), level=str(level).upper()))

    def log_config(self, config: dict) -> None:
        """Log the resolved config as a static markdown TextDocument at `config`."""
        if self._stream is None:
            return
        text = "```json\n" + json.dumps(config, indent=2, sort_keys=True, default=str) + "\n```\n"
        self._stream.log("config", self._rr.TextDocument(text, media_type=self._rr.MediaType.MARKDOWN), static=True)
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
        self._stream.log("summary", document, static=True)
        self._has_documents = True
        self.log_text("result: " + ", ".join(f"{k}={v}" for k, v in metrics.items()))

    # --- blueprint ------------------------------------------------------------------------------

    def log(self, entity: str, *archetypes: Any, static: bool = False) -> None:
        """Log Rerun archetypes at `entity` as given (already namespaced by the caller, see `namespaced`).

        The escape hatch for the method families' own views (methods/<family>/visual.py)."""
        if self._stream is None:
            return
        self._stream.log(entity, *archetypes, static=static)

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

    def build_blueprint(self) -> Any:
        """The default blueprint for what has been logged so far (rerun.blueprint.Blueprint)."""
        import rerun.blueprint as rrb

        tabs = []
        for tab, origins in self._views.items():
            views = [rrb.Spatial2DView(origin=o, name=o) for o in origins[:MAX_VIEWS_PER_TAB]]
            tabs.append(rrb.Grid(contents=views, name=tab))
        for tab, origins in self._views3d.items():
            tabs.append(rrb.Grid(contents=[rrb.Spatial3DView(origin=o, name=o) for o in origins], name=tab))
        tabs.append(rrb.TextLogView(origin="log", name="log"))
        if self._has_documents:
            documents = [rrb.TextDocumentView(origin=o, name=o) for o in ("config", "summary")]
            tabs.append(rrb.Vertical(contents=documents, name="config"))
        left = rrb.Vertical(
            rrb.Spatial3DView(origin="world", name="world"),
            rrb.TimeSeriesView(origin="metrics", name="metrics"),
            row_shares=[3, 1],
        )
        return rrb.Blueprint(
            rrb.Horizontal(left, rrb.Tabs(contents=tabs), column_shares=[3, 2]),
            rrb.TimePanel(timeline="step" if self._used_step else "frame"),
        )

    def _send_blueprint(self, stream: Any = None) -> None:
        stream = stream or self._stream
        if stream is None or not self._blueprint:
            return
        stream.send_blueprint(self.build_blueprint(), make_active=True, make_default=True)


def _encoded(rr: Any, image: np.ndarray) -> Any:
    return rr.EncodedImage(contents=encode_jpeg(image), media_type="image/jpeg")
