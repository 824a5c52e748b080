"""The motions the loop can run, one at a time: a jog, homing, a run (approach, settle, track).

Pure bookkeeping on the loop's clock: each ``advance`` says where the reference is this tick; the
step decides what to command. Each motion remembers its owner (the lease holder who started it):
the dead-man watches that operator's heartbeat.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vertip.server.runs import RunState


@dataclass
class Jog:
    """A jog: the reference moves at ``speed_mm_s`` from ``ref_mm`` to ``target_mm`` (mm, RCM)."""

    ref_mm: np.ndarray  # where the reference is now (moves at speed toward the target)
    target_mm: np.ndarray
    speed_mm_s: float
    owner: str | None = None
    kind: str = "jog"

    def advance(self, dt_s: float) -> tuple[np.ndarray, np.ndarray, bool]:
        """Move the reference one tick; (ref, velocity, reached)."""
        d = self.target_mm - self.ref_mm
        n = float(np.linalg.norm(d))
        step = self.speed_mm_s * dt_s
        if n <= step:
            self.ref_mm = self.target_mm.copy()
            return self.ref_mm, np.zeros(3), True
        self.ref_mm = self.ref_mm + d * (step / n)
        return self.ref_mm, d / n * self.speed_mm_s, False


@dataclass
class Settle:
    """Come to rest at ``point_mm`` (RCM, mm): the closed loop on a still reference for ``ticks_left``
    ticks. A run's last command, and any command during one, leads the reference by the body lag
    and a tick (the lag-inverting feed-forward); held as it is, the tip coasts on to it after a run
    ends, an abort or a pause (6.2-6.6 mm after a 6 s oval, 1.2 mm after a 20 s one). A stop, not a
    motion: it needs no heartbeat and ends by itself."""

    point_mm: np.ndarray
    ticks_left: int
    owner: str | None = None
    kind: str = "settle"


SETTLE_S = 1.0  # the deadbeat feed-forward is at rest after a few ticks; the rest is margin


@dataclass
class Homing:
    """A homing cycle started at ``started_s`` (loop clock, s); ``owner`` keeps it alive (dead-man)."""

    started_s: float
    owner: str | None = None
    kind: str = "home"


@dataclass(frozen=True)
class RunTick:
    """What the run asks of this tick."""

    ref_mm: np.ndarray
    vel_mm_s: np.ndarray | None
    pump_on: bool
    phase: str  # approach | settle | track
    sample: bool  # a tracking sample of the run's table
    run_t_s: float
    trial: int


def advance_run(run: RunState, dt_s: float, *, approach_speed_mm_s: float, settle_s: float) -> RunTick:
    """Where the run's reference is this tick, then move its clock on (phases, not trials:
    the end of a trial is ``trial_over``)."""
    spec = run.spec
    if run.phase == "approach":
        target, _ = spec.sample(0.0)
        d = target - run.approach_ref_mm
        n = float(np.linalg.norm(d))
        step = approach_speed_mm_s * dt_s
        if n <= step:
            run.approach_ref_mm = target
            run.phase, run.settle_left_s = "settle", float(settle_s)
        else:
            run.approach_ref_mm = run.approach_ref_mm + d * (step / n)
        return RunTick(run.approach_ref_mm.copy(), None, False, "approach", False, 0.0, run.trial)
    if run.phase == "settle":  # hold the first point so the closed loop starts the trial converged
        ref, _ = spec.sample(0.0)
        run.settle_left_s -= dt_s
        if run.settle_left_s <= 1e-9:
            run.phase, run.t_run_s = "track", 0.0
        return RunTick(ref, np.zeros(3), False, "settle", False, 0.0, run.trial)
    t = run.t_run_s
    ref, vel = spec.sample(t)
    run.t_run_s = t + dt_s
    return RunTick(ref, vel, spec.pump_at(t), "track", True, t, run.trial)


def trial_over(run: RunState) -> bool:
    """Whether the run's current trial has tracked its whole duration."""
    return run.phase == "track" and run.t_run_s > run.spec.duration_s + 1e-9


def next_trial(run: RunState, ref_mm: np.ndarray) -> None:
    """Start the next trial: approach from ``ref_mm`` (mm, RCM)."""
    run.trial += 1
    run.phase = "approach"
    run.approach_ref_mm = np.asarray(ref_mm, float)
