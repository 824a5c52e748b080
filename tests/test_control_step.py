"""The control core's rules, on the product's step, the real simulator and a manual clock."""

import threading

import numpy as np
import pytest
from control_harness import StepRig

from vertip.core.types import Command
from vertip.server.control.supervisor import Superseded
from vertip.server.errors import StateConflict
from vertip.server.states import TRANSITIONS, Request as R, State


def test_abort_that_arrived_after_a_run_is_never_lost_whatever_order_they_reach_the_loop(tmp_path):
    """100 interleavings of run (arrival a) and abort (arrival a+1): the run never keeps running."""
    s = StepRig(tmp_path)
    s.to_ready()
    rng = np.random.default_rng(0)
    lost = 0
    for trial in range(100):
        a = 1000 + 10 * trial
        gap_ticks = int(rng.integers(0, 3))  # 0: same tick; 1-2: abort one or two ticks before/after
        abort_first = bool(rng.integers(0, 2))
        spec = s.run_spec(duration_s=3.0)
        if abort_first:  # the run's handler was slower: its submit reaches the loop after the abort
            fa = s.loop.submit(R.ABORT, {"reason": "race"}, arrival=a + 1)
            s.tick(gap_ticks)
            fr = s.loop.submit(R.RUN, spec, arrival=a)
        else:
            fr = s.loop.submit(R.RUN, spec, arrival=a)
            s.tick(gap_ticks)
            fa = s.loop.submit(R.ABORT, {"reason": "race"}, arrival=a + 1)
        s.tick(1)
        assert fa.done() and fa.exception() is None
        if abort_first and gap_ticks > 0:  # applied after the abort: refused, never started
            assert isinstance(fr.exception(), Superseded)
        if gap_ticks == 0:  # same tick: applied in arrival order, run started then aborted
            assert fr.exception() is None
        s.tick(2)
        lost += s.loop.state == State.RUNNING or s.loop.run is not None
    assert lost == 0
    assert s.state == "READY"


def test_a_jog_ends_for_good_when_a_run_starts(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    start = s.loop.reference_tip()
    s.request(R.JOG, {"target_mm": start + np.array([0.0, -15.0, 0.0]), "speed_mm_s": 1.0}).result(0)
    s.tick(20)
    assert s.loop.jog is not None
    s.request(R.RUN, s.run_spec(duration_s=4.0)).result(0)
    assert s.loop.jog is None and s.loop.motion is None
    s.until(lambda: s.loop.state == State.READY)
    s.until(lambda: s.loop.motion is None)  # the run's own settle onto its last point (1 s)
    q_end = s.cables_sent().copy()
    s.tick(10)
    tip_settled = s.rig.ground_truth()["tip_mm"]
    s.tick(60)  # 3 s more: nothing may move on its own (the old jog resumed here at 120 mm/s)
    assert s.loop.motion is None
    assert np.max(np.abs(s.cables_sent() - q_end)) < 1e-9
    assert np.linalg.norm(s.rig.ground_truth()["tip_mm"] - tip_settled) < 0.3


@pytest.mark.parametrize("how", ["completed", "aborted", "paused"])
def test_the_tip_comes_to_rest_where_a_fast_run_ends_or_is_stopped_not_where_its_last_command_led(tmp_path, how):
    """A 6 s oval (37 mm/s, the paper's fastest star speed) on the lagging `paper` body: the run's
    commands lead the reference by the lag (0.11 s) and a tick. Held as they were, the tip coasted
    on 6.2 mm after the end and 6.6 mm after an abort or pause; now the loop settles on the
    reference it had reached, needs no heartbeat for it, and then holds still."""
    s = StepRig(tmp_path, scenario="paper")
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=6.0)).result(0)
    if how == "completed":
        s.until(lambda: s.loop.state == State.READY)
        point = np.asarray(s.records[-1].desired_tip_mm, float)
    else:
        s.until(lambda: s.loop.run is not None and s.loop.run.progress > 0.5)
        point = np.asarray(s.rig.ground_truth()["tip_mm"], float).copy()
        s.request(R.ABORT if how == "aborted" else R.PAUSE, {"reason": "test"} if how == "aborted" else None).result(0)
        assert s.state == ("READY" if how == "aborted" else "PAUSED")
    s.tick(40, beat=False)  # the operator has gone silent too: a stop needs no heartbeat
    assert s.loop.motion is None
    rest = np.asarray(s.rig.ground_truth()["tip_mm"], float)
    assert np.linalg.norm(rest - point) < 2.0, (rest, point)  # measured 1.15 / 0.20 / 0.20 mm
    q = s.cables_sent().copy()
    s.tick(20, beat=False)
    assert np.max(np.abs(s.cables_sent() - q)) < 1e-9  # then held still


