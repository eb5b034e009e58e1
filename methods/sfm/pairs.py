"""Which image pairs to match: all of them for small scenes, for large ones a sequential window with quadratic
overlap plus loop candidates retrieved by thumbnail. Shared by `sfm` and the COLMAP baselines (methods/colmap.py
hands the same list to pycolmap.match_image_pairs), so both match the same pairs and their times compare.

Exhaustive matching grows as N^2 (200 views: 19900 pairs, most of the run); the selection keeps O(N log N):
- sequential: image i with i+1 .. i+window and, with quadratic overlap, i+1, i+2, i+4, ..., i+2^(window-1) (as
  COLMAP's sequential matcher with its defaults overlap=10, quadratic_overlap=1): neighbours for registration,
  a few long baselines for the initial pair and for tying the model together;
- retrieval: the `retrieval` images most similar to each image by a 32 x 24 grey thumbnail (zero mean, unit norm,
  cosine similarity) not already among its pairs: loop closures (the end of a ring back to its start), revisits.
Pairs are (i, j) with i < j, sorted, no duplicates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harness.core.options import Options, option

THUMBNAIL_WH = (32, 24)


@dataclass(frozen=True)
class PairSelectionOptions(Options):
    """How the front end chooses the pairs it matches (the same fields in `sfm`, `colmap` and `glomap`)."""

    pairs: str = option("auto", "pairs to match: auto (exhaustive up to pairs_exhaustive_max views, else "
                        "sequential) | exhaustive | sequential (window, quadratic overlap, retrieval)",
                        choices=("auto", "exhaustive", "sequential"))
    pairs_exhaustive_max: int = option(40, "pairs=auto: match every pair up to this many views", minimum=2)
    pairs_window: int = option(10, "sequential: each image with the next this many, and with i + 2^k for k < this "
                               "(quadratic overlap)", minimum=1)
    pairs_retrieval: int = option(5, "sequential: also each image's this many most similar images by thumbnail "
                                  "(loop closures)", minimum=0)


def exhaustive_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i + 1, n)]


def sequential_pairs(n: int, window: int, quadratic: bool = True) -> set[tuple[int, int]]:
    """(i, j), i < j: j - i <= window, and with `quadratic` j - i a power of two below 2^window."""
    out = set()
    for i in range(n):
        for j in range(i + 1, min(n, i + window + 1)):
            out.add((i, j))
        if quadratic:
            for k in range(window):
                if i + (1 << k) >= n:
                    break
                out.add((i, i + (1 << k)))
    return out


def thumbnails(images: list[np.ndarray], size_wh: tuple[int, int] = THUMBNAIL_WH) -> np.ndarray:
    """(N, w * h) float64 grey thumbnails (area-averaged), each zero-mean and unit-norm (cosine similarity)."""
    import cv2

    rows = []
    for im in images:
        grey = cv2.cvtColor(np.ascontiguousarray(im[..., :3]), cv2.COLOR_RGB2GRAY).astype(np.float32)
        small = cv2.resize(grey, size_wh, interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        small -= small.mean()
        rows.append(small / max(np.linalg.norm(small), 1e-12))
    return np.stack(rows) if rows else np.zeros((0, size_wh[0] * size_wh[1]))


def retrieval_pairs(images: list[np.ndarray], k: int, exclude: set[tuple[int, int]] = frozenset()
                    ) -> set[tuple[int, int]]:
    """Each image with its k most similar other images by thumbnail that are not in `exclude` (pairs i < j)."""
    n = len(images)
    if k <= 0 or n < 2:
        return set()
    t = thumbnails(images)
    sim = t @ t.T
    np.fill_diagonal(sim, -np.inf)
    for i, j in exclude:
        sim[i, j] = sim[j, i] = -np.inf
    out = set()
    for i in range(n):
        # stable order: most similar first, ties by index
        order = np.lexsort((np.arange(n), -sim[i]))
        for j in order[:k]:
            if np.isfinite(sim[i, j]):
                out.add((min(i, int(j)), max(i, int(j))))
    return out


def select_pairs(images: list[np.ndarray], options) -> list[tuple[int, int]]:
    """The pairs to match for `images` under PairSelectionOptions fields (`options.pairs`, ...), sorted."""
    n = len(images)
    mode = options.pairs
    if mode == "auto":
        mode = "exhaustive" if n <= options.pairs_exhaustive_max else "sequential"
    if mode == "exhaustive":
        return exhaustive_pairs(n)
    seq = sequential_pairs(n, options.pairs_window)
    return sorted(seq | retrieval_pairs(images, options.pairs_retrieval, exclude=seq))
