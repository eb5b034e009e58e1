"""Image reading for the loaders: any PNG/JPEG cv2 decodes -> uint8 RGB, with one-line errors.

cv2 returns BGR(A), 8- or 16-bit, or single-channel; every loader wants the same uint8 RGB (H, W, 3), and
the Blender loader additionally wants the alpha channel to composite on a background.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from harness.core.errors import HarnessError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def _decode(path: Path) -> np.ndarray:
    """cv2.imread(IMREAD_UNCHANGED) with the reason spelled out when it fails. Returns cv2's array (BGR(A) order)."""
    path = Path(path)
    if not path.is_file():
        raise HarnessError(f"{path}: cannot read image (file not found)")
    if path.stat().st_size == 0:
        raise HarnessError(f"{path}: cannot read image (empty file)")
    # imdecode from bytes rather than imread(path): same decoders, but no cv2 warning lines on stderr.
    data = np.fromfile(str(path), dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None or image.size == 0:
        raise HarnessError(f"{path}: cannot read image (corrupt or not a PNG/JPEG that OpenCV can decode)")
    return image


def _to_unit_float(image: np.ndarray, path: Path) -> np.ndarray:
    """Any cv2 dtype -> float32 in [0, 1] (uint8 / 255, uint16 / 65535, float clipped)."""
    if image.dtype == np.uint8:
        return image.astype(np.float32) / 255.0
    if image.dtype == np.uint16:
        return image.astype(np.float32) / 65535.0
    if np.issubdtype(image.dtype, np.floating):
        return np.clip(np.nan_to_num(image.astype(np.float32)), 0.0, 1.0)
    raise HarnessError(f"{path}: cannot read image (unsupported pixel type {image.dtype})")


def _to_uint8(image: np.ndarray, path: Path) -> np.ndarray:
    if image.dtype == np.uint8:
        return image
    return np.round(_to_unit_float(image, path) * 255.0).astype(np.uint8)


def _channels_to_rgba(image: np.ndarray, path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """cv2 array (H, W) / (H, W, 1|3|4) BGR(A) -> (RGB (H, W, 3), alpha (H, W) or None), same dtype."""
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 2, 3, 4):
        raise HarnessError(f"{path}: cannot read image (unsupported shape {image.shape})")
    c = image.shape[2]
    if c in (1, 2):  # gray, gray + alpha
        rgb = np.repeat(image[:, :, :1], 3, axis=2)
        return rgb, (image[:, :, 1] if c == 2 else None)
    rgb = image[:, :, 2::-1]  # BGR -> RGB
    return rgb, (image[:, :, 3] if c == 4 else None)


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as uint8 RGB (H, W, 3).

    Gray images are replicated to three channels, an alpha channel is dropped (use `read_image_rgba` to
    composite it), 16-bit images are rounded to 8 bits. Raises HarnessError "<path>: cannot read image (...)"
    for a missing, empty or undecodable file.
    """
    path = Path(path)
    rgb, _ = _channels_to_rgba(_decode(path), path)
    return np.ascontiguousarray(_to_uint8(rgb, path))


def read_image_rgba(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read an image as float32 RGB (H, W, 3) in [0, 1] and its alpha (H, W) in [0, 1] (None if it has none).

    Floats so that compositing (`rgb * a + bg * (1 - a)`) happens before rounding to 8 bits.
    """
    path = Path(path)
    rgb, alpha = _channels_to_rgba(_decode(path), path)
    return (
        np.ascontiguousarray(_to_unit_float(rgb, path)),
        None if alpha is None else np.ascontiguousarray(_to_unit_float(alpha, path)),
    )


def float_to_uint8(image: np.ndarray) -> np.ndarray:
    """float image in [0, 1] -> uint8 (rounded, clipped)."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def list_images(folder: str | Path) -> list[Path]:
    """Image files (png/jpg/jpeg, any case) directly in `folder`, sorted by file name.

    Plain lexicographic order, as LLFF/NeRF pair poses_bounds rows with `sorted(os.listdir(...))`.
    Raises HarnessError if `folder` is not a directory.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise HarnessError(f"{folder}: image folder not found")
    return sorted(
        (p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")),
        key=lambda p: p.name,
    )
