"""The supervise stage's checks on the step's state: device health, the camera's and the
markers' freshness, and the dead-man (every motion lives on its owner's heartbeat).

A mixin of ``ControlStep`` (step.py), like requests.py and recovery.py: it reads the readings the
tick took and turns what is wrong into a FAULT, a pause or a stopped motion, never a blocked tick.
"""

from __future__ import annotations

from vertip.server.control.motion import Homing, Jog, Settle
from vertip.server.control.recovery import Recovery
from vertip.server.control.step_state import StepState
from vertip.server.states import Request as R, State


class HealthMixin(StepState):
    """Supervise checks of ``ControlStep``: servo hardware errors, device failures, camera and marker staleness, and the
    dead-man; each becomes a FAULT, a pause or a stopped motion."""

    def _health(self, now: float) -> None:
        issues = list(self.device_issues.values())
        r = self.reading
        if r is not None and any(int(e) != 0 for e in r.hardware_error):
            issue = (
                f"servo hardware error status {list(r.hardware_error)}: reboot the servos "
                "(POST /api/servos/reboot), then reset and home"
            )
            issues.append(issue)
            if self.state != State.FAULT:
                self._fault("servo", issue)
                self._safe_call("actuators", self.rig.actuators.set_torque, False)
        s = self.slide_state
        # GRBL powers up locked in alarm until homed: "home me", not a fault. An alarm once homed
        # (limit switch) or well into homing (homing failed) is one; reset clears it, then re-home.
        if s is not None and s.age_s > self.cfg.slide_status_max_age_s and self.state != State.FAULT:
            self._fault("device", f"slide: no status report for {s.age_s:.2f} s", device="slide")
        homing = self.motion if isinstance(self.motion, Homing) else None
        homing_failed = homing is not None and now - homing.started_s > 0.5
        if (
            s is not None
            and s.status == "alarm"
            and (self.homed or s.homed or homing_failed)
            and self.state != State.FAULT
        ):
            self._fault("slide", f"slide alarm: {s.alarm}")
            self.homed = False
        # until the first frame, the camera's own start-up time (a control process restarted by
        # Reset lands in ENABLED before its camera streams); then the stale bound
        stale_s = self.cfg.camera_stale_s if self._last_seq is not None else self.cfg.camera_first_frame_s
        if not self.camera_absent and now - self._last_frame_at > stale_s:
            issue = f"camera: no new frame for {now - self._last_frame_at:.2f} s"
            issues.append(issue)
            if self.state not in (State.FAULT, State.DISABLED):
                self._fault("camera", issue)
        ts = self.tip_state
        moving = self.state in (State.RUNNING, State.PAUSED, State.HOMING) or self.jog is not None
        stale = self._stale(ts, self.cfg.marker_fault_s) if ts is not None and ts.valid and moving else []
        if stale and isinstance(self.motion, Recovery):
            pass  # the recovery has its own bound (recovery.py)
        elif stale and self._recoverable():
            self._lose_tracking(now, stale, f"marker(s) {stale} unseen for > {self.cfg.marker_fault_s} s")
        elif stale:
            issue = f"tracking: marker(s) {stale} unseen for > {self.cfg.marker_fault_s} s"
            issues.append(issue)
            self._fault("tracking", issue)
        self.health_issue = issues[0] if issues else None

    def _owner_silent_s(self, owner: str | None) -> float:
        if self.lease is None:  # no operator concept (bench, direct use of the step)
            return 0.0
        return float(self.lease.silent_s(owner)) if owner is not None else float("inf")

    def _deadman(self) -> None:
        """Every motion lives on its owner's heartbeat: silence pauses a run, stops a jog/homing."""
        bound = self.cfg.deadman_s
        if self.lease is None or bound is None:
            return
        if self.run is not None and self.state == State.RUNNING:
            silent = self._owner_silent_s(self.run.owner)
            if silent > bound:
                self._pause(f"operator silent for {silent:.1f} s (> {bound} s): heartbeat lost")
                self.sup.transition(R.PAUSE)
                self._settle_at(self.stop_point())
                return
        m = self.motion
        if isinstance(m, Settle):
            return  # a stop: it needs no heartbeat
        if m is not None and self._owner_silent_s(m.owner) > bound:
            why = f"operator silent (> {bound} s): {m.kind} stopped"
            if isinstance(m, Homing) and self.state == State.HOMING:
                self._safe_call("slide", self.rig.slide.feed_hold)
                self.sup.transition(R.ABORT)
            self.motion = None
            if isinstance(m, Jog):
                self._settle_at(self.stop_point())
            else:
                self._hold_here()
            self._event("warning", "deadman", why)
