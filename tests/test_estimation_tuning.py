"""Estimator tuning: the process noise follows the measured camera frame rate."""

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.estimation import EstimatorConfig, TipEstimator
from vertip.core.types import Measurement


def _nozzle(tip, direction):
    o1, o2 = G.markers.nozzle_offsets_mm
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    tip = np.asarray(tip, float)
    return {"seg1_tip": tip - 50 * d, "seg2_tip": tip, "tip_marker_1": tip + o1 * d, "tip_marker_2": tip + o2 * d}


def _theta_of(est, pts):
    return est.update(Measurement(t_s=0.0, points_mm=pts), 0.0).tip_angle_deg


@pytest.mark.parametrize("fps", [20.0, 60.0, 90.0])
def test_process_noise_follows_the_measured_frame_rate(fps):
    est = TipEstimator(G)
    assert est.accel_sigma_mm_s2() == pytest.approx(22.0 / 0.05)  # before two frames: the paper's 20 fps
    pts = _nozzle([0.0, 0.0, 150.0], [0.0, 0.0, 1.0])
    t = 0.0
    for i in range(200):
        t += 1.0 / fps if i % 50 else 0.5  # every 50th frame after a half-second gap (not an interval)
        est.update(Measurement(t_s=t, points_mm=pts), t)
        est.update(None, t + 0.004)  # ticks without a frame do not count
    assert est.frame_dt_s == pytest.approx(1.0 / fps, rel=1e-6)
    assert est.accel_sigma_mm_s2() == pytest.approx(22.0 * fps, rel=1e-6)


def test_a_configured_process_noise_is_used_as_is():
    est = TipEstimator(G, config=EstimatorConfig(accel_sigma_mm_s2=400.0))
    pts = _nozzle([0.0, 0.0, 150.0], [0.0, 0.0, 1.0])
    for i in range(10):
        est.update(Measurement(t_s=i / 60, points_mm=pts), i / 60)
    assert est.accel_sigma_mm_s2() == 400.0


def test_at_60_fps_the_estimate_follows_a_corner_closer_than_a_fixed_20_fps_tuning():
    """A 90-degree corner at 48 mm/s (the fast star's speed), noiseless 60 fps frames: the adaptive
    filter's worst lag behind the true point after the corner is smaller than with the old fixed 400."""

    def worst(cfg):
        est = TipEstimator(G, config=cfg)
        worst_mm = 0.0
        for i in range(120):
            t = i / 60.0
            s = 48.0 * t
            p = np.array([min(s, 24.0), max(0.0, s - 24.0), 150.0])  # along x, then along y
            est.update(Measurement(t_s=t, points_mm=_nozzle(p, [0.0, 0.0, 1.0])), t)
            out = est.update(None, t)
            if t > 0.5:
                worst_mm = max(worst_mm, float(np.linalg.norm(out.seg_tips_mm[1] - p)))
        return worst_mm

    adaptive, fixed = worst(EstimatorConfig()), worst(EstimatorConfig(accel_sigma_mm_s2=400.0))
    assert adaptive < 0.75 * fixed, (adaptive, fixed)
