"""Controller: discrete gains, Lyapunov decrease on a step, limits, degraded modes, closed vs open."""

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.control import ControllerConfig, TipController, clamp_command, measured_config, psi_to_u, u_to_psi
from vertip.core.errors import ConfigError, InvalidInputError
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config, forward
from vertip.core.metrics import rmse_table
from vertip.core.plant import PcPlant, PlantParams
from vertip.core.trajectories import make_trajectory
from vertip.core.types import MARKERS, TipState
from vertip.server.commands.bench_tracking import run_trial


def _state(tips, t, age=0.0, direction=None):
    return TipState(
        t_s=t,
        seg_tips_mm=np.asarray(tips, float),
        seg_tip_vel_mm_s=np.zeros((2, 3)),
        tip_angle_deg=0.0,
        marker_age_s={m: age for m in MARKERS},
        valid=True,
        tip_direction=direction,
    )


def test_discrete_gain_is_rate_independent():
    c = ControllerConfig()
    assert c.gain_per_dt(0.1, 0.05) == pytest.approx(0.1)
    half = c.gain_per_dt(0.1, 0.025)
    assert 1 - (1 - half) ** 2 == pytest.approx(0.1)  # two 40 Hz ticks decay like one 20 Hz tick
    with pytest.raises(ConfigError) as e:
        ControllerConfig(kp=1.5)
    assert e.value.key == "kp[0]"  # issue 19: a config error names its key
    with pytest.raises(ConfigError):
        ControllerConfig(mode="fast")
    with pytest.raises(ConfigError) as e:
        ControllerConfig(max_age_hold_s=2.0, max_age_pause_s=1.0)
    assert e.value.key == "max_age_pause_s"
    with pytest.raises(ConfigError):
        ControllerConfig(cable_preload_mm=-0.1)


def test_task_gain_rises_with_the_camera_rate_as_its_square_root():
    c = ControllerConfig()
    assert c.task_gain(0.05, None) == pytest.approx(c.k_task)  # the camera k_task is set for
    assert c.task_gain(0.05, 1 / 20) == pytest.approx(c.k_task)
    assert c.task_gain(0.05, 1 / 60) == pytest.approx(1 - (1 - c.k_task) ** math.sqrt(3))  # 0.25 -> 0.39
    assert c.task_gain(0.01, 1 / 60) == pytest.approx(1 - (1 - c.k_task) ** (math.sqrt(3) / 5))  # per 100 Hz tick
    assert c.task_gain(0.05, 1 / 1000) == pytest.approx(1 - (1 - c.k_task) ** 2)  # clipped at 2x bandwidth
    assert c.task_gain(0.05, 1.0) == pytest.approx(1 - (1 - c.k_task) ** 0.5)  # and at 1/2


def test_the_law_takes_a_faster_cameras_estimate_with_more_gain():
    """One tick from the same offset: the correction on a 60 fps estimate is the 60 fps gain's share."""

    def first_step(frame_dt_s):
        ctrl = TipController(G, ControllerConfig())
        plant = PcPlant(G, PlantParams(quantise=False))
        ctrl.reset(np.zeros(4), 20.0)
        plant.reset(np.zeros(6), 20.0)
        s = plant.state
        ref = s.seg_tips_mm[-1] + np.array([2.0, 0.0, 0.0])
        st_ = replace(_state(s.seg_tips_mm, 0.0, direction=s.tip_rotation[:, 2]), frame_dt_s=frame_dt_s)
        ctrl.update(ref, None, st_, 0.0, 0.05)  # the first tick re-seeds from the measured state
        du0 = np.array(ctrl._du)
        ctrl.update(ref, None, replace(st_, t_s=0.05), 0.05, 0.05)
        return np.array(ctrl._du) - du0  # the feedback's correction this tick (gain x the Gauss-Newton step)

    slow, fast = first_step(1 / 20), first_step(1 / 60)
    ratio = np.linalg.norm(fast) / np.linalg.norm(slow)
    c = ControllerConfig()
    assert ratio == pytest.approx(c.task_gain(0.05, 1 / 60) / c.k_task, rel=0.1), ratio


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
    r = ik_vertical(G, ref, project=False)
    assert np.allclose(out.command.cables_mm, cables_from_config(G, r.psi_rad), atol=1e-9)
    assert out.command.slide_mm == pytest.approx(float(r.h_mm))


def test_degraded_modes_hold_then_pause_and_never_nan():
    cfg = ControllerConfig(law="paper", max_age_hold_s=0.3, max_age_pause_s=1.0)
    ctrl = TipController(G, cfg)
    ref = np.array([20.0, 0.0, 170.0])
    r = ik_vertical(G, ref, project=False)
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


