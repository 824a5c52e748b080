"""Endoscope frames in the run's recording, at a reduced rate, so a replay can show the field drain.

A daemon thread (``endoscope-record``) takes the newest endoscope frame every ``period_s`` while
the loop is recording a run and queues one row for the recorder::

    {"type": "endoscope", "t_s": <loop time, as the ticks>, "run_id": ..., "width": w, "height": h,
     "jpeg_b64": <JPEG, base64>}

The JPEG is encoded on the recorder's writer thread, not here and never on the control thread:
the row carries a ``LazyJpeg`` that the recorder's serialiser turns into text when it writes the
line (``dumps`` falls back to ``str()`` for objects it does not know). Readers that do not know
the row type skip it (server/recording.py reads tick, event and end rows only).
"""

from __future__ import annotations

import base64
import threading
import time
from typing import Any

import cv2
import numpy as np

PERIOD_S = 0.5  # 2 Hz
WIDTH_PX = 320  # frames are halved (640x480 -> 320x240): ~8-15 kB each at quality 60
QUALITY = 60


class LazyJpeg:
    """An RGB frame that becomes base64 JPEG text when serialised (``str``)."""

    __slots__ = ("rgb", "width")

    def __init__(self, rgb: np.ndarray, width: int = WIDTH_PX):
        self.rgb, self.width = rgb, int(width)

    def __str__(self) -> str:
        h, w = self.rgb.shape[:2]
        small = (
            self.rgb
            if w <= self.width
            else cv2.resize(self.rgb, (self.width, max(1, round(h * self.width / w))), interpolation=cv2.INTER_AREA)
        )
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(small, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, QUALITY])
        if not ok:
            raise ValueError("JPEG encoding failed")
        return base64.b64encode(buf.tobytes()).decode("ascii")


class EndoscopeRecorder:
    """Writes the newest endoscope frame into the active run's recording every ``period_s`` s, on its own thread."""

    def __init__(self, loop: Any, period_s: float = PERIOD_S):
        self.loop, self.period_s = loop, float(period_s)
        self.rows = 0
        self._last_seq: int | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def sample_once(self) -> bool:
        """Queue the newest frame for the active recording; False when nothing was queued."""
        rec = self.loop.recorder
        run = self.loop.run
        cam = getattr(self.loop.rig, "endoscope", None)
        if rec is None or run is None or cam is None:
            return False
        f = cam.latest()
        if f is None or f.seq == self._last_seq:
            return False
        self._last_seq = f.seq
        rgb = np.ascontiguousarray(f.color_rgb)
        rec.append(
            [
                {
                    "type": "endoscope",
                    "t_s": round(self.loop.clock() - self.loop.t0, 4),
                    "run_id": run.run_id,
                    "width": int(min(WIDTH_PX, rgb.shape[1])),
                    "height": int(rgb.shape[0] * min(WIDTH_PX, rgb.shape[1]) // rgb.shape[1]),
                    "jpeg_b64": LazyJpeg(rgb),
                }
            ]
        )
        self.rows += 1
        return True

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.sample_once()
            except Exception:  # a camera hiccup must not end the thread; the ticks say what failed
                time.sleep(self.period_s)

    def start(self) -> EndoscopeRecorder:
        """Start the ``endoscope-record`` daemon thread; returns self."""
        self._thread = threading.Thread(target=self._run, name="endoscope-record", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Ask the thread to stop (it ends within one period)."""
        self._stop.set()


def attach_endoscope_recorder(loop: Any) -> EndoscopeRecorder | None:
    """On a rig with an endoscope: frames into its recordings at 2 Hz (None elsewhere)."""
    if getattr(loop.rig, "endoscope", None) is None:
        return None
    return EndoscopeRecorder(loop).start()
