"""Tracking beside the tick (server/control/vision.py): frames are tracked between ticks, the tick
only takes the finished measurement, tracker failures still fault, and the console picks it when
its loop outruns the camera."""

import threading
from types import SimpleNamespace

import numpy as np
from control_harness import StepRig

from vertip.server.config import ServerConfig
from vertip.server.control.vision import TrackingWorker
from vertip.server.loop import ControlLoop
from vertip.server.states import Request as R, State


class _Camera:
    threaded = True

    def __init__(self):
        self.frame = None

    def latest(self):
        return self.frame


class _Tracker:
    def __init__(self, fail=False):
        self.calls, self.fail = [], fail

    def track(self, frame):
        self.calls.append(frame.seq)
        if self.fail:
            raise ValueError("no markers")
        return SimpleNamespace(t_s=frame.t_s, points_mm={}, pixel_uv={})


def test_each_new_frame_is_tracked_once_and_taken_once():
    cam, tracker = _Camera(), _Tracker()
    w = TrackingWorker(cam, tracker)
    assert w.track_once() is None and w.take() is None  # no frame yet
    cam.frame = SimpleNamespace(seq=1, t_s=2.5)
    assert w.track_once().seq == 1
    assert w.track_once() is None  # same frame: not tracked again
    got = w.take()
    assert got.seq == 1 and got.measurement.t_s == 2.5 and got.error is None  # the frame's own time
    assert w.take() is None  # taken once
    cam.frame = SimpleNamespace(seq=2, t_s=2.6)
    w.track_once()
    cam.frame = SimpleNamespace(seq=3, t_s=2.7)
    w.track_once()
    assert w.take().seq == 3  # newest wins
    assert tracker.calls == [1, 2, 3]


def test_the_worker_thread_tracks_after_each_tick_and_stops():
    cam, tracker = _Camera(), _Tracker()
    allowed = []
    w = TrackingWorker(cam, tracker, may_start=lambda: bool(allowed), poll_s=5.0)
    w.start()
    try:
        cam.frame = SimpleNamespace(seq=7, t_s=1.0)
        w.tick_ended()  # woken, but not allowed to start (a tick is due): nothing tracked
        seen = threading.Event()
        tracker.track = lambda f, _t=tracker.track: (_t(f), seen.set())[0]
        assert not seen.wait(0.2) and tracker.calls == []
        allowed.append(True)
        w.tick_ended()
        assert seen.wait(5.0) and tracker.calls == [7]
    finally:
        w.stop()
    assert w._thread is None


class _VisionRig(StepRig):
    """StepRig whose frames are tracked by a TrackingWorker between ticks (driven synchronously:
    the loop's tick_ended would wake the worker thread at the same point)."""

    def __init__(self, tmp_path, **kw):
        super().__init__(tmp_path, **kw)
        self.worker = TrackingWorker(self.rig.camera, self.loop.pipe.tracker)
        self.loop.vision = self.worker
        self.in_tick_calls = 0
        track = self.loop.pipe.tracker.track

        def counted(frame):
            if not self.loop.between_ticks.is_set():
                self.in_tick_calls += 1
            return track(frame)

        self.loop.pipe.tracker.track = counted

    def tick(self, n: int = 1, *, beat: bool = True):
        for _ in range(n):
            super().tick(1, beat=beat)
            self.worker.track_once()  # what the worker does between this tick and the next
        return self.records[-1]


def test_a_run_at_100_hz_tracks_between_ticks_only(tmp_path):
    s = _VisionRig(tmp_path, rate_hz=100.0)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=3.0)).result(0)
    err = []
    while s.loop.state == State.RUNNING:
        rec = s.tick()
        if rec.run is not None and rec.run.phase == "track":
            err.append(np.linalg.norm(np.asarray(rec.tip_mm) - s.rig.ground_truth()["tip_mm"]))
    assert s.state == "READY" and s.loop.fault is None
    assert s.worker.tracked > 50 and s.in_tick_calls == 0  # every frame tracked, none inside a tick
    assert len(err) > 200 and float(np.sqrt(np.mean(np.square(err)))) < 1.0  # the estimate follows the truth


def test_a_tracker_failure_between_ticks_still_faults_the_tick(tmp_path):
    s = _VisionRig(tmp_path, rate_hz=100.0)
    s.to_ready()

    def broken(frame):
        raise RuntimeError("tracker exploded")

    s.worker.tracker = SimpleNamespace(track=broken)
    s.tick(10)
    assert s.state == "FAULT" and s.loop.fault["kind"] == "tracker" and "tracker exploded" in s.loop.fault["detail"]


def test_the_console_tracks_between_ticks_when_its_loop_outruns_the_camera(tmp_path):
    def chosen(rate_hz, fps, threaded=True, forced=None):
        cfg = ServerConfig(
            rate_hz=rate_hz, camera_fps=fps, viser=False, recordings_dir=tmp_path, track_between_ticks=forced
        )
        loop = ControlLoop.__new__(ControlLoop)
        loop.cfg = cfg
        return loop._track_between_ticks(SimpleNamespace(threaded=threaded))

    assert chosen(100, 60) and not chosen(20, 20) and not chosen(20, 30)
    assert not chosen(100, 60, threaded=False)  # a lazily rendering sim camera stays in the tick
    assert chosen(20, 20, forced=True) and not chosen(100, 60, forced=False)


def test_the_console_starts_tracking_only_between_ticks_with_time_to_spare():
    loop = ControlLoop.__new__(ControlLoop)
    loop.between_ticks, loop.clock = threading.Event(), lambda: 10.0
    loop.next_tick_at = 10.005
    assert not loop._may_track()  # in a tick
    loop.between_ticks.set()
    assert loop._may_track()  # 5 ms to the next tick
    loop.next_tick_at = 10.001
    assert not loop._may_track()  # 1 ms: it would still be tracking when the tick starts
