"""Tracking loss in a closed-loop run (server/control/recovery.py), on the product's step, the real
simulator and a manual clock: pause, back off toward the last pose where the markers were seen,
hold there PAUSED until the operator resumes; FAULT only when backing off does not bring them back."""

from dataclasses import replace

import numpy as np
from control_harness import StepRig

from vertip.server.states import Request, State

NOZZLE = ("seg2_tip", "tip_marker_1", "tip_marker_2")


def _hide_nozzle(rig: StepRig, where) -> list:
    """The tracker stops seeing the nozzle's markers while ``where(true tip)`` holds (a pose that
    hides them from the camera, like the distal segment turned away)."""
    track = rig.loop.pipe.tracker.track
    hidden = []

    def occluded_track(frame):
        m = track(frame)
        if where(rig.rig.ground_truth()["tip_mm"]):
            hidden.append(rig.clock.t)
            return replace(m, points_mm={k: v for k, v in m.points_mm.items() if k not in NOZZLE})
        return m

    rig.loop.pipe.tracker.track = occluded_track
    return hidden


def _kinds(rig: StepRig) -> list[str]:
    return [e.kind for r in rig.records for e in r.events]


def test_pose_dependent_marker_loss_backs_off_until_seen_then_holds_paused(tmp_path):
    s = StepRig(tmp_path, lease=False)
    s.to_ready()
    zone = [True]
    hidden = _hide_nozzle(s, lambda tip: zone[0] and tip[1] > 15.0)
    s.request(Request.RUN, s.run_spec("oval", duration_s=8.0)).result(0)
    s.until(lambda: s.loop.state != State.RUNNING, max_ticks=400)
    assert hidden, "the run never entered the zone that hides the markers"
    assert s.loop.state == State.PAUSED and s.loop.fault is None
    lost_at = s.clock.t
    n0 = len(s.records)
    s.until(lambda: s.loop.motion is None, max_ticks=60)  # the recovery ends by itself
    took = s.clock.t - lost_at
    assert s.loop.state == State.PAUSED and "tracking" in _kinds(s)[-3:], _kinds(s)[-5:]
    assert took < 2.0
    assert s.rig.ground_truth()["tip_mm"][1] < 15.0  # out of the zone: the markers are seen again
    ages = s.loop.tip_state.marker_age_s
    assert all(ages[m] < 0.2 for m in NOZZLE)
    # the back-off is bounded: cable steps at most the homing speed per tick (+ one servo count)
    q = np.array([r.cables_mm for r in s.records[n0 - 1 :]])
    assert np.max(np.abs(np.diff(q, axis=0))) <= s.cfg.home_cable_speed_mm_s * s.cfg.period_s + 0.02
    # and it is a hold: nothing resumes on its own
    q_hold = s.cables_sent().copy()
    s.tick(20)
    assert s.loop.state == State.PAUSED and np.allclose(s.cables_sent(), q_hold)
    # the operator resumes once the cause is gone: the run continues from the measured state
    zone[0] = False
    s.request(Request.RESUME).result(0)
    assert s.loop.state == State.RUNNING
    # re-seeded: one control step, no jump
    assert np.max(np.abs(s.cables_sent() - q_hold)) < 1.0, s.cables_sent() - q_hold
    s.tick(5)
    assert s.loop.state == State.RUNNING and s.loop.fault is None


def test_markers_that_stay_hidden_fault_after_the_bounded_recovery(tmp_path):
    s = StepRig(tmp_path, lease=False)
    s.to_ready()
    hide = [False]
    _hide_nozzle(s, lambda tip: hide[0])
    s.request(Request.RUN, s.run_spec("oval", duration_s=8.0)).result(0)
    s.until(lambda: s.loop.run is not None and s.loop.run.phase == "track", max_ticks=400)
    s.tick(20)
    hide[0] = True
    t_hide = s.clock.t
    s.until(lambda: s.loop.state == State.PAUSED, max_ticks=60)
    q_lost = s.cables_sent().copy()
    target = s.loop.motion.target
    assert target is not None and np.max(np.abs(np.asarray(target.cables_mm) - q_lost)) > 0.1
    s.until(lambda: s.loop.state == State.FAULT, max_ticks=100)
    assert s.loop.fault["kind"] == "tracking" and "did not bring them back" in s.loop.fault["detail"]
    assert s.clock.t - t_hide < 1.3 + 2.5 + 0.2  # loss bound + recovery bound
    # it did back off toward the last seen pose (closer to it than where it lost them)
    sent = s.cables_sent()
    assert np.linalg.norm(sent - np.asarray(target.cables_mm)) < np.linalg.norm(q_lost - np.asarray(target.cables_mm))
    assert s.loop.run is None and next(reversed(s.loop.runs.values())).status == "fault"


def test_abort_ends_a_recovery(tmp_path):
    s = StepRig(tmp_path, lease=False)
    s.to_ready()
    hide = [False]
    _hide_nozzle(s, lambda tip: hide[0])
    s.request(Request.RUN, s.run_spec("oval", duration_s=8.0)).result(0)
    s.until(lambda: s.loop.run is not None and s.loop.run.phase == "track", max_ticks=400)
    hide[0] = True
    s.until(lambda: s.loop.state == State.PAUSED, max_ticks=60)
    assert s.loop.motion is not None and s.loop.motion.kind == "tracking recovery"
    s.request(Request.ABORT).result(0)
    assert s.loop.state == State.READY and s.loop.motion is None
