"""A live suction run's reference (issue 14): the strategy's newest target, at a bounded speed.

The run approaches its start point and settles there like any run (motion.advance_run); then,
each tick, the reference moves toward the newest fresh ``TargetInput`` at no more than the run's
speed (the strategy's targets jump from pool to pool; the reference never does), with the pump
as the target says. Without a fresh target (none yet, stale, another run's) the reference holds
where it is and the pump is off. The run lasts ``duration_s`` (its t_max) unless the strategy
measures the field clear first (the step ends it). Pure bookkeeping on the loop's clock.
"""

from __future__ import annotations

import numpy as np

from vertip.server.control.inputs import TargetInput
from vertip.server.control.motion import RunTick, advance_run
from vertip.server.runs import RunState


def advance_live(
    run: RunState,
    target: TargetInput | None,
    dt_s: float,
    *,
    approach_speed_mm_s: float,
    settle_s: float,
    speed_mm_s: float,
) -> RunTick:
    """Where the live run's reference is this tick (RCM mm, mm/s) and whether the pump runs."""
    if run.phase != "track":
        return advance_run(run, dt_s, approach_speed_mm_s=approach_speed_mm_s, settle_s=settle_s)
    t = run.t_run_s
    ref = run.live_ref_mm if run.live_ref_mm is not None else run.spec.sample(0.0)[0]
    vel = np.zeros(3)
    if target is not None:
        d = np.asarray(target.target_mm, float) - ref
        n, step = float(np.linalg.norm(d)), speed_mm_s * dt_s
        if n <= step:
            ref = np.asarray(target.target_mm, float).copy()
        else:
            ref, vel = ref + d * (step / n), d / n * speed_mm_s
    run.live_ref_mm = ref
    run.t_run_s = t + dt_s
    return RunTick(ref.copy(), vel, bool(target is not None and target.pump_on), "track", True, t, run.trial)


def live_events(run: RunState, target: TargetInput | None, tracking: bool) -> list[tuple[str, str, str]]:
    """The (level, kind, message) events this tick records for the live run: the strategy's
    decisions not recorded yet, and the reference held for want of a fresh target (and resumed)."""
    out: list[tuple[str, str, str]] = []
    if target is not None:
        for n, kind, message in target.events:
            if n > run.live_event_n:
                out.append(("info", f"live.{kind}", message))
                run.live_event_n = n
    held = tracking and target is None
    if held and not run.live_held:
        out.append(("warning", "live.hold", "no fresh target from the live strategy: holding still, pump off"))
    elif run.live_held and not held and tracking:
        out.append(("info", "live.hold", "live targets again: following"))
    run.live_held = held
    return out
