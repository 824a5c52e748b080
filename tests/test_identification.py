"""Identification: recovers a randomised plant's parameters; the calibration file's format."""

import time

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import InvalidInputError
from vertip.core.identification import (
    DynamicsCalibration,
    IdentificationRecord,
    controller_setup,
    fit_dynamics,
    identification_motion,
    select_cable_preload,
    simulate_markers,
)
from vertip.core.plants.random_family import random_params
from vertip.core.types import Measurement

# stated recovery bounds (marker noise 0.3 mm per axis, 10 Hz record of the 21 s motion)
BOUNDS = {
    "lag_s": 0.015,
    "hysteresis_mm": 0.04,
    "slack_mm": 0.04,
    "radius_scale": 0.04,
    "coupling": 0.03,
    "gravity_rad": 0.015,
}
LENGTH2_BOUND_MM = 0.5
BASE_BOUND_MM = 1.0  # slide offset + proximal length change: the two move the base alike


def _record(params, seed=0, rate_hz=10.0, noise_mm=0.3):
    mo = identification_motion(G, rate_hz=rate_hz)
    cmd = IdentificationRecord(mo.t_s, mo.q_mm, mo.h_mm, ())
    times = list(mo.t_s[5:] + 0.5 / rate_hz)  # frames between commands
    truth = simulate_markers(G, params, cmd, times, step_s=0.05)
    rng = np.random.default_rng(seed)
    meas = tuple(
        Measurement(t_s=t, points_mm={k: v + rng.normal(0.0, noise_mm, 3) for k, v in p.items()})
        for t, p in zip(times, truth, strict=False)
    )
    return IdentificationRecord(mo.t_s, mo.q_mm, mo.h_mm, meas)


@pytest.mark.parametrize("seed", [3])
def test_identification_recovers_a_random_plant(seed):
    truth = random_params(seed)
    c0 = time.process_time()
    cal = fit_dynamics(G, _record(truth), step_s=0.05)
    cpu = time.process_time() - c0
    for name, bound in BOUNDS.items():
        assert abs(getattr(cal, name) - getattr(truth, name)) < bound, (name, getattr(cal, name), getattr(truth, name))
    assert abs(cal.length_delta_mm[1] - truth.length_delta_mm[1]) < LENGTH2_BOUND_MM
    base_cal = cal.length_delta_mm[0] + cal.slide_offset_mm
    assert abs(base_cal - (truth.length_delta_mm[0] + truth.slide_offset_mm)) < BASE_BOUND_MM
    assert cal.residual_rms_mm < 0.7 < cal.residual_rms_nominal_mm
    print(
        f"identification fit: {cpu:.1f} s CPU, lag {cal.lag_s:.3f} (true {truth.lag_s:.3f}) s, play "
        f"{cal.hysteresis_mm:.3f} ({truth.hysteresis_mm:.3f}) mm"
    )


def test_calibration_round_trips_and_rejects_bad_files():
    cal = DynamicsCalibration(
        radius_scale=1.05,
        length_delta_mm=(-1.0, 0.5),
        coupling=0.1,
        slack_mm=0.1,
        hysteresis_mm=0.12,
        lag_s=0.12,
        gravity_rad=0.03,
        slide_offset_mm=0.8,
        curvature_skew=0.0,
        residual_rms_mm=0.3,
        residual_rms_nominal_mm=7.0,
        n_frames=400,
        duration_s=20.0,
    )
    assert DynamicsCalibration.from_dict(cal.to_dict()) == cal
    d = cal.to_dict()
    with pytest.raises(InvalidInputError):
        DynamicsCalibration.from_dict({**d, "lag_ms": 3})
    with pytest.raises(InvalidInputError):
        DynamicsCalibration.from_dict({**d, "lag_s": float("nan")})
    bad = dict(d)
    bad.pop("hysteresis_mm")
    with pytest.raises(InvalidInputError):
        DynamicsCalibration.from_dict(bad)


