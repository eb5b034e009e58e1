"""What a method may log, as an interface, and the one recorder that logs nothing.

Methods log through the generic calls below; the Rerun implementation is `harness.app.recording.Recorder`, built
by the runner. Per-family views (matches, flow, relative poses, renders) are functions in the method families
(`methods/<family>/visual.py`) written on top of these calls: `log` with a Rerun archetype and `add_view` to put
it in the layout. Every call is a no-op on `NullRecorder`, so code logs unconditionally; a visualiser that does
costly work first (encoding, sub-sampling) checks `recorder.enabled`.

Conventions: poses are `world_from_cam` (4, 4) float64 OpenCV axes; K (3, 3) pixels; sizes (width, height);
entities are paths such as "render/3/rgb" (the recorder namespaces them by method in benches, `namespaced`).
Timelines: `frame` (image index / registration order) and `step` (optimiser iteration), sticky until changed.
"""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class RecorderLike(Protocol):
    """The calls every recorder offers (see `harness.app.recording.Recorder` for the layout they write)."""

    method: str
    enabled: bool
    color: tuple[int, int, int]  # the method's colour in every view

    def set_frame(self, frame: int) -> None: ...
    def set_step(self, step: int) -> None: ...
    def log_cameras(self, world_from_cam: np.ndarray, K: np.ndarray, sizes: list[tuple[int, int]],
                    registered: np.ndarray | None = None, name: str | None = None) -> None: ...
    def log_camera_at(self, entity: str, world_from_cam: np.ndarray, K: np.ndarray, size_wh: tuple[int, int],
                   plane_distance: float, color: tuple[int, int, int]) -> None: ...
    def log_points(self, points: np.ndarray, colors: np.ndarray | None = None, name: str = "points") -> None: ...
    def log_image(self, entity: str, image: np.ndarray, jpeg: bool = True, **style: Any) -> None: ...  # tab, opacity, draw_order, view, static, namespace
    def log_depth(self, entity: str, depth: np.ndarray, meter: float = 1.0) -> None: ...
    def log_keypoints(self, i: int, uv: np.ndarray, colors: np.ndarray | None = None, name: str = "keypoints") -> None: ...
    def log_scalar(self, name: str, value: float) -> None: ...
    def log_text(self, message: str, level: str = "INFO") -> None: ...
    def log(self, entity: str, *archetypes: Any, static: bool = False) -> None: ...
    def namespaced(self, entity: str) -> str: ...
    def first_time(self, key: str) -> bool: ...
    def add_view(self, tab: str, origin: str, kind: str = "2d") -> None: ...


class NullRecorder:
    """A recorder that records nothing (no file, no Rerun import): for nested or unrecorded runs and tests."""

    enabled = False
    color = (128, 128, 128)

    def __init__(self, method: str = "method") -> None:
        self.method = method

    def set_frame(self, frame: int) -> None:
        pass

    def set_step(self, step: int) -> None:
        pass

    def log_cameras(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_camera_at(self, *args: Any, **kwargs: Any) -> None:
        pass

    def first_time(self, key: str) -> bool:
        return False

    def log_points(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_image(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_depth(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_keypoints(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_scalar(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log_text(self, *args: Any, **kwargs: Any) -> None:
        pass

    def log(self, *args: Any, **kwargs: Any) -> None:
        pass

    def namespaced(self, entity: str) -> str:
        return entity.strip("/")

    def add_view(self, *args: Any, **kwargs: Any) -> None:
        pass

    def close(self) -> None:
        pass
