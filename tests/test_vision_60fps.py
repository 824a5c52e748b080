"""The 60 fps vision path: the 848x480 sim camera's frames and timestamps, the tracker on them,
and the estimator predicting between frames for a 100 Hz loop (manual clock throughout)."""

import json
import math
import pickle

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import ConfigError
from vertip.core.estimation import TipEstimator
from vertip.core.tracking import MarkerTracker
from vertip.core.types import MARKERS, D435_848x480, Measurement
from vertip.drivers.sim import make_sim_rig
from vertip.server.config import ServerConfig, parse_camera_profile


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_sim_camera_848x480_at_60fps_frames_and_timestamps():
    clock = Clock()
    latency = 0.03
    rig = make_sim_rig(
        DEFAULT_GEOMETRY,
        scenario="paper",
        seed=1,
        clock=clock,
        camera_fps=60.0,
        intrinsics=D435_848x480,
        latency_s=latency,
        drop_rate=0.0,
        with_endoscope=False,
    )
    rig.open_all()
    tracker = MarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    frames, errs_mm = {}, []
    for k in range(1, 201):  # 2 s of a 100 Hz loop
        clock.t = k / 100.0
        f = rig.camera.latest()
        if f is None or f.seq in frames:
            continue
        frames[f.seq] = f
        assert f.color_rgb.shape == (480, 848, 3) and f.depth_mm.shape == (480, 848)
        assert f.intrinsics == D435_848x480
        assert f.t_s == pytest.approx(f.seq / 60.0)  # the capture time, not the delivery time
        assert clock.t - latency - 1 / 60 - 1e-9 <= f.t_s <= clock.t - latency + 1e-9  # newest delivered
        if f.seq > 30:
            m = tracker.track(f)
            assert set(m.points_mm) == {*MARKERS, "reference"}  # the sim layout's mount bead too
            errs_mm.append(np.linalg.norm(m.points_mm["seg2_tip"] - _truth_at(rig, f.seq)))
    seqs = sorted(frames)
    assert len(seqs) >= 0.95 * 60 * (2.0 - latency)  # ~60 fps: ticks at 100 Hz never miss a frame
    assert max(np.diff(seqs)) <= 1
    assert np.median(errs_mm) < 1.5  # the markers are where the plant was at the capture time


def _truth_at(rig, n):
    return np.asarray(rig.world.snapshots[n].markers_mm["seg2_tip"], float)


def test_estimator_predicts_between_60fps_frames_to_the_100hz_tick():
    """Markers move at 60 mm/s; frames at 60 fps arrive 30 ms after capture. Every 100 Hz tick
    the estimate at 'now' must be where the marker is now, not where it was in the last frame."""
    v = np.array([60.0, -20.0, 10.0])
    p0 = {m: np.array([5.0 * i, 0.0, 150.0]) for i, m in enumerate(MARKERS)}
    est = TipEstimator(DEFAULT_GEOMETRY)
    latency, fps, rate = 0.03, 60.0, 100.0
    last_seq, errs, held = -1, [], []
    between = []
    for k in range(1, 301):
        now = k / rate
        seq = math.floor((now - latency) * fps + 1e-9)
        meas = None
        if seq >= 0 and seq != last_seq:
            last_seq = seq
            t_cap = seq / fps
            meas = Measurement(t_s=t_cap, points_mm={m: p + v * t_cap for m, p in p0.items()})
        ts = est.update(meas, now)
        if k > 100:
            truth = p0["seg2_tip"] + v * now
            errs.append(float(np.linalg.norm(ts.seg_tips_mm[-1] - truth)))
            held.append(float(np.linalg.norm(p0["seg2_tip"] + v * (last_seq / fps) - truth)))
            if meas is None:
                between.append(k)
    assert between  # some ticks have no new frame (100 Hz on 60 fps)
    assert max(errs) < 0.1, max(errs)  # predicted to the tick's time with the frames' true timestamps
    assert min(held) > 1.5  # what holding the last frame would have been off by


