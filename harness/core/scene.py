"""What loaders return (`Scene`) and what a method is given (`Inputs`), with the reference kept apart (`Reference`).

A loader returns a `Scene`: inputs and reference together. The runner splits it (`Scene.split`): methods get
`Inputs` (images, intrinsics, names, given matches, bounds, splits, an optional initial estimate from an earlier
stage) and a `DeclaredReference` that hands out only the reference data the method declared for the options it runs
with (`Method.reference_needs`); the full `Reference` (poses, depth, points) stays with the runner, which scores
with it. Reading undeclared reference data raises `ReferenceNotDeclared`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from harness.core.errors import HarnessError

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


    def split(self, declared: frozenset[str] | set[str] = frozenset(), initial: "InitialEstimate | None" = None
              ) -> tuple["Inputs", "Reference | None"]:
        """(what a method sees, what only the runner holds). `declared`: the reference keys the method may read."""
        reference = None
        if self.world_from_cam is not None or self.depth is not None:
            reference = Reference(world_from_cam=self.world_from_cam, depth=self.depth, points=self.points)
        inputs = Inputs(
            name=self.name, image_names=list(self.image_names), images=self.images, K=self.K,
            provenance=self.provenance, bounds=self.bounds, matches=self.matches, splits=self.splits,
            reference=DeclaredReference(reference, frozenset(declared), self.name), initial=initial,
        )
        return inputs, reference


@dataclass(frozen=True)
class Reference:
    """The ground truth a run is scored against; held by the runner, never given to a method whole.

    world_from_cam: (N, 4, 4) float64 OpenCV camera-to-world reference poses, or None.
    depth:          optional (N, H, W) float32 z-depth (synthetic scenes); inf = no hit.
    points:         optional (M, 3) reference 3D points.
    """

    world_from_cam: np.ndarray | None
    depth: np.ndarray | None = None
    points: np.ndarray | None = None


class ReferenceNotDeclared(HarnessError):
    """A method read reference data it did not declare for its options."""


# The reference data a method may declare (Method.reference_needs), and what each gives.
REFERENCE_KEYS = {
    "poses": "every reference world_from_cam (N, 4, 4) (BARF's init=noise / init=reference protocols)",
    "first_pose": "the reference world_from_cam of image 0 (4, 4) (the seed's chaining from one known pose)",
    "baseline": "the reference distance between the centres of images 0 and 1 (a scale for up-to-scale chains)",
}


class DeclaredReference:
    """The part of the reference a method declared, and nothing else.

    Each accessor raises ReferenceNotDeclared unless its key is in `declared`, and HarnessError when the scene has
    no such reference. `declared` is what the results JSON lists as "uses_reference".
    """

    def __init__(self, reference: Reference | None, declared: frozenset[str], scene_name: str = "") -> None:
        unknown = set(declared) - set(REFERENCE_KEYS)
        if unknown:
            raise ValueError(f"unknown reference keys {sorted(unknown)}; known: {sorted(REFERENCE_KEYS)}")
        self._reference = reference
        self.declared = frozenset(declared)
        self._scene = scene_name

    def _poses(self, key: str) -> np.ndarray:
        if key not in self.declared:
            raise ReferenceNotDeclared(
                f"the method read reference '{key}' without declaring it (declared: {sorted(self.declared) or 'none'})")
        if self._reference is None or self._reference.world_from_cam is None:
            raise HarnessError(f"scene {self._scene} has no reference poses (needed for '{key}')")
        return self._reference.world_from_cam

    def poses(self) -> np.ndarray:
        """(N, 4, 4) reference world_from_cam (a copy). Needs "poses"."""
        return self._poses("poses").copy()

    def first_pose(self) -> np.ndarray:
        """(4, 4) reference world_from_cam of image 0 (a copy). Needs "first_pose"."""
        return self._poses("first_pose")[0].copy()

    def baseline(self) -> float:
        """Reference distance between the centres of images 0 and 1. Needs "baseline"."""
        p = self._poses("baseline")
        return float(np.linalg.norm(p[1, :3, 3] - p[0, :3, 3]))


@dataclass(frozen=True)
class InitialEstimate:
    """Poses from an earlier stage (`--set init=<method>` or a results JSON), in that stage's frame and scale.

    world_from_cam: (N, 4, 4) float64 OpenCV camera-to-world, NaN rows where not registered.
    registered:     (N,) bool.
    K:              optional (N, 3, 3) intrinsics the stage estimated.
    points:         optional (M, 3) sparse points of the stage, same frame.
    source:         where it came from (results JSON path or "method:<name>").
    """

    world_from_cam: np.ndarray
    registered: np.ndarray
    K: np.ndarray | None = None
    points: np.ndarray | None = None
    source: str = ""


@dataclass
class Inputs:
    """Everything a method may use: the images and what a user of the method would have besides them.

    name, image_names, images (N uint8 RGB (H, W, 3)), K (N, 3, 3) float64 in pixels of `images`, provenance (the
    data's origin; its pose_quality says how trustworthy the runner's reference is, not the poses themselves),
    bounds (optional (N, 2) near/far per view, LLFF's), matches (optional given correspondences {(i, j): PairMatches},
    i < j), splits (optional index lists), reference (a DeclaredReference), initial (an InitialEstimate from an
    earlier stage, or None).
    """

    name: str
    image_names: list[str]
    images: list[np.ndarray]
    K: np.ndarray
    provenance: Provenance
    reference: DeclaredReference
    bounds: np.ndarray | None = None
    matches: dict[tuple[int, int], PairMatches] | None = None
    splits: dict[str, list[int]] | None = None
    initial: InitialEstimate | None = None

    @property
    def n_images(self) -> int:
        return len(self.images)

    def image_size(self, i: int) -> tuple[int, int]:
        """(width, height) of image i."""
        h, w = self.images[i].shape[:2]
        return w, h

    def sizes(self) -> list[tuple[int, int]]:
        """[(width, height)] of every image."""
        return [self.image_size(i) for i in range(self.n_images)]
