"""Image validation, decoding and downscaling for suction planning (pure, arrays in/out)."""

from __future__ import annotations

import math
import re
from typing import Literal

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
            + (" (grayscale: colour is needed to find blood)" if image.ndim == 2 else "")
        )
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
    return np.asarray(cv2.resize(image, size, interpolation=cv2.INTER_AREA))


def to_work_px(pts: np.ndarray, sxy: tuple[float, float]) -> np.ndarray:
    """Original-image pixels -> downscaled-copy pixels (centres at integers in both)."""
    return np.asarray((np.asarray(pts, float) + 0.5) * np.asarray(sxy) - 0.5)


def to_orig_px(pts: np.ndarray, sxy: tuple[float, float]) -> np.ndarray:
    """Downscaled-copy pixels -> original-image pixels (inverse of ``to_work_px``)."""
    return np.asarray((np.asarray(pts, float) + 0.5) / np.asarray(sxy) - 0.5)


class ImageTooLarge(InvalidInputError):
    """The image is bigger (bytes or pixels) than the configured limit (HTTP 413)."""


class UnsupportedImage(InvalidInputError):
    """Not an image of an accepted format, or its header is unreadable (HTTP 415)."""


ACCEPTED_FORMATS = ("PNG", "JPEG", "WebP", "BMP", "TIFF", "GIF", "PNM")
_MAX_SIDE_PX = 65_535


def _mpx(n: int) -> str:
    return f"{n / 1e6:.1f} Mpx ({n * 3 / 1e6:.0f} MB as 8-bit RGB)"