def test_controller_setup_uses_the_identified_values():
    cal = DynamicsCalibration(
        radius_scale=1.1,
        length_delta_mm=(-2.0, 1.0),
        coupling=0.12,
        slack_mm=0.1,
        hysteresis_mm=0.2,
        lag_s=0.15,
        gravity_rad=0.03,
        slide_offset_mm=1.5,
        curvature_skew=0.0,
        residual_rms_mm=0.3,
        residual_rms_nominal_mm=7.0,
        n_frames=400,
        duration_s=20.0,
    )
    g, cfg = controller_setup(cal, G)
    assert g.segment_lengths_mm == (48.0, 51.0)
    assert g.cables[0].radius_mm == pytest.approx(1.1 * G.cables[0].radius_mm)
    assert g.rcm_to_base_mm == pytest.approx(G.rcm_to_base_mm + 1.5)
    assert cfg.model_lag_s == 0.15 and cfg.model_coupling == 0.12
    assert 0 < cfg.cable_backlash_mm <= 0.2 and 0 < cfg.cable_slack_mm <= 0.1


def test_calibrate_dynamics_cli_refuses_to_move_hardware_without_yes(tmp_path, capsys):
    from vertip.server.cli import main

    code = main(
        [
            "calibrate",
            "dynamics",
            "--hardware",
            "hw.toml",
            "--camera-calibration",
            "cam.json",
            "--out",
            str(tmp_path / "d.json"),
        ]
    )
    assert code == 2
    assert not (tmp_path / "d.json").exists()


def test_identification_absorbs_a_camera_offset():
    """The camera's extrinsics are off by a fraction of a millimetre on any rig (0.3 mm, 0.04 deg on
    the simulated `paper` camera): a constant lateral offset of every marker. fit_marker_offset
    recovers the plant's own values; without it radius (-0.06) and gravity sag (+0.05 rad) move."""
    truth = random_params(3)
    rec = _record(truth)
    off = np.array([0.4, -0.2, 0.0])
    shifted = tuple(
        Measurement(t_s=m.t_s, points_mm={k: v + off for k, v in m.points_mm.items()}) for m in rec.measurements
    )
    shifted_rec = IdentificationRecord(rec.t_cmd_s, rec.q_cmd_mm, rec.h_cmd_mm, shifted)
    cal = fit_dynamics(G, shifted_rec, step_s=0.05, fit_marker_offset=True)
    for name in ("radius_scale", "gravity_rad", "lag_s", "hysteresis_mm"):
        assert abs(getattr(cal, name) - getattr(truth, name)) < BOUNDS[name], (name, getattr(cal, name))
    assert cal.residual_rms_mm < 0.7


def test_preload_selection_prefers_more_preload_within_the_tie():
    """0 unless a preload beats it by min_gain; then the largest within ``tie`` of the best (slack
    is a cliff, excess preload a slope): cosserat's scores at k_task 0.25 chose 0.1, its star failed."""
    cosserat = {0.0: 5.68, 0.1: 2.522, 0.2: 2.557, 0.3: 2.643}
    assert select_cable_preload(cosserat.__getitem__) == (0.2, cosserat)
    assert select_cable_preload(cosserat.__getitem__, tie=0.0)[0] == 0.1
    assert select_cable_preload(cosserat.__getitem__, tie=0.05)[0] == 0.3
    flat = {0.0: 2.20, 0.1: 2.24, 0.2: 2.26, 0.3: 2.47}  # nothing beats none by 10 %: none, ties or not
    assert select_cable_preload(flat.__getitem__)[0] == 0.0
    small = {0.0: 2.51, 0.1: 2.44, 0.2: 2.58}
    assert select_cable_preload(small.__getitem__, candidates=tuple(small))[0] == 0.0
    assert select_cable_preload({0.1: 1.0, 0.2: 1.02}.__getitem__, candidates=(0.1, 0.2))[0] == 0.2
    with pytest.raises(InvalidInputError):
        select_cable_preload(cosserat.__getitem__, candidates=())
