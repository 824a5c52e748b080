"""The live endoscope view: frames grabbed, overlaid, JPEG-encoded and measured off the control thread.

Two daemon threads, started on first use and ended after ``idle_s`` without a viewer or a
suction run to watch:
- ``endoscope-grab`` (``fps``): newest endoscope frame -> overlays (plan region boundary,
  planned path, the part already travelled, the tip's projected position, the measured blood
  and its remaining fraction) -> JPEG. Viewers (MJPEG, read-only) take the newest JPEG.
- ``endoscope-monitor`` (``monitor_hz``): BloodMonitor on the newest raw frame, with the tip as
  the tracker measured it. While a watched suction run is active its measurement goes to the
  control step as a typed, timestamped input (``BloodInput`` through ``loop.submit_input``: in
  this process or over the control process's pipe); the step ignores one measured for another
  run or on a frame captured before its run started.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from vertip.core.metrics import percentile


class EndoscopeHub:
    """The live endoscope view: grabs, overlays, encodes (JPEG) and measures frames off the control thread, for the
    MJPEG stream and suction summaries."""

    def __init__(
        self,
        loop: Any,
        *,
        fps: float = 12.0,
        monitor_hz: float = 3.0,
        idle_s: float = 10.0,
        jpeg_quality: int = 75,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.loop, self.fps, self.monitor_hz, self.idle_s = loop, float(fps), float(monitor_hz), float(idle_s)
        self.quality, self.clock = int(jpeg_quality), clock
        self.lock = threading.Lock()
        self.cond = threading.Condition(self.lock)
        self.seq = 0
        self.jpeg: bytes | None = None
        self.meta: dict[str, Any] = {}
        self.raw: tuple[np.ndarray, float] | None = None
        self.measurement = None
        self.measured_rgb: np.ndarray | None = None  # the frame ``measurement`` was made on
        self.monitor: Any = None  # a BloodMonitor once the first frame gives the size
        self.homography = None
        self.plan: dict[str, Any] | None = None
        self.run_id: str | None = None
        self.error: str | None = None
        self.run_samples: OrderedDict[str, list] = OrderedDict()  # run id -> SuctionSample list (last 8 runs)
        self.run_plans: OrderedDict[str, dict] = OrderedDict()  # run id -> plan meta (flow, image), for summaries
        self.watch_started_s: float | None = None
        self.proposal: dict[str, Any] | None = None  # a re-plan the operator may accept (or ignore)
        self._proposals = 0
        self.encode_lat_s: deque[float] = deque(maxlen=300)  # capture -> JPEG ready
        self.sent_times: deque[float] = deque(maxlen=300)
        self._last_use = clock()
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()

    # ---- lifecycle -------------------------------------------------------------------------
    def touch(self) -> None:
        """A viewer or a run needs the stream: (re)start the threads."""
        self._last_use = self.clock()
        with self.lock:
            alive = [t for t in self._threads if t.is_alive()]
            if len(alive) == 2:
                return
            self._stop.clear()
            self._threads = [
                threading.Thread(target=self._grab, name="endoscope-grab", daemon=True),
                threading.Thread(target=self._measure, name="endoscope-monitor", daemon=True),
            ]
        for t in self._threads:
            t.start()

    def close(self) -> None:
        """Stop the threads and wake every waiting viewer."""
        self._stop.set()
        with self.cond:
            self.cond.notify_all()

    def active_run_id(self) -> str | None:
        """The run the loop is running now (from its snapshot: the same here and through the pipe)."""
        run = (getattr(self.loop, "snapshot", None) or {}).get("run") or {}
        return run.get("run_id")

    def _idle(self) -> bool:
        watching = self.run_id is not None and self.active_run_id() == self.run_id
        return not watching and self.clock() - self._last_use > self.idle_s

    def field_changed(self) -> None:
        """The field was refilled: measure it afresh (no run is watched across a reset)."""
        with self.lock:
            if self.monitor is not None:
                self.monitor.reset()
            self.measurement, self.measured_rgb = None, None

    def measured(self) -> tuple[Any, np.ndarray | None]:
        """The newest blood measurement and the RGB frame it was made on (None, None before one)."""
        with self.lock:
            return self.measurement, self.measured_rgb

    def watch_run(self, run_id: str, plan_d: dict[str, Any]) -> None:
        """Overlay this plan and measure relative to the blood at the run's start."""
        with self.lock:
            self.plan, self.run_id = plan_d, run_id
            self.watch_started_s, self.proposal = None, None
            self.run_samples[run_id] = []
            self.run_plans[run_id] = {
                "flow_ml_min": float(plan_d["_request"].flow_ml_min) if plan_d.get("_request") is not None else None,
                "plan_id": plan_d.get("plan_id"),
            }
            while len(self.run_samples) > 8:
                self.run_samples.popitem(last=False)
            while len(self.run_plans) > 8:
                self.run_plans.popitem(last=False)
            if self.monitor is not None:
                self.monitor.reset()
                if plan_d.get("mask") is not None and plan_d["mask"].shape[::-1] == self.monitor.frame_size:
                    self.monitor.set_roi(plan_d["mask"])
        self.touch()

    def show_plan(self, plan_d: dict[str, Any] | None) -> None:
        """Overlay this suction plan (path and region in image px) on the live view; None clears it."""
        with self.lock:
            self.plan = plan_d

    # ---- frames ----------------------------------------------------------------------------
    def _frame(self) -> tuple[np.ndarray, float, int] | None:
        rig = getattr(self.loop, "rig", None)
        cam = getattr(rig, "endoscope", None) if rig is not None else None
        if cam is not None:
            f = cam.latest()
            return None if f is None else (np.asarray(f.color_rgb), float(f.t_s), int(f.seq))
        rgb, calib = self.loop.capture_endoscope()
        if self.homography is None:
            self.homography = calib
        return rgb, self.clock(), self.seq + 1

    def _grab(self) -> None:
        period = 1.0 / self.fps
        next_t = self.clock()
        last_seq = None
        while not self._stop.is_set() and not self._idle():
            try:
                got = self._frame()
                if got is not None and got[2] != last_seq:
                    rgb, t_cap, last_seq = got
                    with self.lock:
                        self.raw = (rgb, t_cap)
                    jpeg, meta = self._encode(rgb, t_cap)
                    with self.cond:
                        self.seq += 1
                        self.jpeg, self.meta = jpeg, meta
                        self.cond.notify_all()
                    self.encode_lat_s.append(self.clock() - t_cap)
                    self.error = None
            except Exception as exc:  # shown in status; the stream retries
                self.error = f"{type(exc).__name__}: {exc}"
            next_t = max(next_t + period, self.clock())
            self._stop.wait(max(0.0, next_t - self.clock()))

    def _tip_px(self) -> np.ndarray | None:
        snap = getattr(self.loop, "snapshot", None) or {}
        tip = snap.get("tip_mm")
        if tip is None or self.homography is None:
            return None
        return self.homography.to_image(np.asarray(tip, float).reshape(1, 3)[:, :2])[0]

    def _encode(self, rgb: np.ndarray, t_cap: float) -> tuple[bytes, dict[str, Any]]:
        from vertip.server.endoscope_overlay import draw_overlays

        with self.lock:
            plan, m = self.plan, self.measurement
        snap = getattr(self.loop, "snapshot", None) or {}
        run = snap.get("run") or {}
        t_run = run.get("t_s") if self.run_id is not None and run.get("run_id") == self.run_id else None
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        progress = draw_overlays(
            bgr, plan=plan, t_run_s=t_run, tip_px=self._tip_px(), measurement=m, monitor=self.monitor
        )
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        meta = {"t_capture_s": t_cap, "progress": progress, "measurement": None if m is None else m.to_dict()}
        return buf.tobytes(), meta

    # ---- measurement -----------------------------------------------------------------------
    def _measure(self) -> None:
        from vertip.core.suction.monitor import BloodMonitor

        while not self._stop.is_set() and not self._idle():
            t0 = self.clock()
            try:
                with self.lock:
                    raw = self.raw
                if raw is not None:
                    if self.homography is None:
                        self.homography = self._calibration()
                    if self.monitor is None and self.homography is not None:
                        h, w = raw[0].shape[:2]
                        self.monitor = BloodMonitor(self.homography, frame_size=(w, h))
                    if self.monitor is not None:
                        snap = getattr(self.loop, "snapshot", None) or {}
                        tip = snap.get("tip_mm")
                        m = self.monitor.update(raw[0], raw[1], tip_mm=None if tip is None else tip[:2])
                        with self.lock:
                            self.measurement, self.measured_rgb = m, raw[0]
                        self._deliver(m)
                        self._sample(m, snap)
                        self._propose(m)
            except Exception as exc:
                self.error = f"monitor: {type(exc).__name__}: {exc}"
            self._stop.wait(max(0.0, 1.0 / self.monitor_hz - (self.clock() - t0)))

    def _calibration(self):
        try:
            return self.loop.capture_endoscope()[1]
        except Exception:
            return None

    def _deliver(self, m) -> None:
        """The measurement of a watched, active run -> the control step (its "stop when cleared"
        and the recorded suction_* columns read it there, on the control thread)."""
        from vertip.server.control.inputs import BloodInput

        if self.run_id is None or self.active_run_id() != self.run_id:
            return
        submit = getattr(self.loop, "submit_input", None)
        if submit is None:
            return
        submit(
            BloodInput(
                t_s=float(m.t_s),
                run_id=self.run_id,
                fraction_removed=float(min(1.0, max(0.0, 1.0 - m.remaining_fraction))),
                area_mm2=float(m.area_mm2),
            )
        )

    def _sample(self, m, snap: dict[str, Any]) -> None:
        """The watched run's measurements with the tip and the pump: its summary is made from these."""
        from vertip.core.suction.summary import SuctionSample

        if self.run_id is None or self.active_run_id() != self.run_id:
            return
        if self.watch_started_s is None:
            self.watch_started_s = float(m.t_s)
        tip = snap.get("tip_mm")
        self.run_samples.setdefault(self.run_id, []).append(
            SuctionSample(
                t_s=float(m.t_s) - self.watch_started_s,
                area_mm2=float(m.area_mm2),
                fraction_removed=float(min(1.0, max(0.0, 1.0 - m.remaining_fraction))),
                tip_z_mm=None if tip is None else float(tip[2]),
                pump_on=bool(snap.get("pump_on")),
            )
        )

    def _propose(self, m) -> None:
        """A re-plan when the measured blood departs from the plan: blood outside the planned
        region (new bleeding, spreading), or the watched run ended with blood left. Shown to the
        operator (accept / ignore); nothing starts by itself."""
        from vertip.core.suction.cue import replan_cue

        if self.plan is None or self.run_id is None:
            return
        ended = self.active_run_id() != self.run_id
        cue = replan_cue(m, run_ended=ended, frame_size=self.monitor.frame_size, scale=self.monitor.scale)
        with self.lock:
            if cue is None:
                if not ended:
                    self.proposal = None
                return
            if self.proposal is not None and self.proposal["reason_kind"] == cue["reason_kind"]:
                self.proposal.update(seed_px=cue["seed_px"], area_mm2=cue["area_mm2"], reason=cue["reason"])
                return
            self._proposals += 1
            self.proposal = {"id": f"r{self._proposals}", "run_id": self.run_id, **cue}

    def summary(self, run_id: str, *, status: str, reason: str, time_s: float, work_plane_z_mm: float):
        """The run's summary from its measured samples (None if this hub did not watch it)."""
        from vertip.core.suction.summary import summarize
        from vertip.server.suction_adapter import INITIAL_HEIGHT_MM

        with self.lock:
            samples = list(self.run_samples.get(run_id, ()))
            meta = self.run_plans.get(run_id)
        if meta is None:
            return None
        return summarize(
            samples,
            status=status,
            reason=reason,
            time_s=time_s,
            flow_ml_min=meta["flow_ml_min"] or 0.0,
            initial_height_mm=INITIAL_HEIGHT_MM,
            work_plane_z_mm=work_plane_z_mm,
        )

    # ---- viewers ---------------------------------------------------------------------------
    def wait_frame(self, after_seq: int, timeout_s: float = 1.0) -> tuple[int, bytes | None, dict]:
        """Blocking (call from a worker thread): the newest JPEG newer than ``after_seq``."""
        self.touch()
        with self.cond:
            self.cond.wait_for(lambda: self.seq > after_seq or self._stop.is_set(), timeout=timeout_s)
            return self.seq, self.jpeg, dict(self.meta)

    def stats(self) -> dict[str, Any]:
        """Stream statistics: sequence, target/sent fps, encode latency p50/p95 (ms), the blood measurement, the watched
        run and plan, the last error."""
        lat = list(self.encode_lat_s)
        sent = list(self.sent_times)
        fps = (len(sent) - 1) / (sent[-1] - sent[0]) if len(sent) > 2 and sent[-1] > sent[0] else None
        m = self.measurement
        return {
            "seq": self.seq,
            "fps_target": self.fps,
            "fps_sent": fps,
            "encode_latency_p50_ms": None if not lat else round(1e3 * float(percentile(lat, 50) or 0.0), 1),
            "encode_latency_p95_ms": None if not lat else round(1e3 * float(percentile(lat, 95) or 0.0), 1),
            "measurement": None if m is None else m.to_dict(),
            "run_id": self.run_id,
            "run_active": self.run_id is not None and self.active_run_id() == self.run_id,
            "replan": None if self.proposal is None else dict(self.proposal),
            "plan_id": None if self.plan is None else self.plan.get("plan_id"),  # the plan on the live view
            "run_plan_id": (self.run_plans.get(self.run_id or "") or {}).get("plan_id"),  # the watched run's plan
            "error": self.error,
        }


def hub_of(c: Any) -> EndoscopeHub:
    """The app's hub, created on first use (stored on the app context)."""
    hub = getattr(c, "endoscope_hub", None)
    if hub is None:
        hub = EndoscopeHub(c.loop)
        c.endoscope_hub = hub
    return hub
