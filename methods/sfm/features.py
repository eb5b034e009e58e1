"""Front ends: SIFT features + matching on raw images, or the given correspondences of the inputs
(course matchingI.txt through datasets.matches), and two-view geometric verification of every pair.

Both front ends produce the same `Correspondences`: per image a keypoint table (uv (K_i, 2) pixels,
pixel-centre convention, colours (K_i, 3) uint8) and per pair (i < j) index arrays into those tables with
the verified inlier mask. Given matches carry no keypoint ids, so identical pixel positions within an
image are merged into one keypoint (that is what links pairwise matches into multi-view tracks).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from harness.core.cpus import available_cpus
from methods.sfm.epipolar import ransac_fundamental, homography_inlier_ratio
from methods.sfm.errors import DegenerateError
from methods.sfm.pnp import normalised_coords
from methods.sfm.ransac import required_iterations


@dataclass
class PairMatches2D:
    """Matches of image i with image j (i < j): keypoint indices (M,), inliers after verification (M,),
    `kind` "general" (F or E fits, enough parallax), "planar" (a homography explains the inliers: plane or
    pure rotation) or "failed"; F (3, 3) or None."""

    idx_i: np.ndarray
    idx_j: np.ndarray
    inliers: np.ndarray
    kind: str = "general"
    F: np.ndarray | None = None
    h_ratio: float = 0.0

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


@dataclass
class Correspondences:
    keypoints: list[np.ndarray]  # per image (K_i, 2)
    colors: list[np.ndarray]  # per image (K_i, 3) uint8
    pairs: dict[tuple[int, int], PairMatches2D] = field(default_factory=dict)
    descriptors: list[np.ndarray] | None = None


# --------------------------------------------------------------------------------------------------
# SIFT front end


def sample_colors(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Colours (N, 3) uint8 of an RGB image at pixel positions uv (N, 2) (nearest pixel)."""
    h, w = image.shape[:2]
    x = np.clip(np.round(uv[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(uv[:, 1]).astype(int), 0, h - 1)
    return image[y, x, :3].astype(np.uint8)


def sift_features(images: list[np.ndarray], n_features: int = 8000, root_sift: bool = True,
                  contrast_threshold: float = 0.04) -> Correspondences:
    """OpenCV SIFT on every image. Descriptors are unit-normalised float32 (RootSIFT when `root_sift`:
    L1-normalise, square root; better ratio-test behaviour, as COLMAP does)."""
    import cv2

    sift = cv2.SIFT_create(nfeatures=n_features, contrastThreshold=contrast_threshold)
    kps, cols, descs = [], [], []
    for im in images:
        gray = cv2.cvtColor(im[..., :3], cv2.COLOR_RGB2GRAY)
        k, d = sift.detectAndCompute(gray, None)
        uv = np.array([p.pt for p in k], np.float64).reshape(-1, 2)
        d = np.zeros((0, 128), np.float32) if d is None else d.astype(np.float32)
        if root_sift:
            d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12))
        d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
        kps.append(uv)
        cols.append(sample_colors(im, uv))
        descs.append(d.astype(np.float32))
    return Correspondences(kps, cols, {}, descs)


def match_descriptors(d_i: np.ndarray, d_j: np.ndarray, ratio: float = 0.8, mutual: bool = True,
                      chunk: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matching of unit descriptors (N_i, D), (N_j, D) by one matrix product, with Lowe's
    ratio test (d1 < ratio d2) and, if `mutual`, the cross check (j's nearest neighbour in i is i).
    Returns index arrays (M,), (M,)."""
    if len(d_i) < 2 or len(d_j) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    n_i = len(d_i)
    j1 = np.empty(n_i, np.int64)
    s1 = np.empty(n_i, np.float32)
    s2 = np.empty(n_i, np.float32)
    col_best = np.full(len(d_j), -2.0, np.float32)
    # row blocks keep the similarity matrix in cache; reductions (max) instead of argmax along axis 0,
    # which numpy does by strided access (measured 20x slower)
    for r0 in range(0, n_i, chunk):
        S = d_i[r0: r0 + chunk] @ d_j.T
        rows = np.arange(len(S))
        best = np.argmax(S, 1)
        top = S[rows, best]
        np.maximum(col_best, S.max(0), out=col_best)
        S[rows, best] = -2.0
        j1[r0: r0 + chunk] = best
        s1[r0: r0 + chunk] = top
        s2[r0: r0 + chunk] = S.max(1)
    d1 = np.sqrt(np.maximum(2.0 - 2.0 * s1, 0.0))
    d2 = np.sqrt(np.maximum(2.0 - 2.0 * s2, 0.0))
    ok = d1 < ratio * d2
    if mutual:
        ok &= s1 >= col_best[j1]  # i is j1's nearest neighbour in image i
    idx = np.flatnonzero(ok)
    return idx, j1[ok]


def match_all_pairs(corr: Correspondences, ratio: float = 0.8, mutual: bool = True,
                    pairs: list[tuple[int, int]] | None = None, workers: int = 0) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Raw (unverified) matches for every pair i < j (exhaustive unless `pairs` is given); `workers` threads
    (0: one per core)."""
    n = len(corr.keypoints)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)] if pairs is None else pairs
    # pairs are independent and numpy's matrix products release the GIL, so threads use every core while
    # BLAS itself runs single-threaded; results do not depend on the thread count
    with ThreadPoolExecutor(max_workers=_workers(workers)) as pool:
        matches = pool.map(lambda p: match_descriptors(corr.descriptors[p[0]], corr.descriptors[p[1]], ratio, mutual), pairs)
        return dict(zip(pairs, matches))


