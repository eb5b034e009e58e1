"""The sfm family's views in a recording: correspondences between two images, per matching stage.

Layout (written through the generic recorder, namespaced by method in benches):
    matches/<i>_<j>           side-by-side image i | j, JPEG, static (once per pair)
    matches/<i>_<j>/<stage>   LineStrips2D i -> j: green inliers, red outliers, yellow when inliers are unknown
Used by sfm and by flow-essential (its sampled correspondences).
"""

from __future__ import annotations

import numpy as np

# Lines drawn per match stage: enough to see structure, small on disk.
MAX_MATCH_LINES = 1000
INLIER_COLOR = (0, 220, 0)
OUTLIER_COLOR = (230, 0, 0)
UNKNOWN_MATCH_COLOR = (230, 200, 0)


def side_by_side(image_i: np.ndarray, image_j: np.ndarray) -> tuple[np.ndarray, float]:
    """image_i | image_j (uint8 RGB (H, W, 3)) on one canvas, top-aligned, black padding.

    Returns (canvas, x offset of image_j in pixels)."""
    a, b = np.asarray(image_i)[..., :3], np.asarray(image_j)[..., :3]
    h = max(a.shape[0], b.shape[0])
    canvas = np.zeros((h, a.shape[1] + b.shape[1], 3), dtype=np.uint8)
    canvas[: a.shape[0], : a.shape[1]] = a
    canvas[: b.shape[0], a.shape[1] :] = b
    return canvas, float(a.shape[1])


def log_matches(recorder, i: int, j: int, image_i: np.ndarray, image_j: np.ndarray, uv_i: np.ndarray,
                uv_j: np.ndarray, inliers: np.ndarray | None, stage: str) -> None:
    """Correspondences uv_i (N, 2) in image i <-> uv_j (N, 2) in image j (pixels) as lines on a side-by-side image.

    The canvas is logged once per pair (the recorder remembers it); each call logs one `stage` ("raw", "ratio",
    "ransac", ...) at the current time. At most MAX_MATCH_LINES lines are drawn (evenly subsampled).
    """
    if not recorder.enabled:
        return
    import rerun as rr

    base = recorder.namespaced(f"matches/{int(i)}_{int(j)}")
    offset = float(np.asarray(image_i).shape[1])
    if recorder.first_time(base):
        canvas, offset = side_by_side(image_i, image_j)
        recorder.log_image(base, canvas, static=True, tab="matches", namespace=False)
    a = np.asarray(uv_i, dtype=np.float32).reshape(-1, 2)
    b = np.asarray(uv_j, dtype=np.float32).reshape(-1, 2) + np.float32([offset, 0.0])
    if inliers is None:
        colors = np.tile(np.uint8(UNKNOWN_MATCH_COLOR), (len(a), 1))
    else:
        colors = np.where(np.asarray(inliers, dtype=bool)[:, None], np.uint8(INLIER_COLOR), np.uint8(OUTLIER_COLOR))
    if len(a) > MAX_MATCH_LINES:
        pick = np.linspace(0, len(a) - 1, MAX_MATCH_LINES).round().astype(int)
        a, b, colors = a[pick], b[pick], colors[pick]
    strips = np.stack([a, b], axis=1)  # (N, 2 points, 2)
    stage = "".join(c if c.isalnum() or c in "_-." else "_" for c in str(stage)) or "_"
    recorder.log(f"{base}/{stage}", rr.LineStrips2D(strips, colors=colors.astype(np.uint8),
                                                     radii=rr.components.Radius.ui_points(1.0), draw_order=10.0))
