"""Dense optical flow between two images (OpenCV DIS or Farneback), and flow error metrics. Pure functions, no I/O.

Convention: a flow field is (H, W, 2) float32 in pixels of image a: `flow[y, x] = (u_b - u_a, v_b - v_a)` for the
pixel (u_a, v_a) = (x, y) of image a, i.e. what `cv2.calcOpticalFlow*(prev=a, next=b)` returns. Pixel centres are
at integer coordinates (the harness convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from harness.core.options import Options, option

_DIS_PRESETS = {
    "ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST,
    "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
    "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM,
}


@dataclass(frozen=True)
class FlowOptions(Options):
    """The dense-flow options (a base of the flow methods' options; `dense_flow` reads these keys)."""

    flow_algorithm: str = option("dis", "dense flow: DIS with variational refinement, or Farneback",
                                 choices=("dis", "farneback"))
    flow_max_side: int = option(320, "images are downscaled so that max(W, H) <= this before the flow (0: full size)",
                                minimum=0)
    flow_dis_preset: str = option("medium", "DIS preset", choices=tuple(_DIS_PRESETS))
    flow_variational_iters: int = option(5, "DIS variational refinement iterations (0: off)", minimum=0)


# the same defaults as a plain dict, for dict-configured code (the transnet trainer's config)
FLOW_DEFAULTS: dict = FlowOptions().to_dict()


def gray_image(image: np.ndarray) -> np.ndarray:
    """uint8 (H, W) gray of an (H, W, 3) RGB or (H, W) image."""
    if image.ndim == 2:
        return np.ascontiguousarray(image, dtype=np.uint8)
    return cv2.cvtColor(np.ascontiguousarray(image, dtype=np.uint8), cv2.COLOR_RGB2GRAY)


def flow_config(config=None) -> dict:
    """The flow keys of `config` (a dict or an Options with those keys; missing ones from FLOW_DEFAULTS), checked.

    Raises ValueError on bad values (dict configs are not checked anywhere else).
    """
    cfg = {k: (config or {}).get(k, v) for k, v in FLOW_DEFAULTS.items()}
    if cfg["flow_algorithm"] not in ("dis", "farneback"):
        raise ValueError(f"flow_algorithm: '{cfg['flow_algorithm']}' is not one of dis, farneback")
    if cfg["flow_dis_preset"] not in _DIS_PRESETS:
        raise ValueError(f"flow_dis_preset: '{cfg['flow_dis_preset']}' is not one of {', '.join(_DIS_PRESETS)}")
    if int(cfg["flow_max_side"]) < 0 or int(cfg["flow_variational_iters"]) < 0:
        raise ValueError("flow_max_side and flow_variational_iters must be >= 0")
    return cfg


def dense_flow(image_a: np.ndarray, image_b: np.ndarray, config=None) -> np.ndarray:
    """Dense flow from image a to image b, (H, W, 2) float32 at the resolution of image a (see module docstring).

    image_a, image_b: uint8 (H, W, 3) RGB or (H, W) gray of the same size.
    config: a dict or Options with the keys of FLOW_DEFAULTS (others ignored; missing ones take the defaults). With `flow_max_side` > 0 the flow is computed on images
    downscaled so their longer side is at most that, then resized back and its vectors scaled, which trades a
    little accuracy for speed (the network works at a much lower resolution anyway).
    Deterministic: DIS and Farneback have no random state.
    """
    cfg = flow_config(config)
    a, b = gray_image(image_a), gray_image(image_b)
    if a.shape != b.shape:
        raise ValueError(f"dense_flow: images differ in size {a.shape} vs {b.shape}")
    h, w = a.shape
    max_side = int(cfg["flow_max_side"])
    scale = 1.0
    if max_side and max(h, w) > max_side:
        scale = max_side / max(h, w)
        size = (max(8, round(w * scale)), max(8, round(h * scale)))
        a = cv2.resize(a, size, interpolation=cv2.INTER_AREA)
        b = cv2.resize(b, size, interpolation=cv2.INTER_AREA)
    if cfg["flow_algorithm"] == "dis":
        dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[cfg["flow_dis_preset"]])
        dis.setVariationalRefinementIterations(int(cfg["flow_variational_iters"]))
        flow = dis.calc(a, b, None)
    else:
        flow = cv2.calcOpticalFlowFarneback(a, b, None, 0.5, 5, 15, 5, 7, 1.5, 0)
    flow = np.asarray(flow, dtype=np.float32)
    if scale != 1.0:
        sh, sw = flow.shape[:2]
        flow = cv2.resize(flow, (w, h), interpolation=cv2.INTER_LINEAR)
        flow[..., 0] *= w / sw
        flow[..., 1] *= h / sh
    return flow


