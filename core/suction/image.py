"""Image validation, decoding and downscaling for suction planning (pure, arrays in/out)."""
from __future__ import annotations

import math

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

DEFAULT_MAX_PIXELS = 1_000_000
"""Planning resolution cap: larger images are planned on an INTER_AREA-downscaled copy."""


def as_rgb_uint8(image: object, *, name: str = "image") -> np.ndarray:
    """Return an (H, W, 3) uint8 RGB view/copy of ``image`` or raise InvalidInputError.

    Accepts uint8 RGB/RGBA, or float RGB in [0, 1]. Grayscale is refused: blood is found by colour.
    """
    if not isinstance(image, np.ndarray):
        raise InvalidInputError(f"{name} must be a numpy array (H, W, 3), got {type(image).__name__}")
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        raise InvalidInputError(
            f"{name} must have shape (H, W, 3) RGB, got shape {image.shape}"
            + (" (grayscale: colour is needed to find blood)" if image.ndim == 2 else ""))
    h, w = image.shape[:2]
    if h < 8 or w < 8:
        raise InvalidInputError(f"{name} is too small ({w}x{h} px); need at least 8x8")
    img = image[:, :, :3]
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img)
    if img.dtype.kind == "f":
        if not np.all(np.isfinite(img)):
            raise InvalidInputError(f"{name} contains NaN or inf")
        lo, hi = float(img.min()), float(img.max())
        if lo < 0.0 or hi > 1.0:
            raise InvalidInputError(f"float {name} must be in [0, 1], got range [{lo:.3g}, {hi:.3g}]")
        return np.round(img * 255.0).astype(np.uint8)
    raise InvalidInputError(f"{name} dtype must be uint8 or float in [0, 1], got {img.dtype}")


def work_scale(shape: tuple[int, ...], max_pixels: int) -> float:
    """Scale factor (<= 1) that brings an image of ``shape`` under ``max_pixels``."""
    if max_pixels < 64:
        raise InvalidInputError(f"max_pixels must be >= 64, got {max_pixels}")
    n = shape[0] * shape[1]
    return 1.0 if n <= max_pixels else math.sqrt(max_pixels / n)


def downscale(image: np.ndarray, scale: float) -> np.ndarray:
    """INTER_AREA resize by ``scale`` (identity when scale == 1)."""
    if scale >= 1.0:
        return image
    h, w = image.shape[:2]
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def to_work_px(pts: np.ndarray, sxy: tuple[float, float]) -> np.ndarray:
    """Original-image pixels -> downscaled-copy pixels (centres at integers in both)."""
    return (np.asarray(pts, float) + 0.5) * np.asarray(sxy) - 0.5


def to_orig_px(pts: np.ndarray, sxy: tuple[float, float]) -> np.ndarray:
    return (np.asarray(pts, float) + 0.5) / np.asarray(sxy) - 0.5


def decode_image(data: bytes, *, max_bytes: int = 20_000_000, max_pixels: int = 40_000_000) -> np.ndarray:
    """Decode PNG/JPEG/... bytes to (H, W, 3) uint8 RGB. Raises InvalidInputError saying why not.

    The pixel cap is checked from the header before the full decode where OpenCV allows it
    (cv2.IMREAD_REDUCED is not used: we refuse rather than silently shrink).
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"image data must be bytes, got {type(data).__name__}")
    n = len(data)
    if n == 0:
        raise InvalidInputError("image data is empty (0 bytes)")
    if n > max_bytes:
        raise InvalidInputError(f"image is {n} bytes, limit is {max_bytes}")
    buf = np.frombuffer(bytes(data), dtype=np.uint8)
    w, h = _header_size(bytes(data[:64]))
    if w and h and w * h > max_pixels:
        raise InvalidInputError(f"image is {w}x{h} = {w * h} px, limit is {max_pixels}")
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None:
        raise InvalidInputError(
            f"could not decode {n} bytes as an image (starts with {bytes(data[:8])!r}); send PNG or JPEG")
    if img.shape[0] * img.shape[1] > max_pixels:
        raise InvalidInputError(f"image is {img.shape[1]}x{img.shape[0]} px, limit is {max_pixels}")
    return np.ascontiguousarray(img[:, :, ::-1])


def _header_size(head: bytes) -> tuple[int, int]:
    """Width/height from a PNG header (0, 0 if unknown): a cheap decompression-bomb guard."""
    if head[:8] == b"\x89PNG\r\n\x1a\n" and len(head) >= 24:
        return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    return 0, 0
