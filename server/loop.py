"""The control loop: the one owner of the robot, pacing ``ControlStep.step`` at a fixed rate.

Ticks run on ONE dedicated device thread on absolute deadlines, so blocking driver calls and
rendering never touch the event loop. API handlers only ``submit`` requests (applied at the next
tick, in server arrival order) and read ``snapshot``. The tick itself is in server/control/step.py.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vertip.core.metrics import percentile
from vertip.core.reference import reference_status
from vertip.server.config import ServerConfig
from vertip.server.control.records import TelemetryText, TickRecord, event_rows, telemetry_from_record, to_row
from vertip.server.control.step import STAGES, ControlStep
from vertip.server.control.vision import TRACK_MARGIN_S, TrackingWorker
from vertip.server.errors import StateConflict
from vertip.server.pipeline import Pipeline
from vertip.server.recording import Recorder, RecordingWriter
from vertip.server.runs import RunState
from vertip.server.states import Request, check

__all__ = [
    "ControlLoop",
    "request_checked",
    "try_realtime",
    "telemetry_from_record",
    "lease_holder_id",
    "tracks_between_ticks",
]


def try_realtime(priority: int) -> bool:
    """Best effort: SCHED_FIFO at ``priority`` for the calling thread (Linux; needs root or
    CAP_SYS_NICE). Threads it starts later inherit it. False when not permitted."""
    import os

    if not hasattr(os, "sched_setscheduler"):
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
        return True
    except (OSError, ValueError):
        return False


def tracks_between_ticks(cfg: ServerConfig) -> bool:
    """Whether the console tracks frames on its tracking worker (server/control/vision.py)."""
    if cfg.track_between_ticks is not None:
        return bool(cfg.track_between_ticks)
    return float(cfg.rate_hz) > 1.2 * float(cfg.camera_fps)


def lease_holder_id(lease: Any) -> str | None:
    """The client id holding control now (None: nobody, or no lease at all)."""
    if lease is None:
        return None
    h = lease.holder()
    return None if h is None else h["client_id"]


async def request_checked(loop: Any, request: Request, payload: Any, timeout_s: float) -> dict[str, Any]:
    """Check legality against ``loop.state`` now (fast 409), then ``loop.submit`` and await it."""
    v = check(loop.state, request)
    if not v.ok:
        raise StateConflict(v.reason, state=loop.state.value, needed=tuple(s.value for s in v.needed))
    return await asyncio.wait_for(asyncio.wrap_future(loop.submit(request, payload)), timeout_s)


class ControlLoop(ControlStep):
    """The step plus what runs around it: pacing, recording, snapshots, statistics."""

    def __init__(
        self,
        config: ServerConfig,
        rig: Any,
        pipeline: Pipeline,
        *,
        lease: Any = None,
        clock: Callable[[], float] = time.monotonic,
        realtime: bool = False,
    ):
        super().__init__(config, rig, pipeline, lease=lease, clock=clock)
        self.realtime = realtime  # may use real-time scheduling (the loop owns its process)
        self.scheduling = "default"
        self.gc_stats: Callable[[], dict[str, Any]] | None = None  # the control process's collector pauses
        # called with the seconds left to the next tick after each regular one (the control
        # process collects garbage there: server/gc_pauses.SlackCollector)
        self.slack_hook: Callable[[float], Any] | None = None
        self.io_thread = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vertip-io")
        self.run_infos: dict[str, dict[str, Any]] = {}
        self._ended: list[RunState] = []
        self.recorder: Recorder | None = None
        self.rec_writer: RecordingWriter | None = None
        self._closing: list[tuple[Recorder, dict[str, Any]]] = []
        self.computes_ms: collections.deque = collections.deque(maxlen=2000)
        self.compute_cpu_ms: collections.deque = collections.deque(maxlen=2000)
        self.stages_ms: collections.deque = collections.deque(maxlen=2000)  # ControlStep.stage_ms per tick
        self.sims_ms: collections.deque = collections.deque(maxlen=2000)  # ControlStep.sim_ms per tick
        self.overruns = 0
        self.missed_ticks = 0
        self.snapshot: dict[str, Any] = {"state": self.state.value, "tick": 0}
        self.publishers: list[Callable[[str, dict[str, Any]], None]] = []  # called on the event loop
        self.tick_listeners: list[Callable[[dict[str, Any]], None]] = []  # called on the device thread
        self._task: asyncio.Future | None = None
        self.emit: Callable[[TelemetryText, dict[str, Any]], object] | None = None  # device thread -> consumers
        self._changed_runs: set[str] = set()
        self._stop = False
        self._prev_start: float | None = None
        self.between_ticks = threading.Event()  # set while the control thread is not in a tick
        self.next_tick_at = float("inf")  # loop clock of the next tick's deadline (pace_forever)
        self.urgent = threading.Event()  # an abort is queued: pace_forever ticks at once
        self.urgent_ticks = 0  # extra ticks run for aborts
        self.between_ticks.set()
        self.on_applied = self._publish_snapshot
        self.on_run_start = self._open_recording
        self.on_run_end = self._close_recording

    # ---------------------------------------------------------------- API side
    def submit(
        self, request: Request, payload: Any = None, *, arrival: int | None = None, owner: str | None = None
    ) -> concurrent.futures.Future:
        """Any thread: queue a request for the next tick. ``owner`` defaults to the lease holder now."""
        if owner is None:
            owner = lease_holder_id(self.lease)
        fut = self.sup.submit(request, payload, tick=self.tick_n, arrival=arrival, owner=owner)
        if Request(request) == Request.ABORT:
            self.urgent.set()  # applied by an extra tick now, not at the next deadline (pace_forever)
        return fut

    async def request(self, request: Request, payload: Any = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """Check legality now (fast 409), then apply at the next tick and return the snapshot."""
        return await request_checked(self, request, payload, timeout_s)

    # ---------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Open the devices on the device thread, then pace ticks there until stop()."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self.io_thread, self.open_devices)
        self.emit = lambda text, tick: loop.call_soon_threadsafe(self._publish, text, tick)
        self._task = asyncio.ensure_future(loop.run_in_executor(self.io_thread, self.pace_forever))

    async def stop(self) -> None:
        """Stop pacing (waits up to 5 s for the tick in progress), then shut down: run ended, pump off,
        slide held, devices closed."""
        self._stop = True
        if self._task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._task), 5.0)
            except (TimeoutError, asyncio.CancelledError):
                pass
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self.io_thread, self.shutdown)
        self.io_thread.shutdown(wait=True)

    def request_stop(self) -> None:
        """Any thread: the pacing ends after the current tick (no waiting)."""
        self._stop = True

    def open_devices(self) -> None:
        """Open every device, then publish a complete status (requests are served from here on)."""
        if self.rec_writer is None:  # started here, not in a tick (and with this thread's scheduling)
            self.rec_writer = RecordingWriter()
        for d in self.rig.devices():
            try:
                d.open()
            except Exception as exc:  # keep serving: the page must show why
                self._fault("device", f"{type(d).__name__}.open failed: {exc}")
                break
        else:
            hook = getattr(self.rig, "after_open", None)  # e.g. apply an explicit cable calibration
            if hook is not None:
                try:
                    hook()
                except Exception as exc:
                    self._fault("device", f"after-open step failed: {type(exc).__name__}: {exc}")
        cam = getattr(self.rig, "camera", None)
        if self.cfg.camera_between_ticks and cam is not None and hasattr(cam, "render_gate"):
            cam.render_gate = self.wait_between_ticks
        if cam is not None and self.vision is None and self._track_between_ticks(cam):
            self.vision = TrackingWorker(cam, self.pipe.tracker, may_start=self._may_track)
            self.vision.start()
        self._publish_snapshot(self.clock())

    def _track_between_ticks(self, cam: Any) -> bool:
        if not getattr(cam, "threaded", True):  # a lazily rendering sim camera belongs to the tick
            return False
        return tracks_between_ticks(self.cfg)

    def _may_track(self) -> bool:
        """Tracking thread: start tracking a frame now? Only between ticks, with time to spare."""
        return self.between_ticks.is_set() and self.next_tick_at - self.clock() > TRACK_MARGIN_S

    def wait_between_ticks(self) -> None:
        """Any thread: return once the control thread is between ticks (at most one period)."""
        self.between_ticks.wait(self.cfg.period_s)

    def shutdown(self) -> None:
        """After the pacing has stopped: end the run, pump off, slide held, devices closed; every
        action is recorded as an event in the run's recording."""
        self._tick_events = []
        if self.run is not None:
            self._end_run("aborted", "server shutdown")
        errors = []
        for what, fn in (("pump off", lambda: self.rig.pump.set(False)), ("slide feed hold", self.rig.slide.feed_hold)):
            try:
                fn()
                self._event("info", "shutdown", what)
            except Exception as exc:
                errors.append(str(exc))
                self._event("error", "shutdown", f"{what} failed: {exc}")
        for rec, end in self._closing:
            rec.append([{"type": "event", **e.to_dict()} for e in self._tick_events])
            rec.close(end)
        self._closing.clear()
        if self.rec_writer is not None:
            self.rec_writer.stop()
        for d in self.rig.devices():
            try:
                d.close()
            except Exception as exc:
                errors.append(f"{type(d).__name__}.close: {exc}")
        if self.vision is not None:
            self.vision.stop()
        self.io.close()
        self.shutdown_errors = errors

    def _publish(self, text: Any, tick: dict[str, Any]) -> None:
        text = str(text)  # a TelemetryText is serialised here, on the event loop, not in the tick
        for pub in list(self.publishers):
            try:
                pub(text, tick)
            except Exception:
                pass

    def _raise_priority(self) -> None:
        """Best effort, for this thread only: real-time FIFO when this loop owns its process and the
        OS permits it, else a lower nice. Without the permission it stays as it is."""
        import os
        import threading

        self.scheduling = "default"
        prio = self.cfg.control_rt_priority
        if self.realtime and prio is not None and try_realtime(prio):
            self.scheduling = f"SCHED_FIFO {int(prio)}"
            return
        if self.cfg.control_nice is None:
            return
        try:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(self.cfg.control_nice))
            self.scheduling = f"nice {int(self.cfg.control_nice)}"
        except (OSError, AttributeError, ValueError):
            pass

    def pace_forever(self) -> None:
        """Absolute-deadline pacing: tick k starts at t0 + k*period; late ticks are counted as
        missed and skipped, never bunched up to catch up. An abort does not wait for its tick:
        it wakes the loop for an extra tick at once (the schedule of the regular ticks, and their
        period statistics, stay as they are)."""
        period = self.cfg.period_s
        self._raise_priority()
        deadline = self.clock()
        while not self._stop:
            now = self.clock()
            urgent = False
            if deadline - now > 0:
                urgent = self.urgent.wait(deadline - now)
            self.urgent.clear()  # before the tick: an abort arriving during it wakes the next one
            start = self.clock()
            if urgent and start < deadline:
                self.urgent_ticks += 1
                self.extra_tick = True
                try:
                    if not self._pace_tick(start):
                        return
                finally:
                    self.extra_tick = False
                continue
            late = start - deadline
            if late > period:
                n = int(late // period)
                self.missed_ticks += n
                deadline += n * period
            if self._prev_start is not None:
                self.periods_ms.append((start - self._prev_start) * 1e3)
            self._prev_start = start
            if not self._pace_tick(start):
                return
            deadline += period
            self.next_tick_at = deadline
            if self.slack_hook is not None:
                self.slack_hook(deadline - self.clock())

    def _pace_tick(self, start: float) -> bool:
        """One paced tick and its telemetry; False once the event loop is gone (shutdown)."""
        try:
            text, tick = self.tick_sync(start)
        except Exception as exc:  # a bug in a tick must not kill the loop: fault and go on
            self._fault("internal", f"tick failed: {type(exc).__name__}: {exc}")
            text, tick = None, None
        if text is not None and tick is not None and self.emit is not None:
            try:
                self.emit(text, tick)
            except RuntimeError:  # event loop closed during shutdown
                return False
        return True

    # ---------------------------------------------------------------- one tick and its outputs
    def tick_sync(self, now: float) -> tuple[TelemetryText, dict[str, Any]]:
        """The step, then its snapshot published, its listeners called and its rows queued for the
        recorder. No JSON here: the recorder's thread serialises the rows, and the telemetry text
        (a ``TelemetryText``) is serialised where it is sent (outbox thread or event loop), so the
        tick costs the control thread no serialisation and wakes no other thread before its end."""
        self.between_ticks.clear()
        try:
            return self._tick_outputs(now)
        finally:
            self.between_ticks.set()
            if self.vision is not None:
                self.vision.tick_ended()

    def _tick_outputs(self, now: float) -> tuple[TelemetryText, dict[str, Any]]:
        cpu0 = time.thread_time()
        rec = self.step(now)
        self.computes_ms.append(rec.compute_ms)
        self.stages_ms.append(self.stage_ms)
        self.sims_ms.append(self.sim_ms)
        self.compute_cpu_ms.append((time.thread_time() - cpu0) * 1e3)
        if rec.overrun:
            self.overruns += 1
            if self.overruns % 20 == 1:
                self._event(
                    "warning",
                    "overrun",
                    f"tick took {rec.compute_ms:.1f} ms of a {1e3 * self.cfg.period_s:.1f} ms period",
                )
        self.last_record = rec
        row = to_row(rec)
        self._publish_snapshot(now)
        row_with_events = {**row, "events": [e.to_dict() for e in rec.events]}
        for fn in self.tick_listeners:
            try:
                fn(row_with_events)
            except Exception:
                pass
        self._write_recording(rec, row)  # last: the writer thread wakes once the tick's work is done
        return TelemetryText(rec), row_with_events

    def _write_recording(self, rec: TickRecord, row: dict[str, Any]) -> None:
        lines = [row, *event_rows(rec)]
        if self.recorder is not None:
            self.recorder.append(lines)
        while self._closing:  # a run that ended this tick: its last tick and events, then the end line
            r, end = self._closing.pop(0)
            r.append(lines)
            r.close_soon(end)  # the fsync happens on the recorder's thread, not in this tick

    def _open_recording(self, run: RunState) -> None:
        spec = run.spec
        from vertip.server.control.records import TICK_SCHEMA_VERSION

        header = {
            "config": self.cfg.to_dict(),
            "run": {"run_id": run.run_id, **spec.header()},
            "calibration": {
                "camera_to_rcm": None
                if self.pipe.camera_to_rcm is None
                else np.asarray(self.pipe.camera_to_rcm).tolist(),
                "reference_marker": reference_status(self.pipe.tracker),
            },
            "mode": self.rig.mode,
            "rate_hz": self.cfg.rate_hz,
            "tick_schema": TICK_SCHEMA_VERSION,
        }
        self.recorder = Recorder(self.cfg.recordings_dir, spec.name, header, writer=self.rec_writer)
        run.recording_id = self.recorder.id
        for ev in spec.meta.get("start_events") or ():  # e.g. a continuous suction's re-plan: in this run's recording
            self._event(str(ev.get("level", "info")), str(ev.get("kind", "")), str(ev.get("message", "")))

    def _close_recording(self, run: RunState, end: dict[str, Any]) -> None:
        self._ended.append(run)
        if self.recorder is not None:  # closed after this tick's record is written (nothing lost)
            self._closing.append((self.recorder, end))
            self.recorder = None

    def _status_core(self, now: float | None = None) -> dict[str, Any]:
        ts = self.tip_state
        cmd = self.last_cmd
        return {
            "state": self.state.value,
            "mode": self.rig.mode,
            "reason": self.reason,
            "fault": self.fault,
            "tick": self.tick_n,
            "t_s": (now or self.clock()) - self.t0,
            "tip_mm": None if ts is None else np.asarray(ts.tip_mm, float).tolist(),
            "theta_deg": None if ts is None else float(ts.tip_angle_deg),
            "tracking_valid": bool(ts.valid) if ts is not None else False,
            "psi_rad": None if cmd is None else np.asarray(cmd.psi_rad, float).tolist(),
            "cables_mm": None if cmd is None else np.asarray(cmd.cables_mm, float).tolist(),
            "h_mm": None if cmd is None else float(cmd.slide_mm),
            "pump_on": self.pump_on,
            "homed": self.homed,
            "jogging": self.jog is not None,
            "motion": None if self.motion is None else self.motion.kind,
            "run": None if self.run is None else self.run.info(),
            "recording_id": None if self.recorder is None else self.recorder.id,
            # disk trouble while recording (full, permissions): shown, the run goes on
            "recording_errors": [] if self.recorder is None else list(self.recorder.errors[-3:]),
            "health_issue": self.health_issue,
            "device_issues": dict(self.device_issues),
            "dynamics_identified": getattr(self.pipe, "dynamics", None) is not None,
            "reference_marker": reference_status(self.pipe.tracker),  # state "no reference marker" without one
            "servo_hardware_error": None if self.reading is None else [int(e) for e in self.reading.hardware_error],
            "reference_tip_mm": self.reference_tip().tolist(),  # where a relative jog starts
        }

    def _publish_snapshot(self, now: float) -> dict[str, Any]:
        """Status and run infos as one consistent picture (a run reads 'done' only once the
        state is READY again)."""
        snap = self._status_core(now)
        for run in [self.run, *self._ended]:
            if run is not None:
                self.run_infos[run.run_id] = run.info()
                self._changed_runs.add(run.run_id)
        self._ended.clear()
        while len(self.run_infos) > 50:
            self.run_infos.pop(next(iter(self.run_infos)))
        self._changed_runs.intersection_update(self.run_infos)
        self.snapshot = snap
        return snap

    def peek_changed_run_infos(self) -> dict[str, dict[str, Any]]:
        """Run infos updated since the last take_changed_run_infos() (not cleared)."""
        return {r: self.run_infos[r] for r in list(self._changed_runs) if r in self.run_infos}

    def take_changed_run_infos(self) -> dict[str, dict[str, Any]]:
        """Device thread: run infos updated since the last call (what a remote mirror needs)."""
        out = self.peek_changed_run_infos()
        self._changed_runs.clear()
        return out

    def capture_endoscope(self) -> tuple[np.ndarray, Any]:
        """Any thread: the newest endoscope frame (RGB) and its work-plane calibration (None if
        uncalibrated)."""
        from vertip.core.errors import DeviceError

        rig = self.rig
        cam = getattr(rig, "endoscope", None)
        if cam is None:
            raise DeviceError("this rig has no endoscope camera: upload an image instead")
        frame = cam.latest()
        if frame is None:
            raise DeviceError("the endoscope has not delivered a frame yet; retry in a second")
        calib = getattr(rig, "endoscope_homography", None)
        if calib is None and rig.mode == "sim" and hasattr(cam, "mm_per_px"):
            from vertip.server.suction_adapter import sim_endoscope_homography

            calib = sim_endoscope_homography(cam, self.geometry.work_plane_z_mm)
        return np.ascontiguousarray(frame.color_rgb), calib

    def run_info(self, run_id: str) -> dict[str, Any] | None:
        """A run's info (status, progress, result) or None if unknown."""
        return self.run_infos.get(run_id)

    def loop_stats(self) -> dict[str, Any]:
        """Tick period (ms) p50/p99/max and error to the schedule, compute and per-stage times (ms), abort
        latency (ms, ticks), overruns, missed, urgent ticks and late device calls."""
        p = np.asarray(self.periods_ms, float)
        c = np.asarray(self.computes_ms, float)
        sim = np.asarray(self.sims_ms, float)
        c_rig = c - sim  # appended together, one per tick
        cc = np.asarray(self.compute_cpu_ms, float)
        a = np.asarray(self.abort_latency_ms, float)
        err = np.abs(p - 1e3 * self.cfg.period_s)
        return {
            "rate_hz": self.cfg.rate_hz,
            "ticks": self.tick_n,
            "period_ms_p50": percentile(p, 50),
            "period_ms_p99": percentile(p, 99),
            "period_err_ms_p99": percentile(err, 99),
            "period_ms_max": float(p.max()) if p.size else None,
            "abort_ms_p50": percentile(a, 50),
            "abort_ms_p99": percentile(a, 99),
            "abort_ticks_max": max(self.abort_ticks) if self.abort_ticks else None,
            "compute_ms_p50": percentile(c, 50),
            "compute_ms_p99": percentile(c, 99),
            # the simulator's physics inside the tick, and the tick without it (what a rig pays)
            "compute_sim_ms_p50": percentile(sim, 50),
            "compute_sim_ms_p99": percentile(sim, 99),
            "compute_without_sim_ms_p50": percentile(c_rig, 50),
            "compute_without_sim_ms_p99": percentile(c_rig, 99),
            "compute_cpu_ms_p50": percentile(cc, 50),
            "compute_cpu_ms_p99": percentile(cc, 99),
            # per stage of the step (read, estimate, supervise, act): which one sets the p99
            "compute_stages_ms": {
                name: {"p50": percentile(col, 50), "p99": percentile(col, 99)}
                for name, col in zip(STAGES, np.asarray(self.stages_ms, float).reshape(-1, len(STAGES)).T, strict=True)
            },
            "overruns": self.overruns,
            "missed_ticks": self.missed_ticks,
            "urgent_ticks": self.urgent_ticks,
            "late_device_calls": {n: c.late_total for n, c in self.io.ch.items()},
            "scheduling": self.scheduling,
            "gc": None if self.gc_stats is None else self.gc_stats(),
        }