def test_dead_man_pauses_a_run_and_stops_a_jog_whoever_started_them(tmp_path):
    s = StepRig(tmp_path, deadman_s=1.0)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=10.0)).result(0)  # started over REST (origin "api")
    s.tick(10)
    assert s.loop.state == State.RUNNING
    silent_ticks = 0
    while s.loop.state == State.RUNNING:
        s.tick(beat=False)
        silent_ticks += 1
        assert silent_ticks <= 30  # 1.5 s at 20 Hz
    assert s.loop.state == State.PAUSED and s.loop.pump_on is False
    s.request(R.ABORT).result(0)
    target = s.loop.reference_tip() + np.array([10.0, 0.0, 0.0])
    s.request(R.JOG, {"target_mm": target, "speed_mm_s": 1.0}).result(0)
    s.tick(5)
    assert s.loop.jog is not None
    for _ in range(30):
        s.tick(beat=False)
    assert s.loop.jog is None and any(e.kind == "deadman" for r in s.records[-30:] for e in r.events)
    s.until(lambda: s.loop.motion is None, beat=False)  # the stop's settle (1 s, no heartbeat needed)
    q = s.cables_sent().copy()
    s.tick(20)  # heartbeats back: the jog does not come back
    assert s.loop.jog is None and np.max(np.abs(s.cables_sent() - q)) < 1e-9


def test_a_motion_of_an_operator_who_lost_the_lease_stops(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=10.0)).result(0)
    s.lease.holder_id = "someone-else"  # the lease moved on: the run's owner is no longer heard
    s.tick(25)
    assert s.loop.state == State.PAUSED


