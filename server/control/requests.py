"""What each operator request does inside the tick, and how motions and runs start and end.

Part of ``ControlStep`` (a mixin so the tick in step.py reads top to bottom): requests are applied
in server arrival order; every state change goes through the supervisor's table; starting any
motion ends the previous one and its target (nothing resumes on its own).
"""

from __future__ import annotations

import time
from typing import Any, cast

import numpy as np

from vertip.server.control.motion import Homing, Jog, Settle
from vertip.server.control.step_state import StepState
from vertip.server.control.supervisor import Pending
from vertip.server.errors import StateConflict
from vertip.server.runs import RunSpec, RunState, new_run_id
from vertip.server.states import Request, State

R = Request


class RequestsMixin(StepState):
    """ControlStep's part: apply the queued requests in arrival order; start and end motions and runs."""

    # ---------------------------------------------------------------- requests
    def _apply_requests(self, now: float) -> None:
        for p in self.sup.take():
            try:
                self.sup.admit(p)
                self._apply(p, now)
                if p.request == R.ABORT:  # submit -> applied, measured when it takes effect
                    self.abort_latency_ms.append((self.clock() - p.t_submit) * 1e3)
                    self.abort_ticks.append(self.tick_n - p.tick_submit)  # 1 = the next tick
                snap = self.on_applied(now)  # a GET right after this POST must already see it
                if not p.future.done():
                    p.future.set_result(snap)
            except Exception as exc:
                if not p.future.done():
                    p.future.set_exception(exc)

    def _apply(self, p: Pending, now: float) -> None:
        req = p.request
        self.sup.require(req)  # legal here? (409 naming the states that allow it) before any side effect
        act = self.rig.actuators
        if req == R.ENABLE:
            self.io.action("actuators", act.set_torque, True)
            self._hold_here()
        elif req == R.DISABLE:
            self._stop_motion("disabled")
            self.io.action("actuators", act.set_torque, False)
            self.last_cmd, self.homed = None, False
        elif req == R.HOME:
            self._stop_motion("homing", quiet=True)
            self.io.action("slide", self.rig.slide.home)
            self.motion = Homing(started_s=now, owner=p.owner)
            if self.last_cmd is None:
                self._hold_here()
        elif req == R.RESET:
            self._reset()
        elif req == R.REBOOT:
            self._reboot_servos()
        elif req == R.RUN:
            self._start_run(p.payload, now, p.owner)
        elif req == R.PAUSE:
            self._pause("operator")
            self._settle_at(self.stop_point())
        elif req == R.RESUME:
            self.motion = None  # ends a tracking recovery (one motion at a time)
            self._reseed()
            run = cast(RunState, self.run)  # the state table allows RESUME only with a paused run
            run.status = "running"
            if p.owner is not None:
                run.owner = p.owner
            self._event("info", "resume", "run resumed (setpoints re-seeded from measured state)")
        elif req == R.ABORT:
            reason = (p.payload or {}).get("reason", "operator") if isinstance(p.payload, dict) else "operator"
            homing = self.state == State.HOMING
            if homing:
                self._safe_call("slide", self.rig.slide.feed_hold)
            # a paused run is at rest already; a tracking recovery has no view of the tip to settle on
            moved = self.state == State.RUNNING or isinstance(self.motion, (Jog, Settle))
            self._stop_motion(f"aborted: {reason}")
            if moved and not homing:  # stop where the tip is, not where the last (leading) command goes
                self._settle_at(self.stop_point())
        elif req == R.JOG:
            self._start_jog(p.payload, p.owner)
        self.sup.transition(req)

    def _reset(self) -> None:
        """FAULT -> ENABLED (torque on, holding the measured pose); READY needs a re-home."""
        if self.health_issue:
            raise StateConflict(
                f"fault cause still present: {self.health_issue}; fix it, then reset",
                state=self.state.value,
                needed=(State.FAULT.value,),
            )
        self.io.action("slide", self.rig.slide.reset)
        self.io.action("pump", self.rig.pump.set, False)
        self.pump_on = False
        self.io.action("actuators", self.rig.actuators.set_torque, True)
        self.fault = None
        self.homed = False
        self.motion = None
        self._hold_here()
        self._reseed()
        self._event("info", "reset", "fault cleared: enabled, home before running")

    def _reboot_servos(self) -> None:
        reboot = getattr(self.rig.actuators, "reboot", None)
        if reboot is None:
            raise StateConflict("these actuators cannot be rebooted", state=self.state.value, needed=())
        self.io.action("actuators", reboot)
        self.homed = False
        self._event("warning", "reboot", "servos rebooted (torque off): reset, then home")

    def _stop_motion(self, why: str, quiet: bool = False) -> None:
        """End whatever moves (jog, homing, run) and its target; pump off."""
        self.motion = None
        self._set_pump(False)
        if self.run is not None:
            self._end_run("aborted", why)
        if not quiet:
            self._event("warning", "abort", why)

    def _pause(self, why: str) -> None:
        if self.run is not None:
            self.run.status = "paused"
        self._set_pump(False)
        self._event("warning", "pause", f"run paused: {why}")

    def _start_jog(self, payload: dict[str, Any], owner: str | None) -> None:
        ts = self.tip_state
        start = (
            np.asarray(ts.tip_mm, float).copy()
            if ts is not None and ts.valid and np.all(np.isfinite(ts.tip_mm))
            else self.commanded_tip()
        )
        self.motion = Jog(
            ref_mm=start,
            target_mm=np.asarray(payload["target_mm"], float),
            speed_mm_s=float(payload["speed_mm_s"]),
            owner=owner,
        )
        self._reseed()

    def _start_run(self, spec: RunSpec, now: float, owner: str | None) -> None:
        if spec.loop == "closed" and self.camera_absent:
            raise StateConflict(
                'this rig has no camera ([camera] kind = "absent"): a closed-loop run needs tracking; '
                'start it with "loop": "open", or configure a camera',
                state=self.state.value,
                needed=(State.READY.value,),
            )
        if spec.loop == "closed" and (self.tip_state is None or not self.tip_state.valid):
            raise StateConflict(
                "tracking not ready: every marker must be seen once before a closed-loop run",
                state=self.state.value,
                needed=(State.READY.value,),
            )
        start = self.reference_tip()
        self.motion = None  # one motion at a time: a jog in progress ends here, for good
        self.controller = self.pipe.make_controller(spec.loop)
        self._reseed()
        run = RunState(
            run_id=new_run_id(),
            spec=spec,
            started_wall_s=time.time(),
            owner=owner if owner is not None else spec.client_id,
        )
        run.approach_ref_mm = start
        self.run = run
        self.run_started_s = now  # blood measured on frames captured before this is not this run's
        self.runs[run.run_id] = run
        while len(self.runs) > 50:
            self.runs.popitem(last=False)
        self.on_run_start(run)
        self._event(
            "info",
            "run",
            f"run {run.run_id} started: {spec.kind} {spec.name!r}, {spec.trials} trial(s), {spec.loop} loop",
        )

    def _end_run(self, status: str, why: str) -> None:
        run = self.run
        if run is None:
            return
        run.result = run.compute_result()
        run.status = status
        self._event("info" if status == "done" else "warning", "run_end", f"run {run.run_id} {status}: {why}")
        self._set_pump(False)
        self.run = None
        self.on_run_end(run, {"status": status, "reason": why, "result": run.result})

    # ---------------------------------------------------------------- faults
    def _fault(self, kind: str, detail: str, device: str | None = None) -> None:
        """Enter FAULT (once): motion ended, pump off, slide feed-hold; logged and shown."""
        if self.state == State.FAULT:
            return
        self.fault = {
            "kind": kind,
            "detail": detail,
            "t_s": self.clock() - self.t0,
            **({"device": device} if device else {}),
        }
        prev = self.state
        self.sup.transition(R.FAULT)
        self.motion = None
        self._event("error", f"fault.{kind}", f"FAULT ({kind}) in {prev.value}: {detail}")
        self._safe_call("slide", self.rig.slide.feed_hold)
        self._safe_call("pump", self.rig.pump.set, False)
        self.pump_on = False
        if self.run is not None:
            self._end_run("fault", f"{kind}: {detail}")
