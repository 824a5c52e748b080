"""Rigs without a RealSense: ``[camera] kind = "virtual"`` renders the markers from the measured
cable state (the tracker finds them where the model puts them); ``"absent"`` never has a frame.
Also the sim actuators' reboot."""

from __future__ import annotations

import dataclasses
import json
import time

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import CommunicationError, ConfigError, InvalidInputError
from vertip.core.plant import PcPlant, scenario_params
from vertip.core.tracking import MarkerTracker
from vertip.drivers.emulators.rig import EmulatedRig
from vertip.drivers.hardware import make_hardware_rig
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
from vertip.drivers.interfaces import CableReading
from vertip.drivers.sim import make_sim_rig
from vertip.drivers.virtual_camera import VIRTUAL_CALIBRATION_PATH, AbsentCamera, VirtualCamera


def _cfg(kind: str):
    cfg = load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY)
    return dataclasses.replace(cfg, camera=dataclasses.replace(cfg.camera, kind=kind), endoscope=None)


def test_camera_kind_is_checked():
    with pytest.raises(ConfigError, match="camera.kind"):
        dataclasses.replace(_cfg("virtual").camera, kind="webcam")


def test_virtual_camera_shows_the_markers_where_the_measured_cables_put_them():
    pose = np.asarray(json.loads(VIRTUAL_CALIBRATION_PATH.read_text())["camera_to_rcm"], float)
    q = np.array([0.8, -0.4, -0.4, 0.3, -0.6, 0.3])  # a bent pose, measured
    state = {"q": q, "h": 12.0}
    cam = VirtualCamera(
        _cfg("virtual").camera, DEFAULT_GEOMETRY, lambda: (state["q"], state["h"]), pose_source=lambda: pose
    )
    cam.open()
    try:
        deadline = time.monotonic() + 5.0
        while (f := cam.latest()) is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert f is not None and f.depth_mm.shape == (480, 640)
        meas = MarkerTracker(pose, intrinsics=cam.intrinsics).track(f)
        truth = PcPlant(DEFAULT_GEOMETRY, scenario_params("ideal")).reset(q, 12.0).markers_mm
        assert set(meas.points_mm) == set(truth)
        for name, p in meas.points_mm.items():
            assert np.linalg.norm(p - truth[name]) < 1.5, name  # mm
        seq = f.seq
        state["q"] = np.zeros(6)  # the cables move: later frames follow the measurement
        deadline = time.monotonic() + 5.0
        while (g := cam.latest()).seq <= seq + 1 and time.monotonic() < deadline:
            time.sleep(0.01)
        moved = MarkerTracker(pose, intrinsics=cam.intrinsics).track(g).points_mm["seg2_tip"]
        straight = PcPlant(DEFAULT_GEOMETRY, scenario_params("ideal")).reset(np.zeros(6), 12.0).markers_mm["seg2_tip"]
        assert np.linalg.norm(moved - straight) < 1.5
    finally:
        cam.close()


def test_hardware_rig_with_virtual_camera_renders_from_the_servo_readings():
    with EmulatedRig(_cfg("virtual")) as emu:
        rig = make_hardware_rig(emu.config, DEFAULT_GEOMETRY)
        assert isinstance(rig.camera, VirtualCamera)
        rig.camera_to_rcm = np.asarray(json.loads(VIRTUAL_CALIBRATION_PATH.read_text())["camera_to_rcm"])
        opened = []
        try:
            for d in rig.devices():
                d.open()
                opened.append(d)
            assert rig.camera.latest() is None  # no servo reading yet: no frame
            rig.actuators.zero_here()
            r = rig.actuators.read()
            assert isinstance(r, CableReading) and rig.actuators.last_reading is r
            deadline = time.monotonic() + 5.0
            while rig.camera.latest() is None and time.monotonic() < deadline:
                time.sleep(0.01)
            f = rig.camera.latest()
            meas = MarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics).track(f)
            assert len(meas.points_mm) == 4
        finally:
            for d in reversed(opened):
                d.close()


def test_absent_camera_never_has_a_frame():
    rig = make_hardware_rig(_cfg("absent"), DEFAULT_GEOMETRY)
    assert isinstance(rig.camera, AbsentCamera) and rig.camera.absent
    rig.camera.open()
    assert rig.camera.latest() is None
    rig.camera.close()


def test_sim_actuators_reboot():
    rig = make_sim_rig(DEFAULT_GEOMETRY, scenario="ideal")
    rig.open_all()
    rig.actuators.set_torque(True)
    assert rig.actuators.reboot() == {i: 0 for i in range(1, 7)}
    assert not rig.actuators.read().torque_on
    with pytest.raises(InvalidInputError):
        rig.actuators.reboot([9])
    rig.faults.lose_servo(2)
    with pytest.raises(CommunicationError):
        rig.actuators.reboot([3])
    assert rig.actuators.reboot([1]) == {1: 0}


def test_console_on_a_rig_without_camera_runs_open_loop_and_never_faults_on_the_camera(tmp_path):
    """``kind = "absent"`` through the product's step: enable, home, jog and an open-loop run move
    the cables; no stale-camera fault in 10 s without a frame; a closed-loop run is refused (409)
    saying what to do."""
    from control_harness import ManualClock, StepRig

    from vertip.server.errors import StateConflict
    from vertip.server.states import Request as R, State

    clock = ManualClock()
    rig = make_sim_rig(DEFAULT_GEOMETRY, scenario="ideal", seed=1, clock=clock, with_endoscope=False)
    rig.camera = AbsentCamera(_cfg("absent").camera)  # the sim's servos and slide, no camera
    s = StepRig(tmp_path, rig=rig, clock=clock)
    s.request(R.ENABLE).result(0)
    s.request(R.HOME).result(0)
    s.until(lambda: s.loop.state == State.READY)
    s.tick(int(10.0 * s.cfg.rate_hz))  # 10 s with no frame at all
    assert s.loop.state == State.READY and s.loop.fault is None
    before = s.cables_sent().copy()
    start = s.loop.reference_tip()
    s.request(R.JOG, {"target_mm": start + np.array([5.0, 0.0, 0.0]), "speed_mm_s": 5.0}).result(0)
    s.tick(int(2.0 * s.cfg.rate_hz))
    assert s.loop.fault is None
    assert np.max(np.abs(s.cables_sent() - before)) > 0.05  # the jog moved the cables (mm)
    fut = s.request(R.RUN, s.run_spec(duration_s=2.0))  # closed loop by default
    with pytest.raises(StateConflict, match='no camera.*"loop": "open"'):
        fut.result(0)
    fut = s.request(R.RUN, s.run_spec(duration_s=2.0, loop="open"))
    assert fut.exception() is None
    s.until(lambda: s.loop.state == State.READY and s.loop.run is None)
    run = next(reversed(s.loop.runs.values()))
    assert run.status == "done" and s.loop.fault is None
