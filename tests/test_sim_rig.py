"""Sim rig: interfaces, limits, determinism, fault injection raising typed errors."""

import math

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import CommunicationError, DeviceError, InvalidInputError
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config, forward
from vertip.core.plant import PcPlant, scenario_params
from vertip.core.tracking import MarkerTracker
from vertip.drivers.interfaces import CableActuators, Camera, Pump, Rig, Slide
from vertip.drivers.sim import make_sim_rig


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _rig(scenario="paper", seed=0, **kw):
    clock = Clock()
    rig = make_sim_rig(G, scenario=scenario, seed=seed, clock=clock, **kw)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 1.0
    return rig, clock


def _pose(rig, clock, p, settle=2.0):
    r = ik_vertical(G, p, project=True)
    rig.actuators.write_displacements(cables_from_config(G, r.psi_rad))
    rig.slide.move_to(float(r.h_mm), 50.0)
    clock.t += settle
    return r


def test_rig_implements_interfaces():
    rig, _ = _rig()
    assert isinstance(rig, Rig) and rig.mode == "sim"
    assert isinstance(rig.actuators, CableActuators)
    assert isinstance(rig.slide, Slide)
    assert isinstance(rig.pump, Pump)
    assert isinstance(rig.camera, Camera)
    assert rig.camera_to_rcm.shape == (4, 4)
    gt = rig.ground_truth()
    assert gt["seg_tips_mm"].shape == (2, 3) and math.isfinite(gt["tip_angle_deg"])


def test_use_before_open_is_a_device_error():
    rig = make_sim_rig(G, clock=Clock())
    with pytest.raises(DeviceError):
        rig.actuators.write_displacements(np.zeros(6))
    with pytest.raises(DeviceError):
        rig.slide.home()
    assert rig.camera.latest() is None


def test_actuators_clamp_and_refuse_nan():
    rig, _ = _rig()
    sent = rig.actuators.write_displacements(np.array([50.0, -50.0, 0, 0, 0, 0]))
    assert np.all(np.abs(sent) <= G.cable_travel_mm + 1e-9)
    with pytest.raises(InvalidInputError):
        rig.actuators.write_displacements(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(InvalidInputError):
        rig.actuators.write_displacements(np.zeros(5))


def test_slide_homing_travel_and_feed():
    clock = Clock()
    rig = make_sim_rig(G, clock=clock)
    rig.open_all()
    with pytest.raises(DeviceError):
        rig.slide.move_to(10.0, 10.0)
    rig.slide.home()
    clock.t = 1.0
    assert rig.slide.state().homed
    assert rig.slide.move_to(500.0, 10.0) == G.slide_max_mm
    clock.t = 2.0
    s = rig.slide.state()
    assert s.status == "moving" and s.position_mm == pytest.approx(10.0, abs=1e-6)  # feed-limited
    rig.slide.feed_hold()
    assert rig.slide.state().status == "hold"
    with pytest.raises(DeviceError):
        rig.slide.move_to(5.0, 10.0)
    rig.slide.reset()
    assert rig.slide.move_to(-5.0, 1000.0) == G.slide_min_mm


def test_ideal_plant_equals_model_and_paper_is_off_by_mm():
    r = ik_vertical(G, [30.0, 10.0, 170.0], project=False)
    q = cables_from_config(G, r.psi_rad)
    tips = {}
    for sc in ("ideal", "paper", "harsh"):
        p = PcPlant(G, scenario_params(sc))
        for _ in range(100):
            s = p.step(q, float(r.h_mm), 0.05)
        tips[sc] = s
    model = forward(G, r.psi_rad, r.h_mm)
    assert np.allclose(tips["ideal"].seg_tips_mm, model.seg_tips_mm, atol=1e-9)
    e_paper = np.linalg.norm(tips["paper"].seg_tips_mm[-1] - r.tip_mm)
    e_harsh = np.linalg.norm(tips["harsh"].seg_tips_mm[-1] - r.tip_mm)
    assert 3.0 < e_paper < e_harsh
    assert tips["paper"].tip_angle_deg > 1.0


def test_frames_deterministic_under_seed():
    a, ca = _rig(seed=3)
    b, cb = _rig(seed=3)
    c, cc = _rig(seed=4)
    for rig, clock in ((a, ca), (b, cb), (c, cc)):
        _pose(rig, clock, [20.0, -10.0, 165.0])
    fa, fb, fc = a.camera.latest(), b.camera.latest(), c.camera.latest()
    assert fa.seq == fb.seq
    assert np.array_equal(fa.depth_mm, fb.depth_mm) and np.array_equal(fa.color_rgb, fb.color_rgb)
    assert not np.array_equal(fa.depth_mm, fc.depth_mm)
    assert fa.color_rgb.shape == (480, 640, 3) and fa.depth_mm.dtype == np.float32


def test_camera_rate_and_latency():
    rig, clock = _rig(latency_s=0.03, drop_rate=0.0)
    clock.t = 2.0
    f1 = rig.camera.latest()
    assert f1.t_s <= 2.0 - 0.03 + 1e-9 and 2.0 - f1.t_s < 0.03 + 0.05 + 1e-9
    clock.t = 2.01
    assert rig.camera.latest().seq == f1.seq  # same frame period: cached
    clock.t = 2.5
    assert rig.camera.latest().seq == f1.seq + 10  # 20 fps


def test_fault_serial_timeout_and_lost_servo():
    rig, clock = _rig()
    rig.faults.serial_timeout()
    with pytest.raises(CommunicationError):
        rig.actuators.read()
    rig.actuators.read()  # one-shot
    rig.faults.lose_servo(2)
    with pytest.raises(CommunicationError):
        rig.actuators.write_displacements(np.zeros(6))
    with pytest.raises(CommunicationError):
        rig.actuators.read()
    rig.faults.clear()
    assert rig.actuators.read().position_mm.shape == (6,)
    with pytest.raises(InvalidInputError):
        rig.faults.lose_servo(9)


def test_fault_camera_stop_nan_and_occlusion():
    rig, clock = _rig()
    _pose(rig, clock, [25.0, 5.0, 168.0])
    tracker = MarkerTracker(rig.camera_to_rcm)
    seen = tracker.track(rig.camera.latest())
    assert set(seen.points_mm) == {"seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2", "reference"}

    rig.faults.occlude("tip_marker_2", 0.5)
    clock.t += 0.2
    m = tracker.track(rig.camera.latest())
    assert "tip_marker_2" not in m.points_mm and "seg2_tip" in m.points_mm
    clock.t += 0.5
    assert "tip_marker_2" in tracker.track(rig.camera.latest()).points_mm

    rig.faults.nan_measurement(0.3)
    clock.t += 0.15
    f = rig.camera.latest()
    assert np.all(np.isnan(f.depth_mm))
    assert tracker.track(f).points_mm == {}  # NaN depth never becomes a point

    clock.t += 0.5
    rig.faults.stop_camera()
    seq = rig.camera.latest().seq
    clock.t += 1.0
    assert rig.camera.latest().seq == seq  # stale: the consumer sees t_s stop advancing