def _workers(workers: int) -> int:
    return max(1, workers if workers > 0 else available_cpus())


# --------------------------------------------------------------------------------------------------
# Given-correspondences front end


def correspondences_from_given_matches(matches: dict, n_images: int) -> tuple[Correspondences, dict]:
    """Given matches {(i, j): PairMatches} (Inputs.matches) of `n_images` images -> keypoint tables (identical uv
    in one image merged) and raw index matches {(i, j): (idx_i, idx_j)}."""
    n = n_images
    per_image: list[list[np.ndarray]] = [[] for _ in range(n)]
    per_color: list[list[np.ndarray]] = [[] for _ in range(n)]
    for (i, j), m in matches.items():
        per_image[i].append(m.uv_i)
        per_image[j].append(m.uv_j)
        per_color[i].append(m.colors)
        per_color[j].append(m.colors)
    kps, cols, lookup = [], [], []
    for i in range(n):
        if per_image[i]:
            uv = np.concatenate(per_image[i])
            c = np.concatenate(per_color[i])
            key = np.round(uv * 1e3).astype(np.int64)  # merge positions equal to 1e-3 px
            _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
            kps.append(uv[first])
            cols.append(c[first].astype(np.uint8))
            lookup.append(inverse.ravel())
        else:
            kps.append(np.zeros((0, 2)))
            cols.append(np.zeros((0, 3), np.uint8))
            lookup.append(np.zeros(0, np.int64))
    raw = {}
    offset = [0] * n
    for (i, j), m in matches.items():
        k = len(m.uv_i)
        a = lookup[i][offset[i]: offset[i] + k]
        b = lookup[j][offset[j]: offset[j] + k]
        offset[i] += k
        offset[j] += k
        raw[(i, j) if i < j else (j, i)] = (a, b) if i < j else (b, a)
    return Correspondences(kps, cols, {}), raw


# --------------------------------------------------------------------------------------------------
# Geometric verification


def seeded_order(seed: int, key: tuple[int, ...], n: int) -> np.ndarray:
    """A permutation of range(n) drawn from (seed, *key).

    OpenCV's robust estimators (USAC, and the classic RANSAC of findEssentialMat and solvePnPRansac) draw their
    samples from generators with a fixed seed that cv2.setRNGSeed does not reach, so every seed gave the same
    numbers. Handing them the correspondences in a seeded order makes their samples depend on the seed; the key
    (the image pair, the image) ties the order to the data, not to the call order, so threads do not change it.
    """
    return np.random.default_rng([int(seed) % 2**32, *map(int, key)]).permutation(n)


def essential_cv2(uv_i: np.ndarray, uv_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, estimator: str,
                  threshold_px: float, confidence: float, order: np.ndarray | None = None,
                  max_iters: int = 10000, min_inliers: int = 0) -> tuple[np.ndarray | None, np.ndarray | None]:
    """cv2.findEssentialMat on K-normalised coordinates: (E (3, 3) or None, inlier mask (M,) bool or None).

    estimator "usac_magsac" (USAC_MAGSAC) or "ransac_e" (cv2.RANSAC); `order` (a permutation of the M matches,
    `seeded_order`) is the order the estimator sees them in; the mask comes back in the callers' order.

    min_inliers > 0: the caller refuses an E with fewer inliers, so an E it keeps has an inlier ratio of at least
    min_inliers / M, and `required_iterations` of that ratio find an all-inlier 5-point sample with probability
    `confidence` (the criterion the estimators stop by themselves): more iterations cannot turn a refused pair into
    a kept one. On pairs with few matches, where RANSAC used to run all `max_iters` (templeSparseRing: 86 of 120
    pairs, 95% of the verification time), this cap ends it after a few hundred (same pairs kept)."""
    import cv2

    if min_inliers > 0:
        if len(uv_i) < min_inliers:
            return None, None
        needed = required_iterations(min(1.0, min_inliers / len(uv_i)), 5, confidence)
        max_iters = int(min(max_iters, max(100, np.ceil(needed))))
    order = np.arange(len(uv_i)) if order is None else np.asarray(order)
    xi = normalised_coords(uv_i, K_i)[order]
    xj = normalised_coords(uv_j, K_j)[order]
    f = 0.5 * (K_i[0, 0] + K_i[1, 1] + K_j[0, 0] + K_j[1, 1]) / 2.0
    method = cv2.USAC_MAGSAC if estimator == "usac_magsac" else cv2.RANSAC
    E, mask = cv2.findEssentialMat(xi, xj, np.eye(3), method=method, prob=confidence,
                                   threshold=threshold_px / f, maxIters=max_iters)
    if E is None or mask is None:
        return None, None
    inliers = np.zeros(len(order), bool)
    inliers[order] = mask.ravel().astype(bool)
    return E[:3], inliers


