"""A vectorised RANSAC loop with an adaptive iteration count, shared by the F, H and PnP estimators."""

from __future__ import annotations

from typing import Callable

import numpy as np


def required_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """Number of samples so that one all-inlier sample is drawn with probability `confidence`:
    log(1 - p) / log(1 - w^s) (Fischler & Bolles; Hartley & Zisserman 4.7.1)."""
    w_s = inlier_ratio**sample_size
    if w_s <= 0.0:
        return np.inf
    if w_s >= 1.0:
        return 1.0
    return float(np.log(1.0 - confidence) / np.log1p(-w_s))


def ransac(
    n: int,
    sample_size: int,
    fit: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    residuals: Callable[[np.ndarray], np.ndarray],
    threshold_sq: float,
    rng: np.random.Generator,
    confidence: float = 0.999,
    max_iters: int = 10000,
    min_iters: int = 16,
    batch: int = 128,
) -> tuple[np.ndarray | None, np.ndarray, int]:
    """Generic RANSAC: draw `batch` minimal samples at a time, fit them together, keep the model with the
    most inliers (ties broken by the smaller mean inlier residual), and stop once the adaptive count
    `required_iterations(best_ratio)` is reached.

    fit:        sample indices (B, sample_size) -> (models (B, ...), valid (B,) bool).
    residuals:  models (B, ...) -> squared residuals (B, n) in the units of `threshold_sq`.
    Returns (best model or None, inlier mask (n,), iterations run).
    """
    best_model = None
    best_score = -1.0
    best_mask = np.zeros(n, bool)
    iters = 0
    needed = float(max_iters)
    while iters < min(needed, max_iters) or iters < min_iters:
        b = int(min(batch, max(1, max_iters - iters)))
        # sampling without replacement inside each sample: argsort of uniform keys
        if n <= 64:
            idx = np.argsort(rng.random((b, n)), axis=1)[:, :sample_size]
        else:
            idx = _sample(rng, b, n, sample_size)
        iters += b
        models, valid = fit(idx)
        if not np.any(valid):
            if iters >= max_iters:
                break
            continue
        models = models[valid]
        err = residuals(models)
        inl = err < threshold_sq
        count = inl.sum(1)
        mean_err = np.where(count > 0, np.sum(np.where(inl, err, 0.0), 1) / np.maximum(count, 1), threshold_sq)
        score = count + 0.5 * (1.0 - mean_err / threshold_sq)
        k = int(np.argmax(score))
        if score[k] > best_score:
            best_score = float(score[k])
            best_model = models[k]
            best_mask = inl[k]
            needed = required_iterations(count[k] / n, sample_size, confidence)
        if iters >= max_iters:
            break
    return best_model, best_mask, iters


def _sample(rng: np.random.Generator, b: int, n: int, s: int) -> np.ndarray:
    """(b, s) indices, distinct within each row: draw with replacement and redraw rows with repeats."""
    idx = rng.integers(0, n, size=(b, s))
    srt = np.sort(idx, axis=1)
    bad = np.any(srt[:, 1:] == srt[:, :-1], axis=1)
    while np.any(bad):
        idx[bad] = rng.integers(0, n, size=(int(bad.sum()), s))
        srt = np.sort(idx[bad], axis=1)
        still = np.any(srt[:, 1:] == srt[:, :-1], axis=1)
        where = np.flatnonzero(bad)
        bad[:] = False
        bad[where[still]] = True
    return idx
