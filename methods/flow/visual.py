"""The flow family's views in a recording: dense flow fields and each pair's relative pose.

Layout (through the generic recorder; namespaced by method in benches):
    flow/<i>_<j>           flow i -> j as an HSV colour JPEG (hue = direction, value = magnitude), over
    flow/<i>_<j>/image     the source image i (optional), and
    flow/<i>_<j>/arrows    Arrows2D on a FLOW_GRID_CELLS grid
    pair/cam_i, pair/est_j camera i at the origin and camera j as estimated, in camera i's frame (OpenCV axes),
                           the baseline drawn at unit length (relative translations are known up to scale);
                           the runner's probe adds pair/ref_j, the reference camera j at the same unit length.
Scrubbing the `frame` timeline steps through the pairs.
"""

from __future__ import annotations

import numpy as np

FLOW_GRID_CELLS = 24
PAIR_CAM_I_COLOR = (230, 230, 230)


def flow_to_rgb(flow: np.ndarray, max_magnitude: float | None = None) -> np.ndarray:
    """Colour-code optical flow. flow: (H, W, 2) pixels (u right, v down) -> (H, W, 3) uint8 RGB.

    HSV coding as in the OpenCV/Middlebury visualisations: hue = direction (atan2(v, u), full circle), saturation
    full, value = magnitude / max_magnitude clipped to 1 (max_magnitude defaults to the 99th percentile of the
    finite magnitudes, so a few outliers do not wash the image out). Zero flow and non-finite flow are black.
    """
    import cv2

    flow = np.asarray(flow, dtype=np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow has shape {flow.shape}, expected (H, W, 2)")
    finite = np.isfinite(flow).all(axis=2)
    u = np.where(finite, flow[..., 0], 0.0)
    v = np.where(finite, flow[..., 1], 0.0)
    magnitude = np.hypot(u, v)
    if max_magnitude is None:
        max_magnitude = float(np.percentile(magnitude[finite], 99)) if finite.any() else 0.0
    scale = 1.0 / max_magnitude if max_magnitude > 0 else 0.0
    angle_deg = (np.degrees(np.arctan2(v, u)) + 360.0) % 360.0
    hsv = np.empty(flow.shape[:2] + (3,), dtype=np.uint8)
    hsv[..., 0] = np.round(angle_deg / 2.0).astype(np.uint16) % 180  # OpenCV 8-bit hue is degrees / 2
    hsv[..., 1] = 255
    hsv[..., 2] = np.clip(magnitude * scale * 255.0, 0, 255).astype(np.uint8)
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)


def log_flow(recorder, i: int, j: int, flow: np.ndarray, image: np.ndarray | None = None) -> None:
    """Flow (H, W, 2) from image i to j at `flow/<i>_<j>` at the current time, with arrows and the source image."""
    if not recorder.enabled:
        return
    import rerun as rr

    flow = np.asarray(flow, dtype=np.float32)
    base = recorder.namespaced(f"flow/{int(i)}_{int(j)}")
    recorder.log_image(base, flow_to_rgb(flow), tab="flow", namespace=False,
                       opacity=0.6 if image is not None else 1.0, draw_order=0.0)
    if image is not None:
        recorder.log_image(f"{base}/image", image, namespace=False, view=False, draw_order=-10.0)
    h, w = flow.shape[:2]
    stride = max(1, max(h, w) // FLOW_GRID_CELLS)
    ys, xs = np.mgrid[stride // 2 : h : stride, stride // 2 : w : stride]
    vectors = flow[ys, xs].reshape(-1, 2)
    origins = np.stack([xs, ys], axis=-1).reshape(-1, 2).astype(np.float32)
    keep = np.isfinite(vectors).all(axis=1)
    recorder.log(f"{base}/arrows", rr.Arrows2D(origins=origins[keep], vectors=vectors[keep],
                                                colors=[(255, 255, 255)], draw_order=10.0))


def unit_baseline(i_from_j: np.ndarray | None) -> np.ndarray | None:
    """i_from_j (4, 4) with its translation scaled to unit length; None for None or a non-finite pose."""
    if i_from_j is None:
        return None
    pose = np.asarray(i_from_j, dtype=np.float64).copy()
    if not np.isfinite(pose).all():
        return None
    n = float(np.linalg.norm(pose[:3, 3]))
    if n > 1e-12:
        pose[:3, 3] /= n
    return pose


def log_pair(recorder, i: int, j: int, est_i_from_j: np.ndarray | None, K_i: np.ndarray, K_j: np.ndarray,
             size_wh: tuple[int, int]) -> None:
    """One pair's estimated relative pose at `pair/`: camera i at the origin, camera j as estimated (unit baseline)
    in the method's colour, and the baseline segment; None clears the estimate (a pair the method could not fit)."""
    if not recorder.enabled:
        return
    import rerun as rr

    root = recorder.namespaced("pair")
    if recorder.first_time(root):
        recorder.log(root, rr.ViewCoordinates.RDF, static=True)  # camera i's axes, as `world` has
        recorder.add_view("pair", root, kind="3d")
    recorder.log_camera_at(f"{root}/cam_i", np.eye(4), K_i, size_wh, 0.5, PAIR_CAM_I_COLOR)
    est = unit_baseline(est_i_from_j)
    if est is None:
        recorder.log(f"{root}/est_j", rr.Clear(recursive=True))
        recorder.log(f"{root}/baseline_est", rr.Clear(recursive=False))
        return
    color = recorder.color
    recorder.log_camera_at(f"{root}/est_j", est, K_j, size_wh, 0.5, color)
    # a sibling of est_j, not its child: est_j carries a transform, the segment is in camera i's frame
    recorder.log(f"{root}/baseline_est", rr.LineStrips3D([np.stack([np.zeros(3), est[:3, 3]])], colors=[color]))
