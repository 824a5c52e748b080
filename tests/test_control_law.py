"""Controller: discrete gains, Lyapunov decrease on a step, limits, degraded modes, closed vs open."""
import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.control import (ControllerConfig, TipController, clamp_command, measured_config, psi_to_u,
                                 u_to_psi)
from vertip.core.errors import InvalidInputError
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config, forward
from vertip.core.metrics import rmse_table
from vertip.core.plant import PcPlant, PlantParams
from vertip.core.trajectories import make_trajectory
from vertip.core.types import MARKERS, TipState
from vertip.server.commands.bench_tracking import run_trial


def _state(tips, t, age=0.0, direction=None):
    return TipState(t_s=t, seg_tips_mm=np.asarray(tips, float), seg_tip_vel_mm_s=np.zeros((2, 3)),
                    tip_angle_deg=0.0, marker_age_s={m: age for m in MARKERS}, valid=True,
                    tip_direction=direction)


def test_discrete_gain_is_rate_independent():
    c = ControllerConfig()
    assert c.gain_per_dt(0.1, 0.05) == pytest.approx(0.1)
    half = c.gain_per_dt(0.1, 0.025)
    assert 1 - (1 - half) ** 2 == pytest.approx(0.1)  # two 40 Hz ticks decay like one 20 Hz tick
    with pytest.raises(InvalidInputError):
        ControllerConfig(kp=1.5)
    with pytest.raises(InvalidInputError):
        ControllerConfig(mode="fast")
    with pytest.raises(InvalidInputError):
        ControllerConfig(max_age_hold_s=2.0, max_age_pause_s=1.0)


def test_measured_config_inverts_forward():
    psi = np.array([0.7, 0.4, 0.5, -2.0])
    pose = forward(G, psi, 12.0)
    assert np.allclose(measured_config(G, pose.seg_tips_mm, 12.0), psi, atol=1e-9)


def test_paper_law_converges_on_a_step_with_decreasing_lyapunov():
    """Plant with a pure radius mismatch (lambda != 1), perfect measurement: V (33) must fall every tick."""
    plant = PcPlant(G, PlantParams(radius_scale=1.25, quantise=False))
    ctrl = TipController(G, ControllerConfig(law="paper"))
    ctrl.reset(np.zeros(4), 20.0)
    ref = np.array([25.0, -15.0, 172.0])
    plant.reset(np.zeros(6), 20.0)
    vs = []
    for k in range(200):
        st_ = plant.state
        out = ctrl.update(ref, None, _state(st_.seg_tips_mm, k * 0.05), k * 0.05, 0.05)
        plant.step(out.command.cables_mm, out.command.slide_mm, 0.05)
        vs.append(out.lyapunov_v)
    vs = np.array(vs)
    assert np.all(np.diff(vs[1:]) < 1e-12)  # monotone decrease of V = 1/2 e'K e
    assert vs[-1] < 1e-6 * vs[1]
    assert np.linalg.norm(plant.state.seg_tips_mm[-1] - ref) < 0.05
    assert plant.state.tip_angle_deg < 0.05


def test_improved_law_converges_despite_length_mismatch():
    plant = PcPlant(G, PlantParams(radius_scale=1.1, length_delta_mm=(-3.0, 2.0), coupling=0.1, quantise=False))
    ctrl = TipController(G, ControllerConfig())
    ctrl.reset(np.zeros(4), 20.0)
    plant.reset(np.zeros(6), 20.0)
    ref = np.array([-20.0, 30.0, 168.0])
    for k in range(200):
        s = plant.state
        d = s.tip_rotation[:, 2]
        out = ctrl.update(ref, None, _state(s.seg_tips_mm, k * 0.05, direction=d), k * 0.05, 0.05)
        plant.step(out.command.cables_mm, out.command.slide_mm, 0.05)
    assert np.linalg.norm(plant.state.seg_tips_mm[-1] - ref) < 0.1
    assert plant.state.tip_angle_deg < 0.2