def decode_image(data: bytes, *, max_bytes: int = 20_000_000, max_pixels: int = 40_000_000) -> np.ndarray:
    """Decode PNG/JPEG/WebP/BMP/TIFF/GIF/PNM bytes to (H, W, 3) uint8 RGB.

    The width and height are read from the format's own header (``image_header``) and checked
    against ``max_pixels`` before the decoder runs: a decompression bomb is refused in
    microseconds, and decoding holds at most the output plus its RGB copy (~2 x 3 B/px of
    the limit). Other formats are refused (UnsupportedImage) before they reach a decoder.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InvalidInputError(f"image data must be bytes, got {type(data).__name__}")
    n = len(data)
    if n == 0:
        raise UnsupportedImage("image data is empty (0 bytes)")
    if n > max_bytes:
        raise ImageTooLarge(f"image is {n / 1e6:.1f} MB ({n} bytes), limit is {max_bytes / 1e6:.1f} MB")
    data = bytes(data)
    fmt, w, h = image_header(data)
    if w * h > max_pixels:
        raise ImageTooLarge(
            f"{fmt} image is {w}x{h} px, limit is {_mpx(max_pixels)}; this one is {_mpx(w * h)} "
            "(refused from its header, before decoding)"
        )
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise UnsupportedImage(f"could not decode {n} bytes as {fmt} ({w}x{h} px in its header): the file is damaged")
    if img.shape[0] * img.shape[1] > max_pixels:  # the decoder disagreed with the header: refuse anyway
        raise ImageTooLarge(f"image decoded to {img.shape[1]}x{img.shape[0]} px, limit is {_mpx(max_pixels)}")
    return np.ascontiguousarray(img[:, :, ::-1])


def image_header(head: bytes) -> tuple[str, int, int]:
    """(format, width_px, height_px) from an image's header, without decoding it (the whole file
    is passed because a TIFF's directory may sit at its end; only a few bytes are read).

    Raises UnsupportedImage for formats outside ``ACCEPTED_FORMATS`` or an unreadable header.
    """
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        fmt, (w, h) = "PNG", _png(head)
    elif head[:3] == b"\xff\xd8\xff":
        fmt, (w, h) = "JPEG", _jpeg(head)
    elif head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        fmt, (w, h) = "WebP", _webp(head)
    elif head[:2] == b"BM":
        fmt, (w, h) = "BMP", _bmp(head)
    elif head[:4] in (b"II*\x00", b"MM\x00*"):
        fmt, (w, h) = "TIFF", _tiff(head)
    elif head[:6] in (b"GIF87a", b"GIF89a"):
        fmt, (w, h) = "GIF", _gif(head)
    elif len(head) > 2 and head[0:1] == b"P" and head[1:2] in b"123456" and head[2:3].isspace():
        fmt, (w, h) = "PNM", _pnm(head)
    else:
        raise UnsupportedImage(
            f"could not decode {len(head)} bytes as an image: not an accepted format (starts "
            f"with {head[:8]!r}); send one of " + ", ".join(ACCEPTED_FORMATS)
        )
    if not (0 < w <= _MAX_SIDE_PX and 0 < h <= _MAX_SIDE_PX):
        raise UnsupportedImage(f"{fmt} header gives {w}x{h} px: each side must be 1..{_MAX_SIDE_PX} px")
    return fmt, w, h


def _need(head: bytes, n: int, fmt: str) -> None:
    if len(head) < n:
        raise UnsupportedImage(f"{fmt} header is cut short ({len(head)} bytes)")


def _png(b: bytes) -> tuple[int, int]:
    _need(b, 24, "PNG")
    if b[12:16] != b"IHDR":
        raise UnsupportedImage("PNG without IHDR as its first chunk")
    return int.from_bytes(b[16:20], "big"), int.from_bytes(b[20:24], "big")


_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg(b: bytes) -> tuple[int, int]:
    i = 2
    while i + 4 <= len(b):
        if b[i] != 0xFF:
            raise UnsupportedImage(f"JPEG marker expected at byte {i}")
        m = b[i + 1]
        if m == 0xFF:  # fill byte
            i += 1
            continue
        if m in (0xD8, 0x01) or 0xD0 <= m <= 0xD7:  # standalone markers
            i += 2
            continue
        seg = int.from_bytes(b[i + 2 : i + 4], "big")
        if m in _SOF:
            _need(b, i + 9, "JPEG")
            h, w = int.from_bytes(b[i + 5 : i + 7], "big"), int.from_bytes(b[i + 7 : i + 9], "big")
            if h == 0:
                raise UnsupportedImage("JPEG with its height deferred to a DNL marker is not accepted")
            return w, h
        if m == 0xDA or seg < 2:
            break
        i += 2 + seg
    raise UnsupportedImage("JPEG without a frame header (SOF) before its scan data")


def _webp(b: bytes) -> tuple[int, int]:
    _need(b, 30, "WebP")
    chunk = b[12:16]
    if chunk == b"VP8 ":
        return int.from_bytes(b[26:28], "little") & 0x3FFF, int.from_bytes(b[28:30], "little") & 0x3FFF
    if chunk == b"VP8L":
        v = int.from_bytes(b[21:25], "little")
        return (v & 0x3FFF) + 1, ((v >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":
        return int.from_bytes(b[24:27], "little") + 1, int.from_bytes(b[27:30], "little") + 1
    raise UnsupportedImage(f"WebP with an unknown first chunk {chunk!r}")


def _bmp(b: bytes) -> tuple[int, int]:
    _need(b, 26, "BMP")
    if int.from_bytes(b[14:18], "little") == 12:  # OS/2 BITMAPCOREHEADER: 16-bit sides
        return int.from_bytes(b[18:20], "little"), int.from_bytes(b[20:22], "little")
    w = int.from_bytes(b[18:22], "little", signed=True)
    h = int.from_bytes(b[22:26], "little", signed=True)
    return w, abs(h)  # a negative height is a top-down bitmap


def _tiff(b: bytes) -> tuple[int, int]:
    end: Literal["little", "big"] = "little" if b[:2] == b"II" else "big"
    _need(b, 8, "TIFF")
    off = int.from_bytes(b[4:8], end)
    if off + 2 > len(b):
        raise UnsupportedImage(f"TIFF first directory at byte {off}: beyond the end of the file ({len(b)} bytes)")
    n = int.from_bytes(b[off : off + 2], end)
    tags: dict[int, int] = {}
    for k in range(n):
        e = off + 2 + 12 * k
        if e + 12 > len(b):
            break
        tag, typ = int.from_bytes(b[e : e + 2], end), int.from_bytes(b[e + 2 : e + 4], end)
        if tag in (256, 257):
            tags[tag] = int.from_bytes(b[e + 8 : e + 10] if typ == 3 else b[e + 8 : e + 12], end)
    if 256 not in tags or 257 not in tags:
        raise UnsupportedImage("TIFF directory without ImageWidth/ImageLength")
    return tags[256], tags[257]


def _gif(b: bytes) -> tuple[int, int]:
    _need(b, 10, "GIF")
    return int.from_bytes(b[6:8], "little"), int.from_bytes(b[8:10], "little")


def _pnm(b: bytes) -> tuple[int, int]:
    text = re.sub(rb"#[^\n]*", b" ", b[2:512])  # comments may sit between the numbers
    nums = re.findall(rb"\d+", text)
    if len(nums) < 2:
        raise UnsupportedImage("PNM header without width and height")
    return int(nums[0]), int(nums[1])