def test_camera_profile_option():
    assert parse_camera_profile("848x480@60") == ((848, 480), 60.0)
    cfg = ServerConfig(camera_size_px=(848, 480), camera_fps=60.0)
    assert cfg.camera_profile == "848x480@60"
    for bad in ("848x480", "848*480@60", "848x480@0"):
        with pytest.raises(ConfigError):
            parse_camera_profile(bad)
    with pytest.raises(ConfigError):
        ServerConfig(camera_size_px=(1280, 720))


def test_sim_camera_renders_only_when_its_gate_opens():
    import threading
    import time

    clock = Clock()
    rig = make_sim_rig(
        DEFAULT_GEOMETRY,
        scenario="ideal",
        seed=0,
        clock=clock,
        camera_fps=60.0,
        with_endoscope=False,
        threaded_camera=True,
    )
    gate = threading.Event()
    rig.camera.render_gate = gate.wait
    rig.open_all()
    try:
        clock.t = 0.5
        time.sleep(0.2)  # the grabber has a due frame but the gate is shut (a tick is running)
        assert rig.camera.frames_rendered == 0 and rig.camera.latest() is None
        gate.set()
        t_end = time.monotonic() + 10.0
        while rig.camera.latest() is None and time.monotonic() < t_end:
            time.sleep(0.01)
        assert rig.camera.latest() is not None and rig.camera.latest().t_s == pytest.approx(30 / 60.0)
    finally:
        gate.set()
        rig.camera.close()


def test_console_loop_gates_the_sim_camera_on_its_ticks(tmp_path):
    from vertip.server.loop import ControlLoop
    from vertip.server.pipeline import default_pipeline

    for between in (True, False):
        clock = Clock()
        rig = make_sim_rig(
            DEFAULT_GEOMETRY, scenario="ideal", seed=0, clock=clock, with_endoscope=False, threaded_camera=True
        )
        cfg = ServerConfig(rate_hz=100, viser=False, recordings_dir=tmp_path, camera_between_ticks=between)
        loop = ControlLoop(cfg, rig, default_pipeline(cfg.geometry, rig), clock=clock)
        inside = []
        loop.tick_listeners.append(lambda row: inside.append(loop.between_ticks.is_set()))  # noqa: B023
        loop.open_devices()
        try:
            assert (rig.camera.render_gate == loop.wait_between_ticks) is between
            clock.t += 0.01
            text, row = loop.tick_sync(clock.t)
            assert inside == [False] and loop.between_ticks.is_set()  # shut during the tick only
            assert isinstance(str(text), str) and json.loads(str(text))["tick"] == row["tick"]
            assert pickle.loads(pickle.dumps(text)) == str(text)  # what the outbox sends: a plain str
        finally:
            loop.shutdown()


def test_realsense_frame_time_is_its_capture_time_on_the_host_clock():
    import pyrealsense2 as rs

    from vertip.drivers.cameras import capture_age_s

    class F:
        def __init__(self, domain, ts_ms):
            self.domain, self.ts_ms = domain, ts_ms

        def get_frame_timestamp_domain(self):
            return self.domain

        def get_timestamp(self):
            return self.ts_ms

    now = 1.7e9
    d = rs.timestamp_domain
    assert capture_age_s(rs, F(d.global_time, (now - 0.035) * 1e3), now_s=now) == pytest.approx(0.035, abs=1e-6)
    assert capture_age_s(rs, F(d.system_time, (now - 0.016) * 1e3), now_s=now) == pytest.approx(0.016, abs=1e-6)
    assert capture_age_s(rs, F(d.hardware_clock, 12345.0), now_s=now) == 0.0  # camera's own clock
    assert capture_age_s(rs, F(d.system_time, 50.0), now_s=now) == 0.0  # implausible: arrival time
