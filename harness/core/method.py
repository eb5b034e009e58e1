"""The method protocol: typed options, declared reference needs, `run(inputs, recorder, probe) -> MethodResult`.

A method is a subclass of `Method` with:
    name, description        registry name; one line for `harness list`
    Options                  its options dataclass (harness.core.options.Options), one `option(...)` per field
    presets                  {"default": {}, "<name>": {partial overrides}} ("default" must exist)
    min_images               fewest images it can work with (the runner refuses smaller scenes before running)
    init_option              name of the option that may name an earlier stage (a method or a results JSON), or
                             None; the runner runs that stage first and passes its poses as `inputs.initial`
    init_builtin             values of that option the method handles itself (e.g. identity, noise, reference)
    reference_needs(opts)    the reference keys (harness.core.scene.REFERENCE_KEYS) it reads with these options
    __init__(options, device, seed)
    run(inputs, recorder, probe) -> MethodResult

The runner resolves and checks the options (before anything is written), gives the method `Inputs` with only the
declared reference, and times `run` less the probe's own time. Methods are deterministic for a seed on the CPU.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from dataclasses import KW_ONLY, dataclass, field
from typing import Any, ClassVar

import numpy as np

from harness.core.options import Options, resolve_options
from harness.core.probe import NullProbe
from harness.core.recorder import NullRecorder


@dataclass
class MethodResult:
    """What a method returns.

    world_from_cam: (N, 4, 4) float64 OpenCV camera-to-world estimates, one per scene image, in the
                    method's own frame and scale (the metrics align them). Rows of unregistered images
                    are NaN.
    registered:     (N,) bool, True where the method produced a pose.
    K:              optional (N, 3, 3) intrinsics the method estimated or refined (None: used the scene's).
    points:         optional (M, 3) sparse 3D points in the method's frame; point_colors (M, 3) uint8.
    tracks:         optional 2D observations of the points: (T, 4) float64 rows (point index, image index, u, v)
                    in pixels of the scene's images (for COLMAP export and point colours).
    stats:          method-specific scalars for the results JSON (e.g. mean_reproj_error_px).
    time_s:         seconds per stage (e.g. {"features": 1.2, "mapping": 3.4}); the runner adds total.
    artifacts:      optional files the method made that are worth keeping with the run ({relative name: bytes},
                    e.g. COLMAP's own model as cameras.txt/images.txt/points3D.txt); the runner writes them to
                    `<run_id>.files/` beside the JSON.
    """

    world_from_cam: np.ndarray
    registered: np.ndarray
    _: KW_ONLY  # everything after the poses by keyword: a field added later cannot shift a caller's arguments
    K: np.ndarray | None = None
    points: np.ndarray | None = None
    point_colors: np.ndarray | None = None
    tracks: np.ndarray | None = None
    stats: dict[str, float] = field(default_factory=dict)
    time_s: dict[str, float] = field(default_factory=dict)
    artifacts: dict[str, bytes] = field(default_factory=dict)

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


class Method:
    """Base class of every method (see the module docstring for the contract)."""

    name: ClassVar[str] = ""
    description: ClassVar[str] = ""
    Options: ClassVar[type[Options]] = Options
    presets: ClassVar[dict[str, dict]] = {"default": {}}
    min_images: ClassVar[int] = 2
    init_option: ClassVar[str | None] = None
    init_builtin: ClassVar[tuple[str, ...]] = ()

    def __init__(self, options: Options, device: str = "cpu", seed: int = 0) -> None:
        if not isinstance(options, self.Options):
            raise TypeError(f"{type(self).__name__} takes {self.Options.__name__}, got {type(options).__name__}")
        self.options = options
        self.device = device
        self.seed = int(seed)

    @classmethod
    def resolve(cls, preset: str = "default", overrides: dict[str, Any] | None = None) -> Options:
        """The checked options of `preset` with `overrides` (strings or typed values)."""
        return resolve_options(cls.Options, cls.presets, preset, overrides, owner=f"method '{cls.name}'")

    @classmethod
    def create(cls, preset: str = "default", device: str = "cpu", seed: int = 0, **overrides: Any) -> "Method":
        """An instance with checked options (tests and scripts)."""
        return cls(cls.resolve(preset, overrides), device, seed)

    @classmethod
    def reference_needs(cls, options: Options) -> frozenset[str]:
        """Reference keys the method reads with `options` (default: none)."""
        return frozenset()

    def run(self, inputs, recorder=None, probe=None) -> MethodResult:  # pragma: no cover - the interface
        raise NotImplementedError


def run_on_scene(method: Method, scene, recorder=None, probe=None, initial=None) -> MethodResult:
    """Split `scene` as the runner does (only the declared reference) and run `method` on it (tests, scripts)."""
    inputs, _ = scene.split(type(method).reference_needs(method.options), initial=initial)
    return method.run(inputs, recorder or NullRecorder(type(method).name), probe or NullProbe())
