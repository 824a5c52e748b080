"""Sim camera with its own grabber thread (make_sim_rig(threaded_camera=True)): same frames and
faults as the lazy default, never renders on the caller's thread, stopped and joined by close()."""

import threading
import time

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import DeviceError
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config
from vertip.core.tracking import MarkerTracker
from vertip.drivers.sim import make_sim_rig


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _rig(threaded, **kw):
    clock = Clock()
    rig = make_sim_rig(G, seed=2, clock=clock, with_endoscope=False, threaded_camera=threaded, **kw)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 1.0
    rig.actuators.read()
    return rig, clock


def _pose(rig, clock, p, t):
    r = ik_vertical(G, p, project=True)
    rig.actuators.write_displacements(cables_from_config(G, r.psi_rad))
    rig.slide.move_to(float(r.h_mm), 50.0)
    clock.t = t
    rig.actuators.read()  # same world history in both modes: advance here, not only in the grabber


def _frame(rig, seq, timeout_s=10.0):
    """Wait (bounded) until the grabber has published frame seq or newer."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        f = rig.camera.latest()
        if f is not None and f.seq >= seq:
            return f
        time.sleep(0.002)
    raise AssertionError(f"no frame {seq} from the grabber within {timeout_s} s")


def _expected_seq(rig, clock):
    return int(np.floor((clock.t - rig.camera.latency_s - rig.world.t0) * rig.world.fps + 1e-9))


@pytest.fixture
def pair():
    made = [_rig(False), _rig(True)]
    yield made
    for rig, _ in made:
        rig.camera.close()


def test_threaded_frames_equal_lazy_frames(pair):
    (lazy, cl), (thr, ct) = pair
    for k, p in enumerate(([20.0, -10.0, 165.0], [-15.0, 25.0, 170.0])):
        for rig, clock in pair:
            _pose(rig, clock, p, 3.0 + 2.0 * k)
        fl = lazy.camera.latest()
        ft = _frame(thr, fl.seq)
        assert ft.seq == fl.seq == _expected_seq(thr, ct) and ft.t_s == fl.t_s
        assert np.array_equal(ft.color_rgb, fl.color_rgb) and np.array_equal(ft.depth_mm, fl.depth_mm)


def test_threaded_latest_never_renders_on_the_caller_thread():
    rig, clock = _rig(True)
    try:
        threads = []
        render = rig.camera.renderer.render

        def spy(*a, **kw):
            threads.append(threading.current_thread())
            return render(*a, **kw)

        rig.camera.renderer.render = spy
        for k in range(3):
            clock.t = 2.0 + 0.5 * k
            f = _frame(rig, _expected_seq(rig, clock))
            assert f.color_rgb.shape == (480, 640, 3)
            for _ in range(5):
                assert rig.camera.latest() is not None
        assert threads and threading.current_thread() not in threads
        assert rig.camera.frames_rendered >= 3 and len(rig.camera.render_cpu_s) == rig.camera.frames_rendered
    finally:
        rig.camera.close()


def test_close_stops_and_joins_the_grabber():
    rig, clock = _rig(True)
    thread = rig.camera._thread
    assert thread is not None and thread.is_alive()
    rig.camera.close()
    assert not thread.is_alive()
    assert rig.camera.latest() is None
    rig.camera.close()  # idempotent
    rig.camera.open()  # reopening starts a fresh grabber
    try:
        clock.t = 2.0
        assert _frame(rig, _expected_seq(rig, clock)).seq == _expected_seq(rig, clock)
    finally:
        rig.camera.close()
    lazy, _ = _rig(False)
    assert lazy.camera._thread is None  # off by default: no thread at all


def test_threaded_faults_stop_occlusion_nan():
    rig, clock = _rig(True)
    try:
        _pose(rig, clock, [25.0, 5.0, 168.0], 3.0)
        tracker = MarkerTracker(rig.camera_to_rcm)
        seen = tracker.track(_frame(rig, _expected_seq(rig, clock)))
        assert set(seen.points_mm) == {"seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2", "reference"}

        rig.faults.occlude("tip_marker_2", 0.5)
        clock.t += 0.2
        m = tracker.track(_frame(rig, _expected_seq(rig, clock)))
        assert "tip_marker_2" not in m.points_mm and "seg2_tip" in m.points_mm
        clock.t += 0.5
        assert "tip_marker_2" in tracker.track(_frame(rig, _expected_seq(rig, clock))).points_mm

        rig.faults.nan_measurement(0.3)
        clock.t += 0.15
        f = _frame(rig, _expected_seq(rig, clock))
        assert np.all(np.isnan(f.depth_mm)) and tracker.track(f).points_mm == {}

        clock.t += 0.5
        seq = _frame(rig, _expected_seq(rig, clock)).seq
        rig.faults.stop_camera()
        clock.t += 1.0
        rig.actuators.read()
        n = rig.camera.frames_rendered
        time.sleep(0.05)  # several grabber polls: none may deliver a new frame
        assert rig.camera.latest().seq == seq and rig.camera.frames_rendered == n
    finally:
        rig.camera.close()


def test_threaded_dropped_frames_match_lazy():
    made = [_rig(False, drop_rate=0.3), _rig(True, drop_rate=0.3)]
    try:
        seqs = {False: [], True: []}
        for k in range(1, 25):
            for (rig, clock), threaded in zip(made, (False, True), strict=True):
                clock.t = 2.0 + k / rig.world.fps
                rig.actuators.read()
                if threaded:
                    want = made[0][0].camera.latest().seq  # the lazy twin tells which frame is due
                    f = _frame(rig, want)
                else:
                    f = rig.camera.latest()
                seqs[threaded].append(f.seq)
        assert seqs[True] == seqs[False]
        assert len(set(seqs[False])) < len(seqs[False])  # some frames really were dropped
    finally:
        for rig, _ in made:
            rig.camera.close()


def test_grabber_failure_is_raised_from_latest():
    rig, clock = _rig(True)
    try:

        def broken(*a, **kw):
            raise RuntimeError("render exploded")

        rig.camera.renderer.render = broken
        clock.t = 2.0
        end = time.monotonic() + 10.0
        while rig.camera._fatal is None and time.monotonic() < end:
            time.sleep(0.002)
        with pytest.raises(DeviceError, match="grabber stopped"):
            rig.camera.latest()
    finally:
        rig.camera.close()