def test_open_mode_is_planned_actuation_only():
    ctrl = TipController(G, ControllerConfig(mode="open"))
    ref = np.array([30.0, 10.0, 170.0])
    out = ctrl.update(ref, None, _state([[0, 0, 100.0], [5, 5, 150.0]], 0.0), 0.0, 0.05)
    r = ik_vertical(G, ref)
    assert np.allclose(out.command.cables_mm, cables_from_config(G, r.psi_rad), atol=1e-9)
    assert out.command.slide_mm == pytest.approx(float(r.h_mm))


def test_degraded_modes_hold_then_pause_and_never_nan():
    cfg = ControllerConfig(law="paper", max_age_hold_s=0.3, max_age_pause_s=1.0)
    ctrl = TipController(G, cfg)
    ref = np.array([20.0, 0.0, 170.0])
    r = ik_vertical(G, ref)
    ctrl.reset(r.psi_rad, float(r.h_mm))
    tips = forward(G, r.psi_rad, r.h_mm).seg_tips_mm + [0.0, 2.0, 0.0]
    for k in range(5):
        out = ctrl.update(ref, None, _state(tips, k * 0.05), k * 0.05, 0.05)
        assert out.degraded == "ok"
    corrected = out.command
    out = ctrl.update(ref, None, _state(tips, 0.3, age=0.5), 0.3, 0.05)
    assert out.degraded == "hold"
    assert np.allclose(out.command.cables_mm, corrected.cables_mm, atol=1e-3)  # feed-forward + frozen correction
    out_p = ctrl.update(ref + [5.0, 0, 0], None, _state(tips, 0.35, age=1.5), 0.35, 0.05)
    assert out_p.degraded == "pause"
    assert np.array_equal(out_p.command.cables_mm, out.command.cables_mm)  # pause: the robot stays put
    nan_state = _state(np.full((2, 3), np.nan), 0.4)
    for state in (None, nan_state):
        out = ctrl.update(ref, None, state, 0.4, 0.05)
        assert out.degraded == "pause" and np.all(np.isfinite(out.command.cables_mm))
    with pytest.raises(InvalidInputError):
        ctrl.update([np.nan, 0, 170.0], None, None, 0.5, 0.05)


def test_reset_reseeds_without_a_jump():
    ctrl = TipController(G, ControllerConfig())
    psi = np.array([0.3, 0.2, 0.3, 0.2 - math.pi])
    ctrl.reset(psi, 30.0)
    out = ctrl.update([30.0, 20.0, 170.0], None, None, 0.0, 0.05)  # no measurement yet: pause, stay
    assert np.allclose(out.command.psi_rad, clamp_command(G, psi, 30.0).psi_rad, atol=1e-9)
    assert out.command.slide_mm == pytest.approx(30.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=4, max_size=4), st.floats(-500, 500))
def test_clamp_command_always_within_limits(psi, h):
    cmd = clamp_command(G, psi, h)
    assert np.all(cmd.psi_rad[0::2] >= 0) and np.all(cmd.psi_rad[0::2] <= G.theta_max_rad + 1e-12)
    assert np.all(np.abs(cmd.cables_mm) <= G.cable_travel_mm + 1e-9)
    assert G.slide_min_mm <= cmd.slide_mm <= G.slide_max_mm
    assert np.all(np.isfinite(cmd.cables_mm))


def test_clamp_command_refuses_nan():
    with pytest.raises(InvalidInputError):
        clamp_command(G, [np.nan, 0, 0, 0], 10.0)
    with pytest.raises(InvalidInputError):
        clamp_command(G, [0, 0, 0, 0], np.inf)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-2, 2), min_size=4, max_size=4))
def test_u_psi_roundtrip(u):
    u = np.array(u)
    assert np.allclose(psi_to_u(u_to_psi(u)), u, atol=1e-12)


def test_closed_loop_beats_open_loop_on_paper_scenario():
    traj = make_trajectory("oval", G, duration_s=8.0)
    res = {}
    for mode in ("open", "closed"):
        r = run_trial(traj, mode=mode, seed=2, preroll_s=2.0)
        res[mode] = rmse_table(traj.points_mm[None], r["gt_tip"][None], r["gt_theta"][None])
    assert res["open"]["norm_mm"] > 3.0  # the paper scenario is several mm off open loop
    assert res["closed"]["norm_mm"] * 3.0 < res["open"]["norm_mm"]
    assert res["closed"]["theta_deg"] < res["open"]["theta_deg"]
