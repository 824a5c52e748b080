"""Marker tracking beside the tick: a worker thread tracks each new camera frame between ticks.

At 100 Hz on a 60 fps camera most ticks see no new frame, and the ticks that do paid the whole
tracking cost (about 1 ms at 848x480) on top of control, so the tick's p99 was set by the frames.
The worker looks for a new frame every millisecond and tracks it at once if the control thread is
between ticks with at least ``TRACK_MARGIN_S`` to go (so the two never share the GIL); the next
tick takes the finished measurement, which keeps the frame's own capture time. Waiting for the
end of a tick instead cost a tick of latency: star@11.25 at 100 Hz/60 fps went 0.66 -> 0.83 mm.
Manual-clock callers drive ``track_once`` themselves (see the tracking benchmark).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["TRACK_MARGIN_S", "TrackResult", "TrackingWorker"]

TRACK_MARGIN_S = 0.002  # start tracking only this long before the next tick (848x480: ~1 ms)


@dataclass(frozen=True)
class TrackResult:
    """One tracked frame: its sequence number, the measurement, or why tracking failed."""

    seq: int
    measurement: Any  # core.types.Measurement, or None when tracking raised
    error: str | None
    tracked_at_s: float  # time.monotonic() when tracking finished


class TrackingWorker:
    """Tracks each new frame of ``camera`` with ``tracker`` on its own thread.

    Every ``poll_s`` (and at :meth:`tick_ended`) the worker reads the camera's newest frame and, if
    it is new and ``may_start()`` allows, tracks it. :meth:`take` (the tick) returns the newest
    result once. Camera errors are ignored here: the tick's guarded camera read reports them."""

    def __init__(
        self,
        camera: Any,
        tracker: Any,
        *,
        may_start: Callable[[], bool] | None = None,
        poll_s: float = 0.001,
    ):
        self.camera, self.tracker = camera, tracker
        self.may_start = may_start  # None: always (tests); the console: between ticks, time to spare
        self.poll_s = poll_s
        self.tracked = 0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._out: TrackResult | None = None
        self._seq: int | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Start the tracking thread (no-op when it runs)."""
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="vertip-tracking", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        """Stop the tracking thread and wait for it (5 s at most)."""
        self._stop.set()
        self._wake.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)

    def tick_ended(self) -> None:
        """Control thread, at the end of each tick: the GIL is free until the next one."""
        self._wake.set()

    def take(self) -> TrackResult | None:
        """The newest result not yet taken (None: no new frame was tracked since the last call)."""
        with self._lock:
            out, self._out = self._out, None
        return out

    def track_once(self) -> TrackResult | None:
        """Track the camera's newest frame if it is new (the worker's body; tests call it directly)."""
        try:
            frame = self.camera.latest()
        except Exception:
            return None
        if frame is None or frame.seq == self._seq:
            return None
        self._seq = frame.seq
        try:
            meas, err = self.tracker.track(frame), None
        except Exception as exc:
            meas, err = None, f"{type(exc).__name__}: {exc}"
        self.tracked += 1
        result = TrackResult(seq=frame.seq, measurement=meas, error=err, tracked_at_s=time.monotonic())
        with self._lock:
            self._out = result
        return result

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.poll_s)
            self._wake.clear()
            if not self._stop.is_set() and (self.may_start is None or self.may_start()):
                self.track_once()
