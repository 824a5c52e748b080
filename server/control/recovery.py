"""Tracking loss in a closed-loop run: a defined, bounded recovery instead of a freeze.

Some poses hide markers from the camera (the distal segment in front of the proximal marker, the
nozzle turned away). Freezing there keeps them hidden, so a run that lost its markers used to end
in FAULT on the spot. Now:

1. loss (the law's needed markers unseen > ``marker_fault_s``, or the law's own "pause"): the run
   is PAUSED through the state table (pump off) and a ``Recovery`` motion starts;
2. the recovery moves the actuators back, at the homing cable speed and a bounded slide speed,
   to the command sent ``lag_margin_s`` before the markers were last seen (a short history of
   commands is kept), i.e. toward the last pose where the camera saw them;
3. markers fresh again: the recovery ends and the robot holds there, still PAUSED: nothing resumes
   on its own; the operator's resume re-seeds the setpoints from the measured state;
4. not regained within ``timeout_s`` of the loss: FAULT (tracking), as before.

The recovery is a motion like a jog: it lives on the run owner's heartbeat (dead-man), and an
abort, a resume or a fault ends it. Open-loop runs and jogs keep the old rule (FAULT).
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from vertip.core.kinematics import config_from_cables
from vertip.core.types import Command
from vertip.server.control.step_state import StepState
from vertip.server.runs import RunState
from vertip.server.states import Request, State

FRESH_S = 0.2  # a marker seen within this is "seen again"


@dataclass
class Recovery:
    """A tracking-loss recovery started at ``started_s`` (s, loop clock), moving toward ``target`` (the
    command sent ``lag_margin_s`` before the lost ``markers`` were last seen; None: hold)."""

    started_s: float
    target: Command | None  # the command toward the last pose where the markers were seen (None: hold)
    markers: tuple[str, ...]  # what was lost
    owner: str | None = None
    timeout_s: float = 2.5
    slide_speed_mm_s: float = 5.0
    kind: str = "tracking recovery"
    arrived: bool = False


class RecoveryMixin(StepState):
    """ControlStep's part: remember recent commands, start, advance and end a recovery."""

    lag_margin_s = 0.3  # body lag + camera latency: the pose the camera saw is older than its command

    def _remember(self, now: float) -> None:
        """Called after every tick's write in a closed-loop run: keep ~3 s of (t, command) and the
        last time all needed markers were fresh."""
        run_id = self.run.run_id if self.run is not None else None
        if getattr(self, "_history_run", None) != run_id:  # a new run: forget the last one's poses
            self._history_run = run_id
            self._cmd_history: collections.deque = collections.deque(maxlen=int(3.0 / self.cfg.period_s) + 1)
            self._seen_all_t: float | None = None
        if self.last_cmd is not None:
            self._cmd_history.append((now, self.last_cmd))
        if self.tip_state is not None and not self._stale(self.tip_state, FRESH_S):
            self._seen_all_t = now

    def _stale(self, ts, bound_s: float) -> list[str]:
        needed = getattr(self.controller, "needed_markers", None)
        names = needed(ts) if needed is not None else tuple(ts.marker_age_s)
        return [k for k in names if ts.marker_age_s.get(k, math.inf) > bound_s]

    def _recoverable(self) -> bool:
        return self.state == State.RUNNING and self.run is not None and self.run.spec.loop == "closed"

    def _lose_tracking(self, now: float, stale: list[str], why: str) -> None:
        """Pause the closed-loop run and start backing off toward the last pose where ``stale`` was seen."""
        target = None
        hist = getattr(self, "_cmd_history", ())
        seen = getattr(self, "_seen_all_t", None)
        if seen is not None:
            for t, cmd in reversed(hist):
                if t <= seen - self.lag_margin_s:
                    target = cmd
                    break
            if target is None and hist:
                target = hist[0][1]
        self._pause(f"{why}: backing off toward the last pose where they were seen")
        self.sup.transition(Request.PAUSE)
        self.motion = Recovery(started_s=now, target=target, markers=tuple(stale), owner=cast(RunState, self.run).owner)

    def _recovery_step(self, now: float, dt: float) -> None:
        rec = cast(Recovery, self.motion)  # the caller checked
        ts = self.tip_state
        if ts is not None and ts.valid and not self._stale(ts, FRESH_S):
            self.motion = None
            self._event(
                "info",
                "tracking",
                f"markers {list(rec.markers)} seen again after "
                f"{now - rec.started_s:.2f} s of recovery: holding, resume to continue",
            )
            return
        if now - rec.started_s > rec.timeout_s:
            self._fault(
                "tracking",
                f"tracking: marker(s) {list(rec.markers)} unseen; backing off toward the "
                f"last pose where they were seen did not bring them back within {rec.timeout_s} s",
            )
            return
        if rec.target is None or self.last_cmd is None or rec.arrived:
            if self.last_cmd is not None:
                self._write(self.last_cmd)  # hold
            return
        q = np.asarray(self.last_cmd.cables_mm, float)
        goal = np.asarray(rec.target.cables_mm, float)
        step = self.cfg.home_cable_speed_mm_s * dt
        q = q + np.clip(goal - q, -step, step)
        h0 = float(self.last_cmd.slide_mm)
        h = h0 + float(np.clip(float(rec.target.slide_mm) - h0, -rec.slide_speed_mm_s * dt, rec.slide_speed_mm_s * dt))
        rec.arrived = bool(np.max(np.abs(goal - q)) < 1e-9 and abs(h - float(rec.target.slide_mm)) < 1e-9)
        cmd = self._guarded(Command(psi_rad=config_from_cables(self.geometry, q), cables_mm=q, slide_mm=h))
        if cmd is not None:
            self._write(cmd)