def test_improved_law_bridges_an_unseen_proximal_marker_only_while_the_nozzle_is_seen():
    """Poses that hide seg1_tip behind the distal segment: the improved law keeps closing the loop on
    the measured tip and the nozzle's tangent (seg1_tip bridged, not needed); the paper law and a
    hidden nozzle still degrade to hold, then pause."""
    ref = np.array([20.0, 0.0, 170.0])
    r = ik_vertical(G, ref)
    tips = forward(G, r.psi_rad, r.h_mm).seg_tips_mm + [0.0, 2.0, 0.0]

    def state(t, **ages):
        s = _state(tips, t, direction=np.array([0.0, 0.0, 1.0]))
        return replace(s, marker_age_s={**s.marker_age_s, **ages})

    ctrl = TipController(G, ControllerConfig(max_bridge_s=3.0))
    ctrl.reset(r.psi_rad, float(r.h_mm))
    out = ctrl.update(ref, None, state(0.0), 0.0, 0.05)
    assert out.degraded == "ok" and out.bridged == ()
    q0 = np.asarray(out.command.cables_mm).copy()
    for k in range(1, 40):  # 2 s with seg1_tip unseen: still closing the loop on the 2 mm y error
        out = ctrl.update(ref, None, state(0.05 * k, seg1_tip=0.3 + 0.05 * k), 0.05 * k, 0.05)
        assert out.degraded == "ok" and out.bridged == ("seg1_tip",)
        assert ctrl.needed_markers(state(0.05 * k, seg1_tip=0.3 + 0.05 * k)) == (
            "seg2_tip",
            "tip_marker_1",
            "tip_marker_2",
        )
    assert abs(out.error_mm[1]) > 1.0 and np.max(np.abs(np.asarray(out.command.cables_mm) - q0)) > 0.05
    assert ctrl.update(ref, None, state(2.1, seg1_tip=3.5), 2.1, 0.05).degraded == "pause"  # > max_bridge_s
    assert "seg1_tip" in ctrl.needed_markers(state(2.1, seg1_tip=3.5))
    hidden_nozzle = state(2.2, seg1_tip=0.5, tip_marker_2=0.5)
    assert ctrl.update(ref, None, hidden_nozzle, 2.2, 0.05).degraded == "hold"
    assert "seg1_tip" in ctrl.needed_markers(hidden_nozzle)
    paper = TipController(G, ControllerConfig(law="paper"))
    paper.reset(r.psi_rad, float(r.h_mm))
    out = paper.update(ref, None, state(0.0, seg1_tip=0.5), 0.0, 0.05)
    assert out.degraded == "hold" and out.bridged == () and "seg1_tip" in paper.needed_markers(state(0.0, seg1_tip=0.5))
    with pytest.raises(ConfigError):
        ControllerConfig(max_bridge_s=0.5)  # must be >= max_age_pause_s


def test_chord_inverse_reads_the_true_bend_of_a_skewed_body():
    """(5) reads a non-uniformly curved segment's bend from its chord, which is short of the true
    bend by ~skew/2 (11 % at skew -0.23: degrees of tip angle); with the identified skew the
    improved law's configuration reading is exact on the two-arc body."""
    from vertip.core.control import ChordInverse, chord_theta
    from vertip.core.identification import DynamicsCalibration, controller_setup

    assert np.allclose(chord_theta(np.linspace(0, 1.5, 7), 0.0), np.linspace(0, 1.5, 7))
    plant = PcPlant(G, PlantParams(curvature_skew=-0.23))
    for psi in ([0.5, 0.3, 0.7, -1.2], [0.2, 2.0, 0.9, 0.4], [0.9, -2.5, 0.05, 1.0]):
        tips, _ = plant._skewed_pose(np.array(psi), 0.0)
        pcc = measured_config(G, tips, 0.0)
        fixed = measured_config(G, tips, 0.0, ChordInverse(-0.23))
        assert np.allclose(fixed, psi, atol=1e-6)
        assert abs(pcc[0] - psi[0]) > 0.1 * psi[0] * 0.5  # what the PCC reading gets wrong
    cal = DynamicsCalibration(
        **{
            **{f: 0.0 for f in DynamicsCalibration.__dataclass_fields__},
            "radius_scale": 1.0,
            "length_delta_mm": (0.0, 0.0),
            "curvature_skew": -0.2,
            "n_frames": 100,
            "version": 1,
        }
    )
    _, cfg = controller_setup(cal, G)
    assert cfg.model_curvature_skew == pytest.approx(-0.2)
    assert TipController(G, replace(cfg, law="paper"))._chord is None  # the paper law stays (5)
    with pytest.raises(ConfigError):
        ControllerConfig(model_curvature_skew=1.5)