def verify_pair(uv_i: np.ndarray, uv_j: np.ndarray, K_i: np.ndarray, K_j: np.ndarray, estimator: str,
                threshold_px: float, rng: np.random.Generator, confidence: float = 0.999,
                max_h_ratio: float = 0.9, essential: tuple | None = None,
                order: np.ndarray | None = None, min_inliers: int = 0) -> tuple[np.ndarray, str, np.ndarray | None, float]:
    """Inliers (M,) of the matches under two-view geometry, the pair kind and F (pixel F, or None).

    estimator: "ransac_f" (own normalised 8-point RANSAC, Sampson distance, seed path), "usac_magsac" or
    "ransac_e" (cv2.findEssentialMat with USAC_MAGSAC or RANSAC on K-normalised coordinates, 5-point solver; the
    matches in `order`, see `seeded_order`). `essential`: (E, mask) found beforehand (verify_all's threads).
    min_inliers: the least the caller keeps (bounds the RANSAC iterations, see `essential_cv2`).
    """
    m = len(uv_i)
    if m < 8:
        return np.zeros(m, bool), "failed", None, 0.0
    if estimator == "ransac_f":
        max_iters = 10000
        if min_inliers > 0:  # as in essential_cv2, for 8-point samples
            if m < min_inliers:
                return np.zeros(m, bool), "failed", None, 0.0
            max_iters = int(min(max_iters, max(100, np.ceil(required_iterations(min(1.0, min_inliers / m), 8,
                                                                                confidence)))))
        try:
            F, inl = ransac_fundamental(uv_i, uv_j, threshold_px, rng, confidence, max_iters, max_h_ratio=None)
        except DegenerateError:
            return np.zeros(m, bool), "failed", None, 0.0
    elif estimator in ("usac_magsac", "ransac_e"):
        E, inl = essential if essential is not None else essential_cv2(
            uv_i, uv_j, K_i, K_j, estimator, threshold_px, confidence, order, min_inliers=min_inliers)
        if E is None:
            return np.zeros(m, bool), "failed", None, 0.0
        F = np.linalg.inv(K_j).T @ E @ np.linalg.inv(K_i)
    else:
        raise ValueError(f"unknown verification estimator {estimator!r}")
    if inl.sum() < 8:
        return inl, "failed", F, 0.0
    ratio = homography_inlier_ratio(uv_i[inl], uv_j[inl], threshold_px, rng)
    return inl, ("planar" if ratio >= max_h_ratio else "general"), F, ratio


def verify_all(corr: Correspondences, raw: dict, K: np.ndarray, estimator: str, threshold_px: float,
               min_inliers: int, rng: np.random.Generator, confidence: float = 0.999, max_h_ratio: float = 0.9,
               workers: int = 0, seed: int = 0) -> None:
    """Fill corr.pairs with verified matches; pairs below `min_inliers` are kept with kind "failed".

    The cv2 estimators see each pair's matches in the order `seeded_order(seed, (i, j), M)`, so `seed` changes
    their samples. With the USAC estimator the essential matrices of all pairs are found first, in `workers`
    threads (0: one per core): cv2 releases the GIL and the order depends on the pair only, so the result equals
    the sequential loop's. The parts that draw from `rng` then run in pair order, as before. (cv2.RANSAC draws
    from a per-thread generator, so that estimator stays sequential.)
    """
    uv = {(i, j): (corr.keypoints[i][a], corr.keypoints[j][b]) for (i, j), (a, b) in raw.items()}
    orders = {key: seeded_order(seed, key, len(uv[key][0])) for key in uv}
    essentials: dict = {}
    if estimator == "usac_magsac" and _workers(workers) > 1:
        keys = [key for key in uv if len(uv[key][0]) >= 8]
        with ThreadPoolExecutor(max_workers=_workers(workers)) as pool:
            found = pool.map(lambda key: essential_cv2(*uv[key], K[key[0]], K[key[1]], estimator, threshold_px,
                                                       confidence, orders[key], min_inliers=min_inliers), keys)
            essentials = dict(zip(keys, found))
    for (i, j), (a, b) in raw.items():
        uv_i, uv_j = uv[(i, j)]
        inl, kind, F, ratio = verify_pair(uv_i, uv_j, K[i], K[j], estimator, threshold_px, rng, confidence, max_h_ratio,
                                          essential=essentials.get((i, j)), order=orders[(i, j)],
                                          min_inliers=min_inliers)
        if inl.sum() < min_inliers:
            kind = "failed"
        corr.pairs[(i, j)] = PairMatches2D(a, b, inl, kind, F, ratio)
