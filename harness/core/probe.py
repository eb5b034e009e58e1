"""Evaluation during a run, owned by the runner: a method reports what it has, the probe scores it.

A method never sees the reference; where it wants its intermediate results scored (flow against ground-truth flow,
a pair's relative pose against the reference's, the poses at an optimiser step), it hands them to the probe. The
runner's probe (`harness.app.evaluation.RunProbe`) scores them against the reference, logs the scores to the
recording (`metrics/...`, the reference camera in the `pair/` view), keeps the curves for the results JSON
("evaluation"), and times itself, so the time it takes is not counted as the method's. `NullProbe` does nothing
(no reference, or evaluation off).

Conventions: flow (H, W, 2) pixels from image i to image j (u right, v down); relative poses `i_from_j` (4, 4)
(camera j's pose in camera i's frame, OpenCV axes); world_from_cam (N, 4, 4) in the method's own frame and scale
(the probe aligns before scoring).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class ProbeLike(Protocol):
    active: bool

    def flow(self, i: int, j: int, flow: np.ndarray) -> None: ...
    def relative_pose(self, i: int, j: int, est_i_from_j: np.ndarray | None) -> None: ...
    def poses(self, world_from_cam: np.ndarray, registered: np.ndarray, step: int | None = None,
              protocol: str = "ate") -> None: ...
    def evaluate(self, name: str, fn) -> None: ...


class NullProbe:
    """A probe that scores nothing."""

    active = False

    def flow(self, i: int, j: int, flow: np.ndarray) -> None:
        pass

    def relative_pose(self, i: int, j: int, est_i_from_j: np.ndarray | None) -> None:
        pass

    def poses(self, world_from_cam: np.ndarray, registered: np.ndarray, step: int | None = None,
              protocol: str = "ate") -> None:
        pass

    def evaluate(self, name: str, fn) -> None:
        pass
