"""The scene type every loader returns and every method consumes."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

PoseQuality = Literal["exact", "calibrated", "estimated", "none"]


@dataclass
class Provenance:
    """Where a scene came from and how far its reference poses can be trusted.

    pose_quality: "exact" (synthetic), "calibrated" (independent calibration: Strecha, Middlebury),
    "estimated" (reference poses are themselves an SfM estimate, e.g. LLFF's COLMAP poses), "none".
    """

    format: str
    path: str
    pose_quality: PoseQuality
    notes: str = ""
    params: dict = field(default_factory=dict)


@dataclass
class PairMatches:
    """Given correspondences between images i < j (course matching files).

    uv_i, uv_j: (M, 2) float64 pixel coordinates (origin top-left, pixel-centre convention).
    colors: (M, 3) uint8 RGB as given in the file.
    """

    uv_i: np.ndarray
    uv_j: np.ndarray
    colors: np.ndarray


@dataclass
class Scene:
    """A set of images with intrinsics and (optionally) reference poses, in the harness convention.

    name:           dataset name as the user typed it (`fern`, `synthetic-forward`, `llff:/path`).
    image_names:    N file names (or generated names for synthetic scenes).
    images:         N uint8 RGB arrays (H_i, W_i, 3), already composited (Blender RGBA on white).
    K:              (N, 3, 3) float64 intrinsics in pixels of `images`.
    world_from_cam: (N, 4, 4) float64 OpenCV camera-to-world reference poses, or None.
    depth:          optional (N, H, W) float32 z-depth along the optical axis (synthetic scenes); inf = no hit.
    bounds:         optional (N, 2) near/far scene depth per view (LLFF), in reference units.
    matches:        optional {(i, j): PairMatches} with i < j, 0-based image indices.
    splits:         optional {"train": [...], "val": [...], "test": [...]} index lists.
    points:         optional (M, 3) reference 3D points (synthetic scenes).
    """

    name: str
    image_names: list[str]
    images: list[np.ndarray]
    K: np.ndarray
    world_from_cam: np.ndarray | None
    provenance: Provenance
    depth: np.ndarray | None = None
    bounds: np.ndarray | None = None
    matches: dict[tuple[int, int], PairMatches] | None = None
    splits: dict[str, list[int]] | None = None
    points: np.ndarray | None = None

    def __post_init__(self) -> None:
        n = len(self.images)
        if len(self.image_names) != n:
            raise ValueError(f"scene {self.name}: {len(self.image_names)} names for {n} images")
        self.K = np.asarray(self.K, dtype=np.float64)
        if self.K.shape != (n, 3, 3):
            raise ValueError(f"scene {self.name}: K has shape {self.K.shape}, expected ({n}, 3, 3)")
        if self.world_from_cam is not None:
            self.world_from_cam = np.asarray(self.world_from_cam, dtype=np.float64)
            if self.world_from_cam.shape != (n, 4, 4):
                raise ValueError(
                    f"scene {self.name}: world_from_cam has shape {self.world_from_cam.shape}, expected ({n}, 4, 4)"
                )

    @property
    def n_images(self) -> int:
        return len(self.images)

    @property
    def has_reference(self) -> bool:
        return self.world_from_cam is not None

    def image_size(self, i: int) -> tuple[int, int]:
        """(width, height) of image i."""
        h, w = self.images[i].shape[:2]
        return w, h

    def subset(self, indices: list[int] | np.ndarray, name: str | None = None) -> "Scene":
        """A scene with only the given images (in that order); matches are re-indexed."""
        idx = [int(i) for i in indices]
        where = {old: new for new, old in enumerate(idx)}
        matches = None
        if self.matches is not None:
            matches = {}
            for (i, j), m in self.matches.items():
                if i in where and j in where:
                    a, b = where[i], where[j]
                    matches[(a, b) if a < b else (b, a)] = (
                        m if a < b else PairMatches(m.uv_j, m.uv_i, m.colors)
                    )
        return Scene(
            name=name or self.name,
            image_names=[self.image_names[i] for i in idx],
            images=[self.images[i] for i in idx],
            K=self.K[idx],
            world_from_cam=None if self.world_from_cam is None else self.world_from_cam[idx],
            provenance=self.provenance,
            depth=None if self.depth is None else self.depth[idx],
            bounds=None if self.bounds is None else self.bounds[idx],
            matches=matches,
            splits=None,
            points=self.points,
        )