def test_reset_after_a_fault_lands_in_enabled_and_ready_needs_a_home(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.rig.faults.stop_camera()
    s.until(lambda: s.loop.state == State.FAULT)
    assert s.loop.fault["kind"] == "camera"
    s.rig.faults.clear()
    s.tick(3)
    s.request(R.RESET).result(0)
    assert s.state == "ENABLED" and s.loop.homed is False
    with pytest.raises(StateConflict):
        s.request(R.RUN, s.run_spec()).result(0)
    s.to_ready()
    assert s.state == "READY"


def test_every_state_change_the_loop_made_is_in_the_table(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    s.until(lambda: s.loop.state == State.READY)
    s.rig.faults.stop_camera()
    s.until(lambda: s.loop.state == State.FAULT)
    s.rig.faults.clear()
    s.tick(2)
    s.request(R.RESET).result(0)
    seen = s.loop.sup.transitions
    assert len(seen) >= 7
    for prev, req, nxt in seen:
        assert TRANSITIONS[(prev, req)] == nxt


class _Failing:
    """Wrap a device method so it raises (or blocks) on demand."""

    def __init__(self, fn):
        self.fn, self.fail, self.block = fn, False, None

    def __call__(self, *a):
        if self.block is not None:
            self.block.wait(5.0)
        if self.fail:
            raise OSError("injected")
        return self.fn(*a)


@pytest.mark.parametrize("device,method", [("actuators", "read"), ("slide", "state"), ("camera", "latest")])
def test_one_failing_device_is_named_and_the_others_are_still_read(tmp_path, device, method):
    s = StepRig(tmp_path)
    s.to_ready()
    dev = getattr(s.rig, device)
    wrapped = _Failing(getattr(dev, method))
    setattr(dev, method, wrapped)
    reads = {"actuators": s.loop.reading, "slide": s.loop.slide_state}
    wrapped.fail = True
    rec = s.tick()
    assert s.loop.state == State.FAULT
    assert s.loop.fault["kind"] == "device" and s.loop.fault["device"] == device
    assert any(d.startswith(device) for d in rec.device_errors)
    s.tick(2)
    for other, before in reads.items():  # the others still read: fresh readings each tick
        if other != device:
            now = s.loop.reading if other == "actuators" else s.loop.slide_state
            assert now is not before and now.t_s > before.t_s
    if device != "camera":
        assert s.loop._last_frame_at == s.clock.t or s.rig.camera.latest() is not None


@pytest.mark.parametrize("method", ["state", "move_to"])
def test_a_device_alarm_is_that_devices_alarm_whichever_call_meets_it_first(tmp_path, method):
    """GRBL's ALARM:1 reaches the driver on its reader thread: the next status read or the next move
    raises it. Either way the FAULT is the slide's alarm (reset, then home), not "move failed: not
    homed" (CI saw that when the move came first)."""
    from vertip.core.errors import DeviceAlarm

    s = StepRig(tmp_path)
    s.to_ready()

    def alarm(*_a):
        raise DeviceAlarm("GRBL ALARM:1: Hard limit triggered")

    setattr(s.rig.slide, method, alarm)
    s.loop.slide_target = float(s.loop.slide_state.position_mm) - 1.0  # the next write moves the slide
    s.tick()
    assert s.loop.state == State.FAULT
    assert s.loop.fault["kind"] == "slide" and "ALARM:1" in s.loop.fault["detail"], s.loop.fault


def test_a_silent_slide_on_hardware_faults_within_two_ticks_without_stalling_the_tick(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.rig.mode = "hardware"  # budgeted device calls, as on the real rig
    from vertip.server.control.devices import DeviceIO

    s.loop.io = DeviceIO(s.rig, budget_s=0.01, late_ticks_fault=2)
    wrapped = _Failing(s.rig.slide.state)
    s.rig.slide.state = wrapped
    wrapped.block = threading.Event()
    import time

    t0 = time.perf_counter()
    s.tick()
    assert s.loop.state == State.READY  # one late answer: not yet a fault, the tick went on
    s.tick()
    wall = time.perf_counter() - t0
    wrapped.block.set()
    assert s.loop.state == State.FAULT and s.loop.fault["device"] == "slide"
    assert wall < 0.2  # two ticks, each waiting at most the 10 ms budget (a GRBL timeout is 1.5 s)
    s.loop.io.close()


def test_the_limits_guard_clamps_every_command_before_the_actuators(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    g = s.cfg.geometry
    sent = []
    orig = s.rig.actuators.write_displacements
    s.rig.actuators.write_displacements = lambda q: (sent.append(np.array(q)), orig(q))[1]

    class Wild:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, k):
            return getattr(self.inner, k)

        def update(self, *a, **k):
            out = self.inner.update(*a, **k)
            q = np.full(g.n_cables, 5 * g.cable_travel_mm)
            psi = np.asarray(out.command.psi_rad, float) * 0 + 3.0
            cmd = Command(psi_rad=psi, cables_mm=q, slide_mm=g.slide_max_mm + 50, pump_on=False)
            return type(out)(**{**out.__dict__, "command": cmd})

    s.loop.pipe.make_controller = (lambda mk: lambda mode: Wild(mk(mode)))(s.loop.pipe.make_controller)
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    s.tick(10)
    assert sent and max(float(np.max(np.abs(q))) for q in sent) <= g.cable_travel_mm + 1e-9
    assert "cable_travel" in s.loop.last_cmd.clamped
    assert s.loop.slide_target <= g.slide_max_mm + 1e-9
    # the configuration the step keeps (its model tip, the jog reference) is clamped too
    assert "theta_max" in s.loop.last_cmd.clamped
    assert float(np.max(np.asarray(s.loop.last_cmd.psi_rad)[0::2])) <= g.theta_max_rad + 1e-12


def test_a_servo_in_hardware_error_is_rebooted_then_reset_and_homed(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=5.0)).result(0)
    s.tick(10)
    s.rig.faults.overload(3)
    s.tick()
    assert s.state == "FAULT" and s.loop.fault["kind"] == "servo" and s.loop.run is None
    s.tick(2)
    with pytest.raises(StateConflict, match="reboot"):  # the latch stays until a reboot
        s.request(R.RESET).result(0)
    s.request(R.REBOOT).result(0)
    assert s.rig.actuators.reboots and s.state == "FAULT"
    s.tick(2)
    s.request(R.RESET).result(0)
    s.tick()
    assert s.state == "ENABLED" and s.loop.reading.torque_on
    s.to_ready()
    assert s.state == "READY"


def test_on_the_simulator_each_tick_carries_the_true_tip_error_and_theta_beside_the_cameras(tmp_path):
    from vertip.server.control.records import from_row, to_row, to_telemetry

    s = StepRig(tmp_path, scenario="paper")
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=3.0)).result(0)
    s.until(lambda: s.loop.run is not None and s.loop.run.phase == "track")
    s.tick(10)
    rec = s.records[-1]
    extra = dict(rec.extra)
    gt = s.rig.ground_truth()  # the tick's own truth: the manual clock has not moved since
    want = float(np.linalg.norm(np.asarray(rec.desired_tip_mm) - gt["tip_mm"]))
    assert extra["truth_error_mm"] == pytest.approx(want, abs=1e-9)
    assert extra["truth_theta_deg"] == pytest.approx(gt["tip_angle_deg"], abs=1e-9)
    assert extra["truth_error_mm"] != pytest.approx(rec.error_mm, abs=1e-6)  # not the camera's figure
    msg = to_telemetry(rec)
    assert msg["truth"] == {"error_mm": extra["truth_error_mm"], "theta_deg": extra["truth_theta_deg"]}
    assert dict(from_row(to_row(rec), 2, 6).extra)["truth_error_mm"] == extra["truth_error_mm"]  # recorded too