def resize_flow(flow: np.ndarray, size_wh: tuple[int, int]) -> np.ndarray:
    """Resample a flow field (H, W, 2) to (h, w) = size_wh[::-1] and rescale its vectors to the new pixels."""
    h, w = flow.shape[:2]
    out = cv2.resize(np.ascontiguousarray(flow, dtype=np.float32), tuple(size_wh), interpolation=cv2.INTER_AREA)
    out[..., 0] *= size_wh[0] / w
    out[..., 1] *= size_wh[1] / h
    return out


def endpoint_error(flow: np.ndarray, flow_ref: np.ndarray, valid: np.ndarray | None = None) -> dict[str, float]:
    """End-point error statistics [px] of `flow` against `flow_ref` (both (H, W, 2)) over `valid` (H, W) bool.

    Returns {"epe_mean", "epe_median", "outlier_3px" (fraction with EPE > 3 px), "n_valid"}.
    """
    err = np.linalg.norm(np.asarray(flow, np.float64) - np.asarray(flow_ref, np.float64), axis=-1)
    mask = np.isfinite(err) if valid is None else (np.asarray(valid, bool) & np.isfinite(err))
    if not mask.any():
        return {"epe_mean": float("nan"), "epe_median": float("nan"), "outlier_3px": float("nan"), "n_valid": 0}
    e = err[mask]
    return {"epe_mean": float(e.mean()), "epe_median": float(np.median(e)),
            "outlier_3px": float(np.mean(e > 3.0)), "n_valid": int(mask.sum())}


def flow_correspondences(flow: np.ndarray, step: int = 8, border: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Correspondences sampled from a flow field on a regular grid.

    flow: (H, W, 2) flow from image a to image b. Returns uv_a, uv_b: (M, 2) float64 pixels, uv_b = uv_a + flow,
    keeping only points that land inside image b (at least `border` px from its edge) and are finite.
    """
    h, w = flow.shape[:2]
    ys, xs = np.mgrid[border:h - border:step, border:w - border:step]
    uv_a = np.stack([xs.ravel(), ys.ravel()], -1).astype(np.float64)
    f = flow[ys.ravel(), xs.ravel()].astype(np.float64)
    uv_b = uv_a + f
    ok = (np.isfinite(uv_b).all(1) & (uv_b[:, 0] >= border) & (uv_b[:, 0] <= w - 1 - border)
          & (uv_b[:, 1] >= border) & (uv_b[:, 1] <= h - 1 - border))
    return uv_a[ok], uv_b[ok]


def forward_backward_consistent(flow_ab: np.ndarray, flow_ba: np.ndarray, tol_px: float = 1.0) -> np.ndarray:
    """(H, W) bool: pixels of a whose flow a->b, followed back by b->a (sampled bilinearly), returns within tol_px."""
    h, w = flow_ab.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
    map_x = xs + flow_ab[..., 0]
    map_y = ys + flow_ab[..., 1]
    # replicate at the border: points outside image b are rejected by `inside`, and a constant NaN border would
    # also poison bilinear samples exactly on the last row/column
    back = cv2.remap(np.ascontiguousarray(flow_ba, np.float32), map_x, map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    err = np.linalg.norm(flow_ab + back, axis=-1)
    inside = (map_x >= 0) & (map_x <= w - 1) & (map_y >= 0) & (map_y <= h - 1)
    return inside & np.isfinite(err) & (err < tol_px)
