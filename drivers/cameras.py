"""Cameras: RealSense D435 (colour + depth aligned to colour, mm) and a plain OpenCV colour camera.

A background grabber thread fills the newest ``Frame``; ``latest()`` never blocks. Frames
older than the config's ``frame_timeout_s`` are the caller's staleness problem (check
``t_s``); a grabber that cannot get frames for that long records a ``CommunicationError``
in ``error``, and one that died raises it from ``latest()``. SDKs are imported in ``open()``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vertip.core.errors import CommunicationError, DeviceError
from vertip.core.types import Frame, Intrinsics
from vertip.drivers.hwconfig import EndoscopeConfig, RealSenseConfig

log = logging.getLogger(__name__)


class _Grabber:
    """Shared thread + latest-frame slot."""

    def __init__(self, name: str, timeout_s: float, clock: Callable[[], float]) -> None:
        self._name = name
        self._timeout_s = timeout_s
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: Frame | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: Exception | None = None
        self.error: Exception | None = None
        self.stats = {"frames": 0, "timeouts": 0, "partial": 0}
        self._last_ok_s = 0.0

    def _start(self, target: Callable[[], None]) -> None:
        self._stop.clear()
        self._fatal = self.error = None
        self._last_ok_s = self._clock()
        self._thread = threading.Thread(target=self._guarded, args=(target,), name=self._name, daemon=True)
        self._thread.start()

    def _guarded(self, target: Callable[[], None]) -> None:
        try:
            target()
        except Exception as exc:  # the device died: keep it for latest()
            self._fatal = CommunicationError(f"{self._name} grabber stopped: {exc}")
            log.exception("%s grabber stopped", self._name)

    def _publish(self, frame: Frame) -> None:
        with self._lock:
            self._latest = frame
        self.stats["frames"] += 1
        self._last_ok_s = frame.t_s
        self.error = None

    def _missed(self, what: str) -> None:
        self.stats["timeouts"] += 1
        if self._clock() - self._last_ok_s > self._timeout_s:
            self.error = CommunicationError(f"{self._name}: no frame for > {self._timeout_s} s ({what})")

    def latest(self) -> Frame | None:
        """Newest frame (None before the first); raises the error that stopped the grabber."""
        if self._fatal is not None:
            raise self._fatal
        with self._lock:
            return self._latest

    def _join(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self._timeout_s + 1.0)
            self._thread = None


class _PipelineSource:
    """The real device through ``rs.pipeline`` (not exercised without hardware)."""

    def __init__(self, rs: Any, config: RealSenseConfig) -> None:
        self._rs, self._cfg = rs, config
        self.depth_scale = 0.001

    def start(self) -> None:
        """Start colour and depth streams at the configured size and rate; sets ``depth_scale``."""
        rs, c = self._rs, self._cfg
        found = [d.get_info(rs.camera_info.serial_number) for d in rs.context().query_devices()]
        if not found or (c.serial and c.serial not in found):  # fail fast: pipeline.start() waits ~15 s
            raise RuntimeError(f"RealSense {c.serial or '(any)'} not connected; found {found}")
        self._pipe = rs.pipeline()
        rc = rs.config()
        if c.serial:
            rc.enable_device(c.serial)
        rc.enable_stream(rs.stream.depth, c.width_px, c.height_px, rs.format.z16, c.fps_hz)
        rc.enable_stream(rs.stream.color, c.width_px, c.height_px, rs.format.rgb8, c.fps_hz)
        profile = self._pipe.start(rc)
        self.depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()

    def wait_for_frames(self, timeout_ms: int) -> Any:
        """The next ``rs.composite_frame`` (raises RuntimeError after ``timeout_ms``)."""
        return self._pipe.wait_for_frames(timeout_ms)

    def stop(self) -> None:
        """Stop the pipeline."""
        self._pipe.stop()


def capture_age_s(rs: Any, frame: Any, *, now_s: float | None = None, max_age_s: float = 0.5) -> float:
    """How long ago the sensor captured ``frame``, from its timestamp when that is on the host's
    clock (system or global time domain, ms since the epoch); 0 for the camera's own clock or an
    implausible stamp (then the arrival time stands in for the capture time)."""
    try:
        domain, ts_ms = frame.get_frame_timestamp_domain(), float(frame.get_timestamp())
    except (AttributeError, RuntimeError, TypeError, ValueError):
        return 0.0
    if domain not in (rs.timestamp_domain.system_time, rs.timestamp_domain.global_time):
        return 0.0
    age = (time.time() if now_s is None else now_s) - ts_ms / 1e3
    return age if 0.0 <= age <= max_age_s else 0.0


class RealSenseCamera(_Grabber):
    """D435: colour (RGB) + depth aligned to colour in mm (float32, 0 = no depth).

    ``source_factory(rs)`` replaces the device (tests: ``emulators.realsense.SoftwareRealSense``).
    """

    def __init__(
        self,
        config: RealSenseConfig,
        *,
        clock: Callable[[], float] = time.monotonic,
        source_factory: Callable[[Any], Any] | None = None,
    ) -> None:
        super().__init__("realsense", config.frame_timeout_s, clock)
        self.config = config
        self.intrinsics = Intrinsics(config.width_px, config.height_px, 0.0, 0.0, 0.0, 0.0)
        self._factory = source_factory
        self._source: Any = None  # _PipelineSource, or what source_factory made (tests), while open
        self._seq = 0

    def open(self) -> None:
        """Start the device (or the factory's source) and the grabber thread; typed errors."""
        if self._source is not None:
            return
        try:
            import pyrealsense2 as rs  # lazy: optional extra
        except ImportError as exc:
            raise DeviceError(f"pyrealsense2 is not installed (pip install vertip[realsense]): {exc}") from None
        self._rs = rs
        source = self._factory(rs) if self._factory else _PipelineSource(rs, self.config)
        try:
            source.start()
        except RuntimeError as exc:
            raise CommunicationError(f"cannot start RealSense {self.config.serial or '(first)'}: {exc}") from None
        self._source = source
        self._align = rs.align(rs.stream.color)
        self._start(self._grab)

    def _grab(self) -> None:
        timeout_ms = int(self._timeout_s * 1000)
        scale_mm = float(self._source.depth_scale) * 1000.0
        while not self._stop.is_set():
            try:
                fs = self._source.wait_for_frames(timeout_ms)
            except RuntimeError as exc:  # librealsense reports a timeout this way
                self._missed(str(exc))
                continue
            if not (fs.get_depth_frame() and fs.get_color_frame()):
                self.stats["partial"] += 1
                continue
            aligned = self._align.process(fs)
            depth_f, color_f = aligned.get_depth_frame(), aligned.get_color_frame()
            if not (depth_f and color_f):
                self.stats["partial"] += 1
                continue
            depth_mm = np.asanyarray(depth_f.get_data()).astype(np.float32) * np.float32(scale_mm)
            color = np.array(np.asanyarray(color_f.get_data()), dtype=np.uint8, copy=True)
            i = color_f.profile.as_video_stream_profile().get_intrinsics()
            intr = Intrinsics(i.width, i.height, float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
            self.intrinsics = intr
            self._seq += 1
            t_s = self._clock() - capture_age_s(self._rs, color_f)  # the capture time, not the arrival
            self._publish(Frame(t_s=t_s, seq=self._seq, color_rgb=color, depth_mm=depth_mm, intrinsics=intr))

    def close(self) -> None:
        """Stop the grabber and the device (idempotent)."""
        source, self._source = self._source, None
        self._join()
        if source is not None:
            try:
                source.stop()
            except RuntimeError:
                pass


class OpenCVCamera(_Grabber):
    """Colour-only camera through ``cv2.VideoCapture`` (endoscope); frames converted to RGB."""

    def __init__(self, config: EndoscopeConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        super().__init__("opencv-camera", config.frame_timeout_s, clock)
        self.config = config
        self.intrinsics = self._intrinsics(config.width_px, config.height_px)
        self._cap: Any = None  # cv2.VideoCapture while open
        self._seq = 0

    def _intrinsics(self, w: int, h: int) -> Intrinsics:
        c = self.config
        return Intrinsics(w, h, c.fx_px or float(w), c.fy_px or float(w), c.cx_px or w / 2.0, c.cy_px or h / 2.0)

    def open(self) -> None:
        """Open ``config.device`` (index or path/URL) and start the grabber; typed errors."""
        if self._cap is not None:
            return
        import cv2  # lazy

        self._cv2 = cv2
        dev = self.config.device
        cap = cv2.VideoCapture(int(dev) if dev.isdigit() else dev)
        if not cap.isOpened():
            cap.release()
            raise CommunicationError(f"cannot open camera {dev!r}")
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.config.width_px)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.config.height_px)
        cap.set(cv2.CAP_PROP_FPS, self.config.fps_hz)
        self._cap = cap
        self._start(self._grab)

    def _grab(self) -> None:
        period = 1.0 / self.config.fps_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            ok, img = self._cap.read()
            if not ok or img is None:
                self._missed("read failed")
                self._stop.wait(min(period, 0.05))
                continue
            rgb = self._cv2.cvtColor(img, self._cv2.COLOR_BGR2RGB)
            h, w = rgb.shape[:2]
            if (w, h) != (self.intrinsics.width, self.intrinsics.height):
                self.intrinsics = self._intrinsics(w, h)
            self._seq += 1
            self._publish(
                Frame(t_s=self._clock(), seq=self._seq, color_rgb=rgb, depth_mm=None, intrinsics=self.intrinsics)
            )
            next_t += period  # pace file sources; live cameras block in read() anyway
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        """Stop the grabber and release the capture (idempotent)."""
        self._join()
        cap, self._cap = self._cap, None
        if cap is not None:
            cap.release()