def test_without_a_simulator_there_is_no_truth_in_the_tick(tmp_path):
    from vertip.server.control.records import to_telemetry

    s = StepRig(tmp_path)
    s.rig.mode = "hardware"  # what a real rig says: no ground truth to show
    s.to_ready()
    rec = s.tick()
    assert not any(k.startswith("truth_") for k, _ in rec.extra) and to_telemetry(rec)["truth"] is None


def test_a_camera_just_opened_gets_its_start_up_time_then_the_stale_bound(tmp_path):
    """A control process restarted by Reset lands in ENABLED before its camera streams: the first
    frame may take camera_first_frame_s (3 s); once frames flow, 0.5 s without one is a FAULT."""
    s = StepRig(tmp_path)
    latest = s.rig.camera.latest
    s.rig.camera.latest = lambda *a, **k: None  # opened, not streaming yet
    s.request(R.ENABLE).result(0)
    s.tick(int(2.5 / s.cfg.period_s))  # 2.5 s without a first frame: still starting
    assert s.state == "ENABLED", s.loop.fault
    s.tick(int(1.0 / s.cfg.period_s))
    assert s.state == "FAULT" and s.loop.fault["kind"] == "camera"
    s.rig.camera.latest = latest
    s.tick(3)
    s.request(R.RESET).result(0)
    s.tick(5)
    assert s.state == "ENABLED"
    s.rig.faults.stop_camera()  # frames flowed: now the short bound
    s.tick(int(0.75 / s.cfg.period_s))
    assert s.state == "FAULT" and s.loop.fault["kind"] == "camera"


def test_the_tick_reports_where_its_time_goes(tmp_path):
    """Per-stage timing of the console's own step (read, estimate, supervise, act): the stages add
    up to the tick's compute time and the loop's stats give each one's p50/p99."""
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    rec = s.tick(5)
    assert len(s.loop.stage_ms) == 4 and all(v >= 0 for v in s.loop.stage_ms)
    assert abs(sum(s.loop.stage_ms) - rec.compute_ms) < 1e-6
    stages = s.loop.loop_stats()["compute_stages_ms"]
    assert list(stages) == ["read", "estimate", "supervise", "act"]
    assert all(0 <= v["p50"] <= v["p99"] for v in stages.values())
    assert stages["act"]["p99"] > 0  # the control law ran
