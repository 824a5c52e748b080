"""Fixtures for the security tests: decompression bombs of every accepted image format (a small
real image whose header claims a huge size), the shipped demo recording, peak-memory probes."""

from __future__ import annotations

import re
import struct
import time
import zlib
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEMO = sorted((ROOT / "recordings").glob("*.jsonl"))[0]


def _small(ext: str) -> bytes:
    img = (np.random.default_rng(0).random((16, 24, 3)) * 255).astype(np.uint8)
    ok, b = cv2.imencode(ext, img)
    assert ok, ext
    return b.tobytes()


def png_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".png"))
    b[16:20], b[20:24] = w.to_bytes(4, "big"), h.to_bytes(4, "big")
    b[29:33] = zlib.crc32(bytes(b[12:29])).to_bytes(4, "big")  # IHDR CRC, so libpng trusts it
    return bytes(b)


def jpeg_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".jpg"))
    i = 2
    while True:
        m, seg = b[i + 1], int.from_bytes(b[i + 2 : i + 4], "big")
        if m in (0xC0, 0xC1, 0xC2):
            b[i + 5 : i + 7], b[i + 7 : i + 9] = h.to_bytes(2, "big"), w.to_bytes(2, "big")
            return bytes(b)
        i += 2 + seg


def webp_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".webp"))
    if b[12:16] == b"VP8L":  # lossless: 14 bits each of width-1 and height-1 after the 0x2f signature
        v = int.from_bytes(b[21:25], "little")
        v = (v & ~0x0FFFFFFF) | ((w - 1) & 0x3FFF) | (((h - 1) & 0x3FFF) << 14)
        b[21:25] = v.to_bytes(4, "little")
    else:
        assert b[12:16] == b"VP8 "
        b[26:28] = (w & 0x3FFF).to_bytes(2, "little")
        b[28:30] = (h & 0x3FFF).to_bytes(2, "little")
    return bytes(b)


def bmp_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".bmp"))
    b[18:22], b[22:26] = struct.pack("<i", w), struct.pack("<i", h)
    return bytes(b)


def tiff_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".tiff"))
    off = int.from_bytes(b[4:8], "little")
    for k in range(int.from_bytes(b[off : off + 2], "little")):
        e = off + 2 + 12 * k
        tag, typ = int.from_bytes(b[e : e + 2], "little"), int.from_bytes(b[e + 2 : e + 4], "little")
        if tag in (256, 257):
            v = w if tag == 256 else h
            b[e + 8 : e + 12] = (v.to_bytes(2, "little") + b"\0\0") if typ == 3 else v.to_bytes(4, "little")
    return bytes(b)


def gif_bomb(w: int, h: int) -> bytes:
    b = bytearray(_small(".gif"))
    b[6:8], b[8:10] = w.to_bytes(2, "little"), h.to_bytes(2, "little")
    return bytes(b)


def pnm_bomb(w: int, h: int) -> bytes:
    b = _small(".ppm")
    return re.sub(rb"^P6\s+\d+\s+\d+", f"P6\n{w} {h}".encode(), b, count=1)


BOMBS = {
    "PNG": png_bomb,
    "JPEG": jpeg_bomb,
    "WebP": webp_bomb,
    "BMP": bmp_bomb,
    "TIFF": tiff_bomb,
    "GIF": gif_bomb,
    "PNM": pnm_bomb,
}
# 20000 x 20000 (the JPEG) where the format's header can say so; WebP's header stops at 16384
BOMB_SIZE = {"WebP": (16384, 16384), "GIF": (65535, 65535), "TIFF": (20000, 20000)}


def peak_rss_mb_during(fn) -> tuple[float, float, object]:
    """(seconds, peak RSS growth in MB, result or exception) of ``fn()``: the kernel's high-water
    mark is reset first (/proc/self/clear_refs), so each call is measured on its own."""

    def hwm_kb() -> int:
        txt = Path("/proc/self/status").read_text()
        return int(re.search(r"VmHWM:\s+(\d+)", txt).group(1))

    def rss_kb() -> int:
        txt = Path("/proc/self/status").read_text()
        return int(re.search(r"VmRSS:\s+(\d+)", txt).group(1))

    Path("/proc/self/clear_refs").write_text("5")
    base = rss_kb()
    t0 = time.perf_counter()
    try:
        out: object = fn()
    except Exception as exc:  # the refusal is the expected outcome
        out = exc
    dt = time.perf_counter() - t0
    return dt, (hwm_kb() - base) / 1024.0, out