# ---- identification instead of tuning (issue 13) ---------------------------------------------
# Every ControllerConfig field is either a controller design choice (gains, rates, limits, filter
# constants: the same for every robot) or a plant-model term that must come from identification.
DESIGN_FIELDS = {
    "mode",
    "law",
    "lambda_",
    "kp",
    "kz",
    "k_task",
    "k_task_camera_fps",  # a property of the camera, not the plant
    "reference_rate_hz",
    "lead_s",
    "lag_inversion",
    "max_age_hold_s",
    "max_age_pause_s",
    "max_bridge_s",
    "max_correction_rad",
    "max_slide_correction_mm",
    "damping",
    "tangent_bias_tau_s",
    "adapt",
    "adapt_forgetting",
    "adapt_prior",
    "slack_smoothing_mm",
}
PLANT_FIELDS = {
    "model_lag_s",
    "model_coupling",
    "model_curvature_skew",
    "cable_backlash_mm",
    "cable_slack_mm",
    "cable_preload_mm",
}


def test_controller_defaults_contain_no_plant_specific_constants():
    """A new field must be classified here; every plant-model term defaults to 'no compensation'
    and is set only by core.identification.controller_setup from a calibration."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(ControllerConfig)}
    assert names == DESIGN_FIELDS | PLANT_FIELDS
    c = ControllerConfig()
    for name in PLANT_FIELDS:
        assert getattr(c, name) == 0.0, name
    ctrl = TipController(G, c)
    assert np.allclose(ctrl._model.theta, np.vstack([np.eye(4), np.zeros((1, 4))]))  # the map's prior is identity


def _fast_circle(plant_params, ctrl_geometry, cfg):
    plant = PcPlant(G, plant_params)
    ctrl = TipController(ctrl_geometry, cfg)
    ctrl.reset(np.zeros(4), 20.0)
    plant.reset(np.zeros(6), 20.0)
    dt, w, r = 0.05, 2 * np.pi / 2.5, 18.0  # 2.5 s per turn, 45 mm/s
    errs = []
    for k in range(200):
        t = k * dt
        a = w * max(0.0, t - 3.0)
        ref = np.array([r * np.cos(a), r * np.sin(a), 168.0])
        vel = np.zeros(3) if t < 3.0 else r * w * np.array([-np.sin(a), np.cos(a), 0.0])
        s = plant.state
        out = ctrl.update(ref, vel, _state(s.seg_tips_mm, t, direction=s.tip_rotation[:, 2]), t, dt)
        plant.step(out.command.cables_mm, out.command.slide_mm, dt)
        if t >= 5.5:
            a1 = w * (t + dt - 3.0)
            errs.append(np.linalg.norm(plant.state.seg_tips_mm[-1] - [r * np.cos(a1), r * np.sin(a1), 168.0]))
    return float(np.sqrt(np.mean(np.square(errs))))


def test_identified_setup_tracks_an_unseen_random_plant():
    """The default law with the values identification gives (here: the true ones) on random:4, a
    plant it was never tuned on (lag, play, slack, length and radius mismatch), with perfect
    measurements: clearly better than without them."""
    from vertip.core.identification import DynamicsCalibration, controller_setup
    from vertip.core.plants.random_family import random_params

    p = random_params(4)
    cal = DynamicsCalibration(
        radius_scale=p.radius_scale,
        length_delta_mm=p.length_delta_mm,
        coupling=p.coupling,
        slack_mm=p.slack_mm,
        hysteresis_mm=p.hysteresis_mm,
        lag_s=p.lag_s,
        gravity_rad=p.gravity_rad,
        slide_offset_mm=p.slide_offset_mm,
        curvature_skew=0.0,
        residual_rms_mm=0.0,
        residual_rms_nominal_mm=0.0,
        n_frames=0,
        duration_s=0.0,
    )
    g_id, cfg_id = controller_setup(cal, G)
    identified = _fast_circle(replace(p, curvature_skew=0.0), g_id, cfg_id)
    uncalibrated = _fast_circle(replace(p, curvature_skew=0.0), G, ControllerConfig())
    print(f"random:4 fast circle: identified {identified:.3f} mm, uncalibrated {uncalibrated:.3f} mm")
    assert identified < 0.6 * uncalibrated
    assert identified < 0.5


def test_the_reference_preview_is_one_tick_at_any_loop_rate():
    """The improved law previews the reference by the held command's one-tick delay; a fixed
    50 ms (one tick at 20 Hz) ran 40 ms ahead at 100 Hz (star@11.25 GT 1.59 mm vs 0.66 at 20 Hz)."""
    from vertip.core.control import ControllerConfig

    c = ControllerConfig()
    assert c.lead_at(0.05) == pytest.approx(0.05) and c.lead_at(0.01) == pytest.approx(0.01)
    assert c.lead_at(0.2) == pytest.approx(0.05)  # a late tick does not stretch the preview
    assert ControllerConfig(law="paper").lead_at(0.01) == 0.0
    assert ControllerConfig(lead_s=0.03).lead_at(0.01) == pytest.approx(0.03)
