"""The control loop: the one owner of the robot.

An asyncio task paces ticks on absolute deadlines; each tick runs ``tick_sync`` on ONE
dedicated device thread (frame grab -> track -> estimate -> health -> requests -> control ->
limits -> write -> record), so blocking driver calls and rendering never touch the event
loop. API handlers only ``submit`` requests (applied at the next tick) and read ``snapshot``.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import queue
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from vertip.core.errors import LimitError, StaleDataError, VertipError
from vertip.core.kinematics import config_from_cables, forward
from vertip.core.metrics import percentile
from vertip.core.types import Command
from vertip.server.config import ServerConfig
from vertip.server.errors import StateConflict
from vertip.server.limits import guard
from vertip.server.pipeline import Pipeline
from vertip.server.recording import Recorder, RecordingWriter, dumps
from vertip.server.runs import RunSpec, RunState, new_run_id
from vertip.server.states import Request, State, check

R = Request
HOLD_STATES = (State.ENABLED, State.READY, State.PAUSED)


@dataclass
class _Pending:
    request: Request
    payload: Any
    future: concurrent.futures.Future
    t_submit: float
    tick_submit: int = 0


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


async def request_checked(loop: Any, request: Request, payload: Any, timeout_s: float) -> dict[str, Any]:
    """Check legality against ``loop.state`` now (fast 409), then ``loop.submit`` and await it."""
    v = check(loop.state, request)
    if not v.ok:
        raise StateConflict(v.reason, state=loop.state.value, needed=tuple(s.value for s in v.needed))
    return await asyncio.wait_for(asyncio.wrap_future(loop.submit(request, payload)), timeout_s)


class ControlLoop:
    def __init__(self, config: ServerConfig, rig: Any, pipeline: Pipeline, *, lease: Any = None,
                 clock: Callable[[], float] = time.monotonic, realtime: bool = False):
        self.cfg, self.rig, self.pipe, self.lease = config, rig, pipeline, lease
        self.realtime = realtime  # may use real-time scheduling (the loop owns its process)
        self.scheduling = "default"
        self.geometry = config.geometry
        self.clock = clock
        self.state = State.DISABLED
        self.reason = ""
        self.fault: dict[str, Any] | None = None
        self._requests: queue.SimpleQueue[_Pending] = queue.SimpleQueue()
        self.io = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vertip-io")
        self.controller = pipeline.make_controller("closed")
        self.run: RunState | None = None
        self.run_infos: dict[str, dict[str, Any]] = {}
        self._ended: list[RunState] = []
        self.runs: collections.OrderedDict[str, RunState] = collections.OrderedDict()
        self.recorder: Recorder | None = None
        self.rec_writer: RecordingWriter | None = None
        self._closing: list[tuple[Recorder, dict[str, Any]]] = []
        self.last_cmd: Command | None = None
        self.slide_target: float | None = None
        self.pump_on = False
        self.homed = False
        self.jog: dict[str, Any] | None = None
        self.tip_state = None
        self.reading = None
        self.slide_state = None
        self.health_issue: str | None = None
        self.tick_n = 0
        self.t0 = clock()
        self._last_seq = None
        self._last_frame_at = self.t0
        self._homing_started = 0.0
        self._tick_events: list[dict[str, Any]] = []
        self._tick_run: tuple | None = None
        self.events = collections.deque(maxlen=200)
        self.periods_ms = collections.deque(maxlen=2000)
        self.computes_ms = collections.deque(maxlen=2000)
        self.compute_cpu_ms = collections.deque(maxlen=2000)
        self.overruns = 0
        self.missed_ticks = 0
        self.abort_latency_ms = collections.deque(maxlen=2000)
        self.abort_ticks = collections.deque(maxlen=2000)
        self.snapshot: dict[str, Any] = {"state": self.state.value, "tick": 0}
        self.publishers: list[Callable[[str, dict[str, Any]], None]] = []  # called on the event loop
        self.tick_listeners: list[Callable[[dict[str, Any]], None]] = []  # called on the device thread
        self._task: asyncio.Future | None = None
        self.emit: Callable[[str, dict[str, Any]], None] | None = None  # device thread -> consumers
        self._changed_runs: set[str] = set()
        self._stop = False
        self._prev_start: float | None = None

    # ---------------------------------------------------------------- API side
    def submit(self, request: Request, payload: Any = None) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._requests.put(_Pending(Request(request), payload, fut, self.clock(), self.tick_n))
        return fut

    async def request(self, request: Request, payload: Any = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """Check legality now (fast 409), then apply at the next tick and return the snapshot."""
        return await request_checked(self, request, payload, timeout_s)

    # ---------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        """Open the devices, then run the paced loop on the device thread (the asyncio task
        supervises it). Pacing on that thread keeps the tick timing independent of how busy the
        event loop is with HTTP and WebSocket work; results come back via call_soon_threadsafe."""
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self.io, self.open_devices)
        self.emit = lambda text, tick: loop.call_soon_threadsafe(self._publish, text, tick)
        self._task = asyncio.ensure_future(loop.run_in_executor(self.io, self.pace_forever))

    async def stop(self) -> None:
        self._stop = True
        if self._task is not None:
            try:
                await asyncio.wait_for(asyncio.shield(self._task), 5.0)
            except (asyncio.TimeoutError, asyncio.CancelledError):
                pass
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self.io, self.shutdown)
        self.io.shutdown(wait=True)

    def request_stop(self) -> None:
        self._stop = True

    def open_devices(self) -> None:
        """Open every device, then publish a complete status (requests are served from here
        on: status must be complete before the first tick lands)."""
        if self.rec_writer is None:  # started here, not in a tick (and with this thread's scheduling)
            self.rec_writer = RecordingWriter()
        self._open_devices()
        self._publish_snapshot(self.clock())

    def _open_devices(self) -> None:
        for d in self.rig.devices():
            try:
                d.open()
            except Exception as exc:  # keep serving: the page must show why
                self._enter_fault("device", f"{type(d).__name__}.open failed: {exc}")
                return
        hook = getattr(self.rig, "after_open", None)  # e.g. apply an explicit cable calibration
        if hook is not None:
            try:
                hook()
            except Exception as exc:
                self._enter_fault("device", f"after-open step failed: {type(exc).__name__}: {exc}")

    def shutdown(self) -> None:
        """After the pacing has stopped: end the run, pump off, slide held, devices closed."""
        if self.run is not None:
            self._end_run("aborted", "server shutdown")
        for rec, end in self._closing:
            rec.close(end)
        self._closing.clear()
        if self.rec_writer is not None:
            self.rec_writer.stop()
        errors = []
        for fn in (lambda: self.rig.pump.set(False), self.rig.slide.feed_hold):
            try:
                fn()
            except Exception as exc:
                errors.append(str(exc))
        for d in self.rig.devices():
            try:
                d.close()
            except Exception as exc:
                errors.append(f"{type(d).__name__}.close: {exc}")
        self.shutdown_errors = errors

    def _publish(self, text: str, tick: dict[str, Any]) -> None:
        for pub in list(self.publishers):
            try:
                pub(text, tick)
            except Exception:
                pass

    def _raise_priority(self) -> None:
        """Best effort, for this thread only, as control loops usually get: real-time FIFO
        scheduling when this loop owns its process (``realtime``; nothing else in it can hog the
        GIL) and the OS permits it, else a lower nice. Without the permission it stays as it is."""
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
        missed and skipped, never bunched up to catch up."""
        period = self.cfg.period_s
        self._raise_priority()
        deadline = self.clock()
        while not self._stop:
            now = self.clock()
            if deadline - now > 0:
                time.sleep(deadline - now)
            start = self.clock()
            late = start - deadline
            if late > period:
                n = int(late // period)
                self.missed_ticks += n
                deadline += n * period
            if self._prev_start is not None:
                self.periods_ms.append((start - self._prev_start) * 1e3)
            self._prev_start = start
            try:
                text, tick = self.tick_sync(start)
            except Exception as exc:  # a bug in a tick must not kill the loop: fault and go on
                self._enter_fault("internal", f"tick failed: {type(exc).__name__}: {exc}")
                text, tick = None, None
            if text is not None and self.emit is not None:
                try:
                    self.emit(text, tick)
                except RuntimeError:  # event loop closed during shutdown
                    return
            deadline += period

    # ---------------------------------------------------------------- one tick
    def tick_sync(self, now: float) -> tuple[str, dict[str, Any]]:
        c0, cpu0 = time.perf_counter(), time.thread_time()
        self._wall_start = time.time()
        dt = self.cfg.period_s
        self.tick_n += 1
        self._tick_events = []
        self._tick_run = None
        frame = self._read_devices(now)
        self._estimate(frame, now)
        self._health(now)
        self._drain_requests(now)
        desired, out = self._act(now, dt)
        compute_ms = (time.perf_counter() - c0) * 1e3
        self.computes_ms.append(compute_ms)
        self.compute_cpu_ms.append((time.thread_time() - cpu0) * 1e3)  # wall - CPU = waiting (GIL, CPU)
        overrun = compute_ms > 1e3 * dt * 0.8
        if overrun:
            self.overruns += 1
            if self.overruns % 20 == 1:
                self._event("warning", "overrun", f"tick took {compute_ms:.1f} ms of a {1e3 * dt:.1f} ms period")
        tick = self._tick_record(now, desired, out, compute_ms, overrun)
        self._record(tick)
        text = dumps(self._telemetry(tick))
        self._publish_snapshot(now)
        for fn in self.tick_listeners:
            try:
                fn(tick)
            except Exception:
                pass
        return text, tick

    def _read_devices(self, now: float):
        rig = self.rig
        frame = None
        try:
            self.reading = rig.actuators.read()
            self.slide_state = rig.slide.state()
            frame = rig.camera.latest()
            self.health_issue = None
        except Exception as exc:
            self.health_issue = f"{type(exc).__name__}: {exc}"
            if self.state != State.FAULT:
                self._enter_fault("device", self.health_issue)
        return frame

    def _estimate(self, frame, now: float) -> None:
        meas = None
        if frame is not None and frame.seq != self._last_seq:
            self._last_seq, self._last_frame_at = frame.seq, now
            try:
                meas = self.pipe.tracker.track(frame)
            except Exception as exc:
                self._fault_or_note("tracker", f"{type(exc).__name__}: {exc}")
        try:
            model = getattr(self.controller, "model_markers_mm", None)
            if model is not None and self.state in (State.READY, State.RUNNING, State.PAUSED):
                ts = self.pipe.estimator.update(meas, now, model_points_mm=model())
            else:
                ts = self.pipe.estimator.update(meas, now)
            if ts is not None and not np.all(np.isfinite(np.asarray(ts.seg_tips_mm))):
                raise StaleDataError("estimator produced non-finite tip positions")
            self.tip_state = ts
        except Exception as exc:
            self._fault_or_note("estimator", f"{type(exc).__name__}: {exc}")

    def _fault_or_note(self, kind: str, msg: str) -> None:
        self.health_issue = self.health_issue or f"{kind}: {msg}"
        if self.state != State.FAULT:
            self._enter_fault(kind, msg)

    def _health(self, now: float) -> None:
        r = self.reading
        if r is not None and any(int(e) != 0 for e in r.hardware_error):
            issue = f"servo hardware error status {list(r.hardware_error)}"
            self.health_issue = self.health_issue or issue
            if self.state != State.FAULT:
                self._enter_fault("servo", issue)
                try:  # a servo that reports a hardware error loses torque (it would anyway)
                    self.rig.actuators.set_torque(False)
                except Exception:
                    pass
        s = self.slide_state
        # GRBL powers up locked in alarm until homed: that is "home me", not a fault. An alarm
        # once homed (limit switch...) or well into homing (homing failed) is one. It does not
        # block reset: reset is what clears it (soft reset + unlock), then the slide re-homes.
        homing_failed = self.state == State.HOMING and now - self._homing_started > 0.5
        if s is not None and s.status == "alarm" and (self.homed or s.homed or homing_failed) \
                and self.state != State.FAULT:
            self._enter_fault("slide", f"slide alarm: {s.alarm}")
            self.homed = False
        if now - self._last_frame_at > self.cfg.camera_stale_s:
            issue = f"camera: no new frame for {now - self._last_frame_at:.2f} s"
            self.health_issue = self.health_issue or issue
            if self.state not in (State.FAULT, State.DISABLED):
                self._enter_fault("camera", issue)
        ts = self.tip_state
        moving = self.state in (State.RUNNING, State.PAUSED, State.HOMING) or self.jog is not None
        if ts is not None and ts.valid and moving and ts.max_age_s > self.cfg.marker_fault_s:
            stale = [k for k, v in ts.marker_age_s.items() if v > self.cfg.marker_fault_s]
            issue = f"tracking: marker(s) {stale} unseen for > {self.cfg.marker_fault_s} s"
            self.health_issue = self.health_issue or issue
            if self.state != State.FAULT:
                self._enter_fault("tracking", issue)

    # ---------------------------------------------------------------- requests
    def _drain_requests(self, now: float) -> None:
        pending = []
        while True:
            try:
                pending.append(self._requests.get_nowait())
            except queue.Empty:
                break
        pending.sort(key=lambda p: p.request != R.ABORT)  # abort first
        for p in pending:
            try:
                self._apply(p, now)
                if p.request == R.ABORT:  # submit -> applied, measured when it takes effect
                    self.abort_latency_ms.append((self.clock() - p.t_submit) * 1e3)
                    self.abort_ticks.append(self.tick_n - p.tick_submit)  # 1 = the next tick
                snap = self._publish_snapshot(now)  # a GET right after this POST must already see it
                if not p.future.done():
                    p.future.set_result(snap)
            except Exception as exc:
                if not p.future.done():
                    p.future.set_exception(exc)

    def _apply(self, p: _Pending, now: float) -> None:
        req = p.request
        v = check(self.state, req)
        if not v.ok:
            raise StateConflict(v.reason, state=self.state.value, needed=tuple(s.value for s in v.needed))
        act = self.rig.actuators
        if req == R.ENABLE:
            act.set_torque(True)
            self._hold_here()
        elif req == R.DISABLE:
            self._stop_motion("disabled")
            act.set_torque(False)
            self.last_cmd, self.homed = None, False
        elif req == R.HOME:
            self.jog = None
            self.rig.slide.home()
            self._homing_started = now
            if self.last_cmd is None:
                self._hold_here()
        elif req == R.RESET:
            if self.health_issue:
                raise StateConflict(f"fault cause still present: {self.health_issue}; fix it, then reset",
                                    state=self.state.value, needed=(State.FAULT.value,))
            self.rig.slide.reset()
            self.rig.pump.set(False)
            self.pump_on = False
            self.fault = None
            torque = bool(self.reading.torque_on) if self.reading is not None else False
            self._event("info", "reset", "fault cleared")
            self._hold_here()
            if not torque:
                self.state = State.DISABLED
                return
            self.state = State.READY if (self.homed and self.slide_state and self.slide_state.homed) else State.ENABLED
            self._reseed()
            return
        elif req == R.RUN:
            self._start_run(p.payload, now)
        elif req == R.PAUSE:
            self._pause("operator")
        elif req == R.RESUME:
            self._reseed()
            self.run.status = "running"
            self._event("info", "resume", "run resumed (setpoints re-seeded from measured state)")
        elif req == R.ABORT:
            reason = (p.payload or {}).get("reason", "operator") if isinstance(p.payload, dict) else "operator"
            if self.state == State.HOMING:
                self.rig.slide.feed_hold()
            self._stop_motion(f"aborted: {reason}")
        elif req == R.JOG:
            self._start_jog(p.payload)
        self.state = v.next_state

    def _hold_here(self) -> None:
        """Hold the measured pose: last command = what the actuators read now."""
        if self.reading is None:
            return
        q = np.asarray(self.reading.position_mm, float)
        h = float(self.slide_state.position_mm) if self.slide_state is not None else 0.0
        psi = config_from_cables(self.geometry, q)
        self.last_cmd = Command(psi_rad=psi, cables_mm=q, slide_mm=h, pump_on=False)
        self.slide_target = h

    def _measured_psi_h(self) -> tuple[np.ndarray, float]:
        q = np.asarray(self.reading.position_mm, float)
        return config_from_cables(self.geometry, q), float(self.slide_state.position_mm)

    def _reseed(self) -> None:
        if self.reading is not None and self.slide_state is not None:
            psi, h = self._measured_psi_h()
            self.controller.reset(psi, h)

    def _set_pump(self, on: bool) -> None:
        if on != self.pump_on:
            self.rig.pump.set(on)
            self.pump_on = on

    def _stop_motion(self, why: str) -> None:
        self.jog = None
        try:
            self._set_pump(False)
        except Exception as exc:
            self._event("error", "pump", f"pump off failed: {exc}")
        if self.run is not None:
            self._end_run("aborted", why)
        self._event("warning", "abort", why)

    def _pause(self, why: str) -> None:
        if self.run is not None:
            self.run.status = "paused"
        self._set_pump(False)
        self._event("warning", "pause", f"run paused: {why}")

    def reference_tip(self) -> np.ndarray:
        """Where a relative jog or a run's approach starts: the running jog's target, else the
        measured tip, else the model tip of the last command. Not forward(last command) first: in
        closed loop that carries the controller's correction of the model bias, so steps based on
        it drift by the bias."""
        if self.jog is not None:
            return np.asarray(self.jog["target"], float).copy()
        ts = self.tip_state
        if ts is not None and ts.valid and np.all(np.isfinite(ts.tip_mm)):
            return np.asarray(ts.tip_mm, float).copy()
        return self._commanded_tip()

    def _start_jog(self, payload: dict[str, Any]) -> None:
        ts = self.tip_state
        start = (np.asarray(ts.tip_mm, float).copy() if ts is not None and ts.valid
                 and np.all(np.isfinite(ts.tip_mm)) else self._commanded_tip())
        self.jog = {"ref": start, "target": np.asarray(payload["target_mm"], float),
                    "speed": float(payload["speed_mm_s"])}
        self._reseed()

    def _commanded_tip(self) -> np.ndarray:
        if self.last_cmd is None:
            return np.zeros(3)
        return np.asarray(forward(self.geometry, self.last_cmd.psi_rad, self.last_cmd.slide_mm).tip_mm, float)

    def _start_run(self, spec: RunSpec, now: float) -> None:
        if spec.loop == "closed" and (self.tip_state is None or not self.tip_state.valid):
            raise StateConflict("tracking not ready: every marker must be seen once before a closed-loop run",
                                state=self.state.value, needed=(State.READY.value,))
        self.controller = self.pipe.make_controller(spec.loop)
        self._reseed()
        run = RunState(run_id=new_run_id(), spec=spec, started_wall_s=time.time())
        run.approach_ref_mm = self.reference_tip()
        header = {"config": self.cfg.to_dict(), "run": {"run_id": run.run_id, **spec.header()},
                  "calibration": {"camera_to_rcm": None if self.pipe.camera_to_rcm is None
                                  else np.asarray(self.pipe.camera_to_rcm).tolist()},
                  "mode": self.rig.mode, "rate_hz": self.cfg.rate_hz}
        self.recorder = Recorder(self.cfg.recordings_dir, spec.name, header, writer=self.rec_writer)
        run.recording_id = self.recorder.id
        self.run = run
        self.runs[run.run_id] = run
        while len(self.runs) > 50:
            self.runs.popitem(last=False)
        self._event("info", "run", f"run {run.run_id} started: {spec.kind} {spec.name!r}, {spec.trials} trial(s), "
                                   f"{spec.loop} loop")

    def _end_run(self, status: str, why: str) -> None:
        run = self.run
        if run is None:
            return
        run.result = run.compute_result()
        run.status = status
        self._ended.append(run)
        self._event("info" if status == "done" else "warning", "run_end", f"run {run.run_id} {status}: {why}")
        self._set_pump_safe(False)
        if self.recorder is not None:  # closed after this tick's record is written (nothing lost)
            self._closing.append((self.recorder, {"status": status, "reason": why, "result": run.result}))
            self.recorder = None
        self.run = None

    def _set_pump_safe(self, on: bool) -> None:
        try:
            self._set_pump(on)
        except Exception:
            pass

    # ---------------------------------------------------------------- faults
    def _enter_fault(self, kind: str, detail: str) -> None:
        self.fault = {"kind": kind, "detail": detail, "t_s": self.clock() - self.t0}
        prev = self.state
        self.state = State.FAULT
        self.jog = None
        self._event("error", f"fault.{kind}", f"FAULT ({kind}) in {prev.value}: {detail}")
        for fn in (self.rig.slide.feed_hold, lambda: self.rig.pump.set(False)):
            try:
                fn()
            except Exception as exc:
                self._event("error", "fault.safe_state", f"safe-state step failed: {exc}")
        self.pump_on = False
        if self.run is not None:
            self._end_run("fault", f"{kind}: {detail}")

    # ---------------------------------------------------------------- control
    def _act(self, now: float, dt: float):
        st = self.state
        desired, out = None, None
        if st == State.HOMING:
            self._home_step(now, dt)
        elif st == State.READY and self.jog is not None:
            j = self.jog
            d = j["target"] - j["ref"]
            n = float(np.linalg.norm(d))
            step = j["speed"] * dt
            j["ref"] = j["target"].copy() if n <= step else j["ref"] + d * (step / n)
            vel = np.zeros(3) if n <= step else d / n * j["speed"]
            desired, out = j["ref"], self._control(j["ref"], vel, now, dt)
            if n <= step and out is not None and float(np.linalg.norm(out.error_mm)) < 0.5:
                self.jog = None
        elif st == State.RUNNING and self.run is not None:
            desired, out = self._run_step(now, dt)
        if self.state in (State.ENABLED, State.READY, State.PAUSED, State.HOMING) and self.last_cmd is not None \
                and out is None and st != State.HOMING:
            self._write(self.last_cmd)  # hold: keep the bus watchdog fed, pose unchanged
        return desired, out

    def _control(self, ref: np.ndarray, vel: np.ndarray | None, now: float, dt: float):
        try:
            out = self.controller.update(ref, vel, self.tip_state, now, dt)
            cmd = guard(self.geometry, out.command)
        except LimitError as exc:
            self._enter_fault("limits", str(exc))
            return None
        except VertipError as exc:
            self._enter_fault("control", f"{type(exc).__name__}: {exc}")
            return None
        if out.degraded == "pause" and self.state == State.RUNNING:
            self._pause("tracking too old: trajectory paused")
            self.state = State.PAUSED
        self._write(cmd)
        return out

    def _write(self, cmd: Command) -> None:
        if self.state == State.FAULT:
            return
        try:
            sent = self.rig.actuators.write_displacements(np.asarray(cmd.cables_mm, float))
            h = float(cmd.slide_mm)
            if self.slide_target is None or abs(h - self.slide_target) > 0.005:
                feed = max(1.0, min(40.0, abs(h - (self.slide_target or h)) / self.cfg.period_s * 1.5))
                self.slide_target = float(self.rig.slide.move_to(h, feed))
            q = np.asarray(sent if sent is not None else cmd.cables_mm, float)
            self.last_cmd = Command(psi_rad=np.asarray(cmd.psi_rad, float), cables_mm=q,
                                    slide_mm=h, pump_on=self.pump_on, clamped=cmd.clamped)
        except Exception as exc:
            self._enter_fault("device", f"write failed: {type(exc).__name__}: {exc}")

    def _home_step(self, now: float, dt: float) -> None:
        if now - self._homing_started > self.cfg.homing_timeout_s:
            self._enter_fault("homing", f"homing did not finish within {self.cfg.homing_timeout_s} s")
            return
        q = np.asarray(self.last_cmd.cables_mm if self.last_cmd is not None else np.zeros(self.geometry.n_cables))
        step = self.cfg.home_cable_speed_mm_s * dt
        q = q + np.clip(-q, -step, step)
        psi = config_from_cables(self.geometry, q)
        h = float(self.slide_state.position_mm) if self.slide_state is not None else 0.0
        self.slide_target = h  # the slide is homing by itself: never send it moves now
        try:
            sent = self.rig.actuators.write_displacements(q)
            self.last_cmd = Command(psi_rad=psi, cables_mm=np.asarray(sent, float), slide_mm=h)
        except Exception as exc:
            self._enter_fault("device", f"write failed while homing: {exc}")
            return
        s = self.slide_state
        if np.max(np.abs(q)) < 1e-6 and s is not None and s.homed and s.status == "idle":
            self.homed = True
            self.state = check(State.HOMING, R.HOMED).next_state
            self._hold_here()
            self._reseed()
            self._event("info", "homed", f"homed: cables straight, slide at {h:.2f} mm")

    def _run_step(self, now: float, dt: float):
        run = self.run
        spec = run.spec
        lease = self.lease
        if spec.origin == "browser" and lease is not None and \
                lease.silent_s(spec.client_id) > self.cfg.browser_silence_s:
            self._pause(f"operator connection silent > {self.cfg.browser_silence_s} s")
            self.state = State.PAUSED
            return None, None
        if run.phase == "approach":
            target, _ = spec.sample(0.0)
            d = target - run.approach_ref_mm
            n = float(np.linalg.norm(d))
            step = self.cfg.approach_speed_mm_s * dt
            if n <= step:
                run.approach_ref_mm = target
            else:
                run.approach_ref_mm = run.approach_ref_mm + d * (step / n)
            out = self._control(run.approach_ref_mm, None, now, dt)
            if n <= step and out is not None:
                run.phase, run.t_run_s = "track", 0.0
                if spec.pump:
                    self._set_pump(True)
            return run.approach_ref_mm, out
        ref, vel = spec.sample(run.t_run_s)
        if spec.pump:
            self._set_pump(spec.pump_at(run.t_run_s))
        out = self._control(ref, vel, now, dt)
        if self.run is None:  # faulted inside control
            return ref, out
        tip = None if self.tip_state is None else np.asarray(self.tip_state.tip_mm, float)
        run.log_sample(ref, tip, None if self.tip_state is None else self.tip_state.tip_angle_deg)
        self._tick_run = (run.run_id, run.trial, "track", run.t_run_s, tip is not None)
        run.t_run_s += dt
        cleared = spec.meta.get("stop_when_cleared")
        removed = run.extra.get("fraction_removed")  # written by whatever measures the blood (sim pool)
        if cleared is not None and removed is not None and removed >= cleared:
            self._end_run("done", f"region clear: {100 * removed:.1f} % of the blood removed "
                                  f"at {run.t_run_s:.1f} of {spec.duration_s:.1f} s")
            self.state = check(State.RUNNING, R.FINISH).next_state
            return ref, out
        if run.t_run_s > spec.duration_s + 1e-9:
            if run.trial < spec.trials:
                run.trial += 1
                run.phase = "approach"
                run.approach_ref_mm = ref
                self._set_pump(False)
                self._event("info", "trial", f"trial {run.trial}/{spec.trials}")
            else:
                self._end_run("done", "completed")
                self.state = check(State.RUNNING, R.FINISH).next_state
        return ref, out

    # ---------------------------------------------------------------- outputs
    def _event(self, level: str, kind: str, message: str) -> None:
        ev = {"t_s": round(self.clock() - self.t0, 4), "level": level, "kind": kind, "message": message}
        self._tick_events.append(ev)
        self.events.append(ev)

    def _tick_record(self, now, desired, out, compute_ms, overrun) -> dict[str, Any]:
        ts = self.tip_state
        tip = None if ts is None else np.asarray(ts.tip_mm, float)
        cmd = self.last_cmd
        err = None
        if desired is not None and tip is not None:
            err = float(np.linalg.norm(np.asarray(desired) - tip))
        run = self.run
        if self._tick_run is not None:  # this tick's tracking sample (also on the tick a run ends)
            rid, trial, phase, t_run, sample = self._tick_run
        elif run is not None:
            rid, trial, phase, t_run, sample = run.run_id, run.trial, run.phase, run.t_run_s, False
        else:
            rid = trial = phase = t_run = None
            sample = False
        rec: dict[str, Any] = {
            "type": "tick", "tick": self.tick_n, "t_s": round(now - self.t0, 6), "wall_s": self._wall_start,
            "state": self.state.value, "run_id": rid, "trial": trial, "phase": phase,
            "run_t_s": None if t_run is None else round(t_run, 6), "sample": sample,
            "error_mm": err, "theta_deg": None if ts is None else float(ts.tip_angle_deg),
            "h_mm": None if cmd is None else float(cmd.slide_mm),
            "h_meas_mm": None if self.slide_state is None else float(self.slide_state.position_mm),
            "pump_on": self.pump_on, "degraded": getattr(out, "degraded", None),
            "clamped": ",".join(cmd.clamped) if cmd is not None and cmd.clamped else "",
            "period_ms": self.periods_ms[-1] if self.periods_ms else None, "compute_ms": round(compute_ms, 3),
            "overrun": overrun,
        }
        for i, a in enumerate("xyz"):
            rec[f"des_{a}_mm"] = None if desired is None else float(desired[i])
            rec[f"tip_{a}_mm"] = None if tip is None else float(tip[i])
        if ts is not None:
            for k, p in enumerate(np.asarray(ts.seg_tips_mm, float)):
                for i, a in enumerate("xyz"):
                    rec[f"seg{k + 1}_{a}_mm"] = float(p[i])
        psi = None if cmd is None else np.asarray(cmd.psi_rad, float)
        q = None if cmd is None else np.asarray(cmd.cables_mm, float)
        for i in range(2 * self.geometry.n_segments):
            rec[f"psi{i}_rad"] = None if psi is None else float(psi[i])
        for i in range(self.geometry.n_cables):
            rec[f"q{i}_mm"] = None if q is None else float(q[i])
        if run is not None and run.extra:
            rec.update({f"suction_{k}": v for k, v in run.extra.items() if np.isscalar(v)})
        rec["events"] = list(self._tick_events)
        return rec

    def _record(self, tick: dict[str, Any]) -> None:
        lines = [{k: v for k, v in tick.items() if k != "events"}]
        lines += [{"type": "event", **e} for e in self._tick_events]
        if self.recorder is not None:
            self.recorder.append(lines)
        while self._closing:
            rec, end = self._closing.pop(0)
            rec.append(lines)
            rec.close_soon(end)  # the fsync happens on the recorder's thread, not in this tick

    def _telemetry(self, tick: dict[str, Any]) -> dict[str, Any]:
        return telemetry_from_record(tick, self.geometry.n_segments, self.geometry.n_cables, self.run)

    def _status_core(self, now: float | None = None) -> dict[str, Any]:
        ts = self.tip_state
        cmd = self.last_cmd
        return {
            "state": self.state.value, "mode": self.rig.mode, "reason": self.reason, "fault": self.fault,
            "tick": self.tick_n, "t_s": (now or self.clock()) - self.t0,
            "tip_mm": None if ts is None else np.asarray(ts.tip_mm, float).tolist(),
            "theta_deg": None if ts is None else float(ts.tip_angle_deg),
            "tracking_valid": bool(ts.valid) if ts is not None else False,
            "psi_rad": None if cmd is None else np.asarray(cmd.psi_rad, float).tolist(),
            "cables_mm": None if cmd is None else np.asarray(cmd.cables_mm, float).tolist(),
            "h_mm": None if cmd is None else float(cmd.slide_mm),
            "pump_on": self.pump_on, "homed": self.homed, "jogging": self.jog is not None,
            "run": None if self.run is None else self.run.info(),
            "recording_id": None if self.recorder is None else self.recorder.id,
            # disk trouble while recording (full, permissions): shown, the run goes on
            "recording_errors": [] if self.recorder is None else list(self.recorder.errors[-3:]),
            "health_issue": self.health_issue,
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
        self._changed_runs.intersection_update(self.run_infos)  # in-process nobody takes them
        self.snapshot = snap
        return snap

    def peek_changed_run_infos(self) -> dict[str, dict[str, Any]]:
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
        return self.run_infos.get(run_id)

    def loop_stats(self) -> dict[str, Any]:
        p = np.asarray(self.periods_ms, float)
        c = np.asarray(self.computes_ms, float)
        cc = np.asarray(self.compute_cpu_ms, float)
        a = np.asarray(self.abort_latency_ms, float)
        err = np.abs(p - 1e3 * self.cfg.period_s)
        return {"rate_hz": self.cfg.rate_hz, "ticks": self.tick_n,
                "period_ms_p50": percentile(p, 50), "period_ms_p99": percentile(p, 99),
                "period_err_ms_p99": percentile(err, 99), "period_ms_max": float(p.max()) if p.size else None,
                "abort_ms_p50": percentile(a, 50), "abort_ms_p99": percentile(a, 99),
                "abort_ticks_max": max(self.abort_ticks) if self.abort_ticks else None,
                "compute_ms_p50": percentile(c, 50), "compute_ms_p99": percentile(c, 99),
                "compute_cpu_ms_p50": percentile(cc, 50), "compute_cpu_ms_p99": percentile(cc, 99),
                "overruns": self.overruns, "missed_ticks": self.missed_ticks,
                "scheduling": self.scheduling}


def telemetry_from_record(tick: dict[str, Any], n_segments: int, n_cables: int, run: RunState | None = None,
                          replay: bool = False) -> dict[str, Any]:
    """The WebSocket message for one tick (arrays regrouped from the flat recording record)."""
    vec = lambda p: None if tick.get(f"{p}_x_mm") is None else [tick[f"{p}_{a}_mm"] for a in "xyz"]
    psi = [tick.get(f"psi{i}_rad") for i in range(2 * n_segments)]
    q = [tick.get(f"q{i}_mm") for i in range(n_cables)]
    return {"type": "tick", "replay": replay, "tick": tick["tick"], "t_s": tick["t_s"], "wall_s": tick["wall_s"],
            "state": tick["state"], "desired_tip_mm": vec("des"), "tip_mm": vec("tip"),
            "seg_tips_mm": [vec(f"seg{k + 1}") for k in range(n_segments)],
            "error_mm": tick.get("error_mm"), "theta_deg": tick.get("theta_deg"),
            "psi_rad": None if psi[0] is None else psi, "cables_mm": None if q[0] is None else q,
            "h_mm": tick.get("h_mm"), "pump_on": tick.get("pump_on"), "degraded": tick.get("degraded"),
            "run": None if tick.get("run_id") is None else {
                "run_id": tick["run_id"], "trial": tick.get("trial"), "phase": tick.get("phase"),
                "progress": run.progress if run is not None else None},
            "events": tick.get("events", []),
            "loop": {"period_ms": tick.get("period_ms"), "compute_ms": tick.get("compute_ms"),
                     "overrun": tick.get("overrun", False)}}
