"""The method interface: a small object with a config and `run(scene, recorder) -> MethodResult`.

A method module defines a class with:
    name: str                       registry name
    description: str                one line, shown by `harness list`
    presets: dict[str, dict]        named configurations; "default" must exist
    def __init__(self, config: dict, device: str, seed: int)
    def run(self, scene: Scene, recorder: Recorder) -> MethodResult

`config` is the preset merged with the user's `--set` overrides (method keys only; `dataset.*` keys go to
the loader). Methods must be deterministic for a given seed on the CPU.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np


@dataclass
class MethodResult:
    """What a method returns.

    world_from_cam: (N, 4, 4) float64 OpenCV camera-to-world estimates, one per scene image, in the
                    method's own frame and scale (the metrics align them). Rows of unregistered images
                    are NaN.
    registered:     (N,) bool, True where the method produced a pose.
    K:              optional (N, 3, 3) intrinsics the method estimated or refined (None: used the scene's).
    points:         optional (M, 3) sparse 3D points in the method's frame; point_colors (M, 3) uint8.
    stats:          method-specific scalars for the results JSON (e.g. mean_reproj_error_px).
    time_s:         seconds per stage (e.g. {"features": 1.2, "mapping": 3.4}); the runner adds total.
    """

    world_from_cam: np.ndarray
    registered: np.ndarray
    K: np.ndarray | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    stats: dict[str, float] = field(default_factory=dict)
    time_s: dict[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64)
        self.registered = np.asarray(self.registered, dtype=bool)
        n = len(self.registered)
        if self.world_from_cam.shape != (n, 4, 4):
            raise ValueError(f"MethodResult: world_from_cam {self.world_from_cam.shape} for {n} images")
        self.world_from_cam[~self.registered] = np.nan

    @classmethod
    def empty(cls, n_images: int) -> "MethodResult":
        return cls(np.full((n_images, 4, 4), np.nan), np.zeros(n_images, bool))


class StageTimer:
    """Collects wall time per named stage: `with timer("features"): ...`; `timer.times` is a dict."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - t0
