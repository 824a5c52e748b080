"""Improved law's cable inverse (friction play + pretension slack): it helps on a body that has
them, stays bounded, leaves a still body alone, and never touches the paper law."""

from dataclasses import replace

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.control import ControllerConfig, TipController
from vertip.core.errors import ConfigError
from vertip.core.kinematics import cables_from_config
from vertip.core.plant import PcPlant, PlantParams
from vertip.core.types import MARKERS, TipState

PLAY = PlantParams(hysteresis_mm=0.12, slack_mm=0.10, lag_s=0.12, quantise=False)
# the default law carries no plant constants: what `vertip calibrate dynamics` gives for PLAY
# (core/identification.controller_setup: lag, 0.85 x play, 0.8 x slack)
IDENTIFIED = ControllerConfig(model_lag_s=0.12, cable_backlash_mm=0.10, cable_slack_mm=0.08)


def _state(plant, t):
    s = plant.state
    return TipState(
        t_s=t,
        seg_tips_mm=s.seg_tips_mm.copy(),
        seg_tip_vel_mm_s=np.zeros((2, 3)),
        tip_angle_deg=0.0,
        marker_age_s={m: 0.0 for m in MARKERS},
        valid=True,
        tip_direction=s.tip_rotation[:, 2].copy(),
    )


def _circle_rmse(cfg: ControllerConfig, params: PlantParams = PLAY) -> tuple[float, float, list]:
    plant = PcPlant(G, params)
    ctrl = TipController(G, cfg)
    ref0 = np.array([20.0, 0.0, 168.0])
    ctrl.reset(np.zeros(4), 20.0)
    plant.reset(np.zeros(6), 20.0)
    dt, w = 0.05, 2 * np.pi / 3.0  # 3 s per turn, ~42 mm/s
    errs, thetas, cmds = [], [], []
    for k in range(240):
        t = k * dt
        a = w * max(0.0, t - 3.0)
        ref = np.array([20.0 * np.cos(a), 20.0 * np.sin(a), 168.0])
        vel = np.zeros(3) if t < 3.0 else 20.0 * w * np.array([-np.sin(a), np.cos(a), 0.0])
        out = ctrl.update(ref if t >= 3.0 else ref0, vel, _state(plant, t), t, dt)
        cmds.append(out.command)
        plant.step(out.command.cables_mm, out.command.slide_mm, dt)
        if t >= 6.0:  # one turn in: compare with the reference of the next tick
            a1 = w * (t + dt - 3.0)
            errs.append(np.linalg.norm(plant.state.seg_tips_mm[-1] - [20.0 * np.cos(a1), 20.0 * np.sin(a1), 168.0]))
            thetas.append(plant.state.tip_angle_deg)
    return float(np.sqrt(np.mean(np.square(errs)))), float(np.sqrt(np.mean(np.square(thetas)))), cmds


def test_cable_inverse_reduces_tracking_error_on_a_body_with_play_and_slack():
    on, th_on, cmds = _circle_rmse(IDENTIFIED)
    off, th_off, _ = _circle_rmse(replace(IDENTIFIED, cable_backlash_mm=0.0, cable_slack_mm=0.0))
    assert on < 0.75 * off
    assert th_on < th_off + 0.05
    for c in cmds:
        assert np.all(np.isfinite(c.cables_mm)) and np.all(np.abs(c.cables_mm) <= G.cable_travel_mm)
        # the inverse only adds half the play and the slack to the planned cables
        assert np.all(np.abs(c.cables_mm - cables_from_config(G, c.psi_rad)) <= 0.05 + 0.08 + 1e-9)


def test_cable_inverse_leaves_a_still_reference_without_play_offset():
    plant = PcPlant(G, PlantParams(quantise=False))
    ctrl = TipController(G, IDENTIFIED)
    ctrl.reset(np.zeros(4), 20.0)
    plant.reset(np.zeros(6), 20.0)
    for k in range(60):
        out = ctrl.update(np.array([-20.0, 30.0, 168.0]), None, _state(plant, k * 0.05), k * 0.05, 0.05)
        plant.step(out.command.cables_mm, out.command.slide_mm, 0.05)
    assert np.all(ctrl._q_dir == 0)  # the reference never moved: no play direction, no offset
    assert np.linalg.norm(plant.state.seg_tips_mm[-1] - [-20.0, 30.0, 168.0]) < 0.2


def test_paper_law_and_open_mode_send_the_planned_cables():
    for cfg in (ControllerConfig(law="paper"), ControllerConfig(mode="open")):
        plant = PcPlant(G, PLAY)
        ctrl = TipController(G, cfg)
        ctrl.reset(np.zeros(4), 20.0)
        plant.reset(np.zeros(6), 20.0)
        for k in range(40):
            ref = np.array([15.0 + 0.5 * k, 0.0, 168.0])
            out = ctrl.update(ref, np.array([10.0, 0.0, 0.0]), _state(plant, k * 0.05), k * 0.05, 0.05)
            assert np.allclose(out.command.cables_mm, cables_from_config(G, out.command.psi_rad), atol=1e-9)
            plant.step(out.command.cables_mm, out.command.slide_mm, 0.05)


def test_cable_inverse_config_is_validated():
    with pytest.raises(ConfigError):
        ControllerConfig(cable_backlash_mm=-0.1)
    with pytest.raises(ConfigError):
        ControllerConfig(slack_smoothing_mm=0.0)
