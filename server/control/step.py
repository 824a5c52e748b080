"""One control tick, top to bottom: ``ControlStep.step(now_s) -> TickRecord``.

read each device (guarded, budgeted) -> track -> estimate -> supervise (health, dead-man, the
requests in arrival order) -> reference of the one active motion (a live suction run's: the
strategy's newest fresh target, server/control/live_run.py) -> control -> clamp once
(``guard``) -> write -> record. No threads are started here and the clock is injected: the
console's loop, ``vertip bench`` and the tests all drive this same step.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any, cast

import numpy as np

from vertip.core.errors import DeviceAlarm, LimitError, StaleDataError, VertipError
from vertip.core.kinematics import config_from_cables
from vertip.core.types import Command
from vertip.server.config import ServerConfig
from vertip.server.control.devices import DeviceIO, DeviceLate, DeviceReadings
from vertip.server.control.health import HealthMixin
from vertip.server.control.inputs import BloodInput, TargetInput, accept, accept_target
from vertip.server.control.live_run import advance_live, live_events
from vertip.server.control.motion import Homing, Jog, Settle, advance_run, next_trial, trial_over
from vertip.server.control.posture import PostureMixin
from vertip.server.control.records import EventRecord, RunTag, TickRecord, vec3
from vertip.server.control.recovery import FRESH_S, Recovery, RecoveryMixin
from vertip.server.control.requests import RequestsMixin
from vertip.server.control.supervisor import Supervisor
from vertip.server.control.vision import TrackingWorker
from vertip.server.limits import guard
from vertip.server.pipeline import Pipeline
from vertip.server.runs import RunState
from vertip.server.states import Request, State

R = Request
MOVING = (State.RUNNING, State.HOMING)
STAGES = ("read", "estimate", "supervise", "act")  # ControlStep.stage_ms, in tick order


class ControlStep(HealthMixin, RequestsMixin, RecoveryMixin, PostureMixin):
    """The loop's state and its tick. Mutable robot state lives only here."""

    def __init__(
        self,
        config: ServerConfig,
        rig: Any,
        pipeline: Pipeline,
        *,
        lease: Any = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.cfg, self.rig, self.pipe, self.lease, self.clock = config, rig, pipeline, lease, clock
        self.geometry = config.geometry
        self.sup = Supervisor(clock)
        budget = config.device_budget_s if rig.mode == "hardware" else None
        self.io = DeviceIO(rig, budget_s=budget, late_ticks_fault=2, action_budget_s=config.action_budget_s)
        # a rig without a tracking camera ([camera] kind = "absent") runs open loop: no stale-camera
        # fault, jogs on the model, closed-loop runs refused with what to do instead
        self.camera_absent = bool(getattr(rig.camera, "absent", False))
        self.controller = pipeline.make_controller("open" if self.camera_absent else "closed")
        self.reason = ""
        self.fault: dict[str, Any] | None = None
        self.device_issues: dict[str, str] = {}  # device -> last failure (cleared when it reads again)
        self.health_issue: str | None = None
        self.run: RunState | None = None
        self.motion: Jog | Homing | Recovery | Settle | None = None  # one at a time (a run is self.run)
        self.last_desired: np.ndarray | None = None  # the reference of the last tick's motion
        self.runs: collections.OrderedDict[str, RunState] = collections.OrderedDict()
        self.last_cmd: Command | None = None
        self.slide_target: float | None = None
        self.pump_on = False
        self.homed = False
        self.tip_state = None
        self.reading = None
        self.slide_state = None
        self.blood_input: BloodInput | None = None  # newest measured blood (any thread sets it: submit_input)
        self.target_input: TargetInput | None = None  # newest live suction target (likewise)
        self.run_started_s: float | None = None  # loop clock at the active run's start (inputs older are ignored)
        self.tick_n = 0
        self.extra_tick = False  # this tick is off the schedule (an abort's): it has no period
        self.stage_ms: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # see STAGES
        self.sim_ms = 0.0  # of the tick's compute: the simulator's physics (sim devices only)
        world = getattr(rig, "world", None)  # the simulated world: None on a real rig (and test fakes)
        self._world = world if hasattr(world, "physics_s") else None
        self.t0 = clock()
        self._last_seq = None
        self.vision: TrackingWorker | None = None  # set: frames are tracked between ticks, not in them
        self._last_frame_at = self.t0
        self._tick_events: list[EventRecord] = []
        self._tick_run: RunTag | None = None
        self.events: collections.deque = collections.deque(maxlen=200)
        self.periods_ms: collections.deque = collections.deque(maxlen=2000)
        self.abort_latency_ms: collections.deque = collections.deque(maxlen=2000)
        self.abort_ticks: collections.deque = collections.deque(maxlen=2000)
        self.on_applied: Callable[[float], dict[str, Any]] = lambda now: {}
        self.on_run_start: Callable[[RunState], None] = lambda run: None
        self.on_run_end: Callable[[RunState, dict[str, Any]], None] = lambda run, end: None

    @property
    def state(self) -> State:
        """The supervisor's state now."""
        return self.sup.state

    def submit_input(self, m: BloodInput | TargetInput) -> None:
        """Any thread: the newest blood measurement or live target; the next tick of its run reads it."""
        if isinstance(m, BloodInput):
            self.blood_input = m  # one reference assignment: atomic, no lock needed
        elif isinstance(m, TargetInput):
            self.target_input = m
        else:
            raise TypeError(f"submit_input takes a BloodInput or a TargetInput, got {type(m).__name__}")

    @property
    def jog(self) -> Jog | None:
        """The running jog, if the current motion is one."""
        return self.motion if isinstance(self.motion, Jog) else None

    # ================================================================ the tick
    def step(self, now: float) -> TickRecord:
        """One tick at loop time ``now`` (s): read, estimate, supervise, act; returns its record."""
        c0 = time.perf_counter()
        sim0 = self._sim_physics_s()
        wall = time.time()
        dt = self.cfg.period_s
        self.tick_n += 1
        self._tick_events, self._tick_run = [], None
        readings = self.io.read()
        self._take_readings(readings)
        c1 = time.perf_counter()
        self._estimate(readings.frame, now)
        c2 = time.perf_counter()
        self._health(now)
        self._deadman()
        self._apply_requests(now)
        c3 = time.perf_counter()
        desired, out = self._act(now, dt)
        self.last_desired = None if desired is None else np.asarray(desired, float)
        c4 = time.perf_counter()
        # where the tick's time goes (ms): read devices, track+estimate, supervise, control+write
        self.stage_ms = (1e3 * (c1 - c0), 1e3 * (c2 - c1), 1e3 * (c3 - c2), 1e3 * (c4 - c3))
        # of which the simulator's own physics, run inside the sim devices' reads and writes
        self.sim_ms = 1e3 * (self._sim_physics_s() - sim0)
        return self._record(now, wall, desired, out, 1e3 * (c4 - c0), dt)

    def _sim_physics_s(self) -> float:
        """Seconds this thread spent in the simulated world's physics (0 on a real rig)."""
        return 0.0 if self._world is None else float(self._world.physics_s())

    # ---------------------------------------------------------------- read
    def _take_readings(self, r: DeviceReadings) -> None:
        for name, value in (("actuators", r.cables), ("slide", r.slide), ("camera", r.frame)):
            if name in r.errors:
                self.device_issues[name] = r.errors[name]
            elif value is not None or name == "camera":
                self.device_issues.pop(name, None)
        if r.cables is not None:
            self.reading = r.cables
        if r.slide is not None:
            self.slide_state = r.slide
        for name, why in r.errors.items():
            if name in r.alarms:  # the device locked itself (reset, then home)
                self._fault(name, why)
            else:
                self._fault("device", why, device=name)

    def _estimate(self, frame, now: float) -> None:
        meas = None
        if frame is not None and frame.seq != self._last_seq:
            self._last_seq, self._last_frame_at = frame.seq, now
            if self.vision is None:
                try:
                    meas = self.pipe.tracker.track(frame)
                except Exception as exc:
                    self._fault("tracker", f"{type(exc).__name__}: {exc}")
        if self.vision is not None:  # tracked between ticks (server/control/vision.py)
            done = self.vision.take()
            if done is not None and done.error is not None:
                self._fault("tracker", done.error)
            elif done is not None:
                meas = done.measurement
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
            self._fault("estimator", f"{type(exc).__name__}: {exc}")

    # ---------------------------------------------------------------- supervise: health.py (HealthMixin)
    # ---------------------------------------------------------------- act
    def _act(self, now: float, dt: float):
        st = self.state
        desired, out = None, None
        if st == State.HOMING:
            self._home_step(now, dt)
            return None, None
        if st == State.READY and self.jog is not None:
            ref, vel, reached = self.jog.advance(dt)
            desired, out = ref.copy(), self._control(ref, vel, now, dt)
            if reached and out is not None and float(np.linalg.norm(out.error_mm)) < 0.5:
                self.motion = None
        elif st == State.RUNNING and self.run is not None:
            desired, out = self._run_step(now, dt)
        elif st == State.PAUSED and isinstance(self.motion, Recovery):
            self._recovery_step(now, dt)
            return None, None
        elif st in (State.READY, State.PAUSED) and isinstance(self.motion, Settle):
            m = self.motion
            desired, out = m.point_mm.copy(), self._control(m.point_mm, np.zeros(3), now, dt)
            m.ticks_left -= 1
            if m.ticks_left <= 0 and self.motion is m:
                self.motion = None  # the last command is now the still one: held from here
        if self.state in (State.ENABLED, State.READY, State.PAUSED) and self.last_cmd is not None and out is None:
            self._write(self.last_cmd)  # hold: keeps the servo watchdog fed, pose unchanged
        return desired, out

    def _run_step(self, now: float, dt: float):
        run = cast(RunState, self.run)  # RUNNING: a run is active
        live = run.spec.meta.get("live")
        target = None
        if live is None:
            rt = advance_run(run, dt, approach_speed_mm_s=self.cfg.approach_speed_mm_s, settle_s=self.cfg.run_settle_s)
        else:  # the live strategy's newest target, at no more than its speed and the jog limit
            target = accept_target(self.target_input, run.run_id, self.run_started_s, now)
            speed = min(float(live["speed_mm_s"]), self.cfg.jog_speed_max_mm_s)
            kw = dict(approach_speed_mm_s=self.cfg.approach_speed_mm_s, settle_s=self.cfg.run_settle_s)
            rt = advance_live(run, target, dt, speed_mm_s=speed, **kw)
            for level, kind, message in live_events(run, target, run.phase == "track"):
                self._event(level, kind, message)
        self._set_pump(bool(rt.pump_on))
        out = self._control(rt.ref_mm, rt.vel_mm_s, now, dt)
        if self.run is None:  # faulted inside control
            return rt.ref_mm, out
        tip = None if self.tip_state is None else np.asarray(self.tip_state.tip_mm, float)
        if rt.sample:
            run.log_sample(rt.ref_mm, tip, None if self.tip_state is None else self.tip_state.tip_angle_deg)
        self._tick_run = RunTag(run.run_id, rt.trial, rt.phase, rt.run_t_s, rt.sample and tip is not None, run.progress)
        cleared = run.spec.meta.get("stop_when_cleared")
        blood = accept(self.blood_input, run.run_id, self.run_started_s)  # measured blood: an input of the tick
        removed = None if blood is None else blood.fraction_removed
        if blood is not None:  # recorded with this tick (the record's suction_* columns)
            run.extra.update(
                fraction_removed=round(blood.fraction_removed, 4),
                measured_area_mm2=round(blood.area_mm2, 1),
                measured_t_s=round(blood.t_s - self.t0, 3),
            )
        if target is not None and target.clear and rt.sample:
            self._end_run("done", f"field measured clear by the live strategy at {run.t_run_s:.1f} s")
            self.sup.transition(R.FINISH)
        elif cleared is not None and removed is not None and rt.sample and removed >= cleared:
            self._end_run(
                "done",
                f"region clear: {100 * removed:.1f} % of the blood removed "
                f"at {run.t_run_s:.1f} of {run.spec.duration_s:.1f} s",
            )
            self.sup.transition(R.FINISH)
        elif trial_over(run):
            if run.trial < run.spec.trials:
                next_trial(run, rt.ref_mm)
                self._set_pump(False)
                self._event("info", "trial", f"trial {run.trial}/{run.spec.trials}")
            else:
                self._end_run("done", "completed")
                self.sup.transition(R.FINISH)
        if self.run is None and self.state == State.READY:  # ended: come to rest on its last point
            self._settle_at(rt.ref_mm)
        return rt.ref_mm, out

    def _home_step(self, now: float, dt: float) -> None:
        if now - cast(Homing, self.motion).started_s > self.cfg.homing_timeout_s:
            self._fault("homing", f"homing did not finish within {self.cfg.homing_timeout_s} s")
            return
        q = np.asarray(self.last_cmd.cables_mm if self.last_cmd is not None else np.zeros(self.geometry.n_cables))
        step = self.cfg.home_cable_speed_mm_s * dt
        q = q + np.clip(-q, -step, step)
        h = float(self.slide_state.position_mm) if self.slide_state is not None else 0.0
        self.slide_target = h  # the slide homes by itself: never send it moves now
        cmd = self._guarded(Command(psi_rad=config_from_cables(self.geometry, q), cables_mm=q, slide_mm=h))
        if cmd is None or not self._write_cables(cmd):
            return
        s = self.slide_state
        if np.max(np.abs(q)) < 1e-6 and s is not None and s.homed and s.status == "idle":
            self.homed = True
            self.motion = None
            self.sup.transition(R.HOMED)
            self._hold_here()
            self._reseed()
            self._event("info", "homed", f"homed: cables straight, slide at {h:.2f} mm")

    def _guarded(self, cmd: Command) -> Command | None:
        """The one clamp before the actuators; a refused command is a FAULT."""
        try:
            return guard(self.geometry, cmd)
        except LimitError as exc:
            self._fault("limits", str(exc))
            return None

    def _control(self, ref: np.ndarray, vel: np.ndarray | None, now: float, dt: float):
        try:
            out = self.controller.update(ref, vel, self.tip_state, now, dt)
        except VertipError as exc:
            self._fault("control", f"{type(exc).__name__}: {exc}")
            return None
        cmd = self._guarded(out.command)
        if cmd is None:
            return None
        # a rig without a camera has nothing to track: its open loop's commands do not wait on it
        tracking_lost = out.degraded == "pause" and not self.camera_absent
        if tracking_lost and self._recoverable():
            self._lose_tracking(
                now, self._stale(self.tip_state, FRESH_S) if self.tip_state is not None else [], "tracking too old"
            )
        elif tracking_lost and self.state == State.RUNNING:
            self._pause("tracking too old: trajectory paused")
            self.sup.transition(R.PAUSE)
        self._write(cmd)
        if self.state == State.RUNNING and self.run is not None and self.run.spec.loop == "closed":
            self._remember(now)
        return out

    # ---------------------------------------------------------------- write
    def _write_cables(self, cmd: Command) -> bool:
        try:
            sent = self.io.call("actuators", self.rig.actuators.write_displacements, np.asarray(cmd.cables_mm, float))
        except DeviceLate:
            return False  # the bus is busy with the previous write: skip, the next tick writes again
        except Exception as exc:
            self._fault("device", f"actuators: write failed: {type(exc).__name__}: {exc}", device="actuators")
            return False
        q = np.asarray(sent if sent is not None else cmd.cables_mm, float)
        self.last_cmd = Command(
            psi_rad=np.asarray(cmd.psi_rad, float),
            cables_mm=q,
            slide_mm=float(cmd.slide_mm),
            pump_on=self.pump_on,
            clamped=cmd.clamped,
        )
        return True

    def _write(self, cmd: Command) -> None:
        if self.state == State.FAULT or not self._write_cables(cmd):
            return
        h = float(cmd.slide_mm)
        if self.slide_target is None or abs(h - self.slide_target) > 0.005:
            feed = max(1.0, min(40.0, abs(h - (self.slide_target or h)) / self.cfg.period_s * 1.5))
            try:
                self.slide_target = float(self.io.call("slide", self.rig.slide.move_to, h, feed))
            except DeviceLate:
                pass
            except DeviceAlarm as exc:  # the alarm reached the move before the status read showed it
                self._fault("slide", f"slide alarm: {exc}")
            except Exception as exc:
                self._fault("device", f"slide: move failed: {type(exc).__name__}: {exc}", device="slide")

    # ---------------------------------------------------------------- record
    def _record(self, now: float, wall: float, desired, out, compute_ms: float, dt: float) -> TickRecord:
        ts, cmd = self.tip_state, self.last_cmd
        tip = None if ts is None else np.asarray(ts.tip_mm, float)
        err = None if desired is None or tip is None else float(np.linalg.norm(np.asarray(desired) - tip))
        run = self.run
        tag = self._tick_run
        if tag is None and run is not None:
            tag = RunTag(run.run_id, run.trial, run.phase, run.t_run_s, False, run.progress)
        extra = tuple(
            (f"suction_{k}", float(v))  # type: ignore[arg-type]  # np.isscalar narrows v to numpy's scalars
            for k, v in (run.extra.items() if run is not None else ())
            if np.isscalar(v) and not isinstance(v, str)
        ) + self._truth(desired)
        return TickRecord(
            tick=self.tick_n,
            t_s=now - self.t0,
            wall_s=wall,
            state=self.state.value,
            run=tag,
            desired_tip_mm=vec3(desired),
            tip_mm=vec3(tip),
            seg_tips_mm=None if ts is None else tuple(vec3(p) for p in np.asarray(ts.seg_tips_mm, float)),
            error_mm=err,
            theta_deg=None if ts is None else float(ts.tip_angle_deg),
            psi_rad=None if cmd is None else tuple(float(v) for v in cmd.psi_rad),
            cables_mm=None if cmd is None else tuple(float(v) for v in cmd.cables_mm),
            h_mm=None if cmd is None else float(cmd.slide_mm),
            h_meas_mm=None if self.slide_state is None else float(self.slide_state.position_mm),
            pump_on=self.pump_on,
            degraded=getattr(out, "degraded", None),
            clamped=tuple(cmd.clamped) if cmd is not None and cmd.clamped else (),
            period_ms=self.periods_ms[-1] if self.periods_ms and not self.extra_tick else None,
            compute_ms=compute_ms,
            overrun=compute_ms > 1e3 * dt * 0.8,
            device_errors=tuple(self.device_issues.values()),
            extra=extra,
            events=tuple(self._tick_events),
        )

    def _truth(self, desired) -> tuple[tuple[str, float], ...]:
        """On the simulator only: the true tip error and Θ beside what the camera measures (the
        operator sees both, labelled); nothing on the control path reads them."""
        truth = getattr(self.rig, "ground_truth", None) if getattr(self.rig, "mode", None) == "sim" else None
        if truth is None:
            return ()
        try:
            gt = truth()
        except Exception:  # a sim rig without a world (test fakes): no truth to show
            return ()
        out = [("truth_theta_deg", float(gt["tip_angle_deg"]))]
        if desired is not None:
            out.append(("truth_error_mm", float(np.linalg.norm(np.asarray(desired, float) - gt["tip_mm"]))))
        return tuple(out)

    def _event(self, level: str, kind: str, message: str) -> None:
        ev = EventRecord(round(self.clock() - self.t0, 4), level, kind, message)
        self._tick_events.append(ev)
        self.events.append(ev.to_dict())

    # ---------------------------------------------------------------- helpers
    def _safe_call(self, device: str, fn, *args) -> bool:
        try:
            self.io.call(device, fn, *args)
            return True
        except Exception as exc:
            self._event("error", "safe_state", f"{device}: {type(exc).__name__}: {exc}")
            return False

    def _set_pump(self, on: bool) -> None:
        if on != self.pump_on:
            if self._safe_call("pump", self.rig.pump.set, on) or not on:
                self.pump_on = on
