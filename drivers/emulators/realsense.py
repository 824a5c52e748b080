"""A RealSense D435 stand-in built on ``rs.software_device()``: real librealsense framesets.

Depth (z16, 1 mm units) and colour (rgb8) share intrinsics and identity extrinsics, so
``rs.align`` runs its real code path. A feeder thread injects frames at ``fps_hz``;
``pause()`` stops frames (a stalled camera), ``resume()`` restarts them.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import numpy as np


def plane_scene(width: int, height: int, seq: int) -> tuple[np.ndarray, np.ndarray]:
    """Depth: a plane at 400 mm with a 300 mm square in the centre; colour: a moving blue dot."""
    depth = np.full((height, width), 400, np.uint16)
    depth[height // 3 : 2 * height // 3, width // 3 : 2 * width // 3] = 300
    color = np.full((height, width, 3), 90, np.uint8)
    cx = (seq * 3) % width
    color[height // 2 - 2 : height // 2 + 3, max(cx - 2, 0) : cx + 3] = (20, 40, 230)
    return depth, color


class SoftwareRealSense:
    """Frame source with the ``start()/wait_for_frames(ms)/stop()`` shape the camera driver uses."""

    def __init__(
        self,
        rs: Any,
        *,
        width_px: int = 64,
        height_px: int = 48,
        fps_hz: int = 30,
        fx_px: float = 60.0,
        fy_px: float = 60.0,
        scene: Callable[[int, int, int], tuple[np.ndarray, np.ndarray]] = plane_scene,
    ) -> None:
        self._rs = rs
        self.width, self.height, self.fps = width_px, height_px, fps_hz
        self._fx, self._fy = fx_px, fy_px
        self._scene = scene
        self.depth_scale = 0.001
        self._stop = threading.Event()
        self._paused = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames_sent = 0

    def _intrinsics(self) -> Any:
        i = self._rs.intrinsics()
        i.width, i.height = self.width, self.height
        i.ppx, i.ppy = self.width / 2.0, self.height / 2.0
        i.fx, i.fy = self._fx, self._fy
        i.model = self._rs.distortion.none
        i.coeffs = [0.0] * 5
        return i

    def _stream(self, kind: Any, uid: int, bpp: int, fmt: Any) -> Any:
        vs = self._rs.video_stream()
        vs.type, vs.index, vs.uid = kind, 0, uid
        vs.width, vs.height, vs.fps, vs.bpp, vs.fmt = self.width, self.height, self.fps, bpp, fmt
        vs.intrinsics = self._intrinsics()
        return vs

    def start(self) -> None:
        """Create the software device (depth + colour sensors) and start feeding frames."""
        rs = self._rs
        self._dev = rs.software_device()
        self._ds, self._cs = self._dev.add_sensor("Depth"), self._dev.add_sensor("Color")
        self._dp = self._ds.add_video_stream(self._stream(rs.stream.depth, 0, 2, rs.format.z16))
        self._cp = self._cs.add_video_stream(self._stream(rs.stream.color, 1, 3, rs.format.rgb8))
        self._ds.add_read_only_option(rs.option.depth_units, self.depth_scale)
        ex = rs.extrinsics()
        ex.rotation, ex.translation = [1, 0, 0, 0, 1, 0, 0, 0, 1], [0, 0, 0]
        self._dp.register_extrinsics_to(self._cp, ex)
        self._dev.create_matcher(rs.matchers.default)
        self._sync = rs.syncer()
        self._ds.open(self._dp)
        self._cs.open(self._cp)
        self._ds.start(self._sync)
        self._cs.start(self._sync)
        self._stop.clear()
        self._thread = threading.Thread(target=self._feed, name="software-realsense", daemon=True)
        self._thread.start()

    def wait_for_frames(self, timeout_ms: int) -> Any:
        """The next synced depth + colour ``rs.frameset`` (RuntimeError after ``timeout_ms``)."""
        return self._sync.wait_for_frames(timeout_ms)

    def pause(self) -> None:
        """Stop sending frames (the camera then times out) until ``resume``."""
        self._paused.set()

    def resume(self) -> None:
        """Send frames again after ``pause``."""
        self._paused.clear()

    def stop(self) -> None:
        """Stop the feeder thread and the sensors (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        for s in (getattr(self, "_ds", None), getattr(self, "_cs", None)):
            if s is not None:
                try:
                    s.stop()
                    s.close()
                except RuntimeError:
                    pass

    def _frame(self, pixels: np.ndarray, bpp: int, profile: Any, k: int, ts_ms: float) -> Any:
        f = self._rs.software_video_frame()
        f.pixels = pixels
        f.bpp, f.stride = bpp, bpp * self.width
        f.timestamp, f.domain, f.frame_number = ts_ms, self._rs.timestamp_domain.system_time, k
        f.profile = profile.as_video_stream_profile()
        return f

    def _feed(self) -> None:
        period = 1.0 / self.fps
        k = 0
        while not self._stop.wait(period):
            if self._paused.is_set():
                continue
            depth, color = self._scene(self.width, self.height, k)
            ts = k * period * 1000.0
            self._ds.on_video_frame(self._frame(np.ascontiguousarray(depth), 2, self._dp, k, ts))
            self._cs.on_video_frame(self._frame(np.ascontiguousarray(color), 3, self._cp, k, ts))
            k += 1
            self.frames_sent = k
