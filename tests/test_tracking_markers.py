"""Tracker on rendered frames, camera calibration from the ChArUco board, estimator bridging."""

import numpy as np
import pytest

from vertip.core.calibration import calibrate_camera_to_rcm, pose_error
from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import InvalidInputError
from vertip.core.estimation import TipEstimator
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config
from vertip.core.tracking import MarkerTracker, tip_angle_from_markers_deg
from vertip.core.trajectories import make_trajectory
from vertip.core.types import Measurement
from vertip.drivers.sim import make_sim_rig
from vertip.drivers.sim.render import default_board_to_rcm
from vertip.server.commands.bench_tracking import run_trial


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _rig(scenario="paper", seed=0):
    clock = Clock()
    rig = make_sim_rig(G, scenario=scenario, seed=seed, clock=clock, with_endoscope=False)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 1.0
    return rig, clock


def test_tracker_recovers_marker_positions_within_noise():
    rig, clock = _rig()
    tracker = MarkerTracker(rig.true_camera_to_rcm)
    rng = np.random.default_rng(5)
    errs, theta_err = [], []
    for _ in range(12):
        p = [rng.uniform(-35, 35), rng.uniform(-35, 35), rng.uniform(155, 175)]
        r = ik_vertical(G, p, project=True)
        rig.actuators.write_displacements(cables_from_config(G, r.psi_rad))
        rig.slide.move_to(float(r.h_mm), 50.0)
        clock.t += 2.0
        frame = rig.camera.latest()
        truth = rig.world.snapshots[frame.seq]
        m = tracker.track(frame)
        assert len(m.points_mm) >= 3
        assert "reference" in m.points_mm  # the mount's bead, where the layout puts it
        where = {**truth.markers_mm, "reference": np.asarray(G.markers.reference.position_mm)}
        for name, pt in m.points_mm.items():
            errs.append(np.linalg.norm(pt - where[name]))
            assert m.pixel_uv[name].shape == (2,)
        if "tip_marker_1" in m.points_mm and "tip_marker_2" in m.points_mm:
            theta_err.append(
                tip_angle_from_markers_deg(m.points_mm["tip_marker_1"], m.points_mm["tip_marker_2"])
                - truth.tip_angle_deg
            )
    errs = np.array(errs)
    assert np.max(errs) < 2.0  # the paper's +-2 mm
    assert np.median(errs) < 0.5
    assert np.sqrt(np.mean(np.square(theta_err))) < 2.5


def test_tracker_rejects_bad_calibration_matrix():
    with pytest.raises(InvalidInputError):
        MarkerTracker(np.full((4, 4), np.nan))
    with pytest.raises(InvalidInputError):
        MarkerTracker(np.diag([2.0, 1, 1, 1]))


def test_theta_formula():
    assert tip_angle_from_markers_deg([0, 0, 0], [0, 0, 10]) == pytest.approx(0.0)
    assert tip_angle_from_markers_deg([0, 0, 0], [10, 0, 10]) == pytest.approx(45.0)


def test_calibration_recovers_known_camera_pose():
    rig, clock = _rig()
    images = []
    for _ in range(3):
        clock.t += 0.1
        images.append(rig.camera.latest().color_rgb)
    res = calibrate_camera_to_rcm(images, rig.camera.intrinsics, default_board_to_rcm())
    dt_mm, dr_deg = pose_error(res.camera_to_rcm, rig.true_camera_to_rcm)
    assert dt_mm < 1.5 and dr_deg < 0.3
    assert res.reprojection_rms_px < 0.5 and res.n_corners >= 12
    assert set(res.report()) >= {"reprojection_rms_px", "n_images", "n_corners"}


def test_calibration_without_board_is_an_error():
    blank = np.zeros((480, 640, 3), np.uint8)
    with pytest.raises(InvalidInputError):
        calibrate_camera_to_rcm([blank], rig_intr(), default_board_to_rcm())


def rig_intr():
    from vertip.core.types import D435_640x480

    return D435_640x480


def test_estimator_bridges_half_second_occlusion_of_every_marker():
    traj = make_trajectory("oval", G, duration_s=10.0)
    occl = tuple((m, 4.0, 0.5) for m in ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2"))
    r = run_trial(traj, seed=0, occlusions=occl, preroll_s=1.0)
    t = np.arange(len(traj.points_mm)) / traj.rate_hz
    window = (t >= 4.0) & (t <= 4.6)
    err = np.linalg.norm(r["cam_tip"] - r["gt_tip"], axis=1)
    assert np.max(err[window]) < 2.5  # ~12 mm travelled blind at 24 mm/s; the estimate stays on the tip
    assert np.max(err[t > 5.0]) < 2.5
    gt_err = np.linalg.norm(r["gt_tip"] - traj.points_mm, axis=1)
    assert np.max(gt_err[window]) < 3.0  # and the robot keeps tracking through it
    assert "hold" in r["degraded"] and "pause" not in r["degraded"]


def test_estimator_ages_gating_and_nan():
    est = TipEstimator(G)
    pts = {
        "seg1_tip": np.array([0, 0, 100.0]),
        "seg2_tip": np.array([0, 0, 150.0]),
        "tip_marker_1": np.array([0, 0, 161.0]),
        "tip_marker_2": np.array([0, 0, 177.0]),
    }
    s = est.update(Measurement(t_s=0.0, points_mm=pts), 0.0)
    assert s.valid and s.tip_angle_deg == pytest.approx(0.0, abs=1e-9)
    bad = dict(pts, seg2_tip=np.array([np.nan, 0, 0]))
    s = est.update(Measurement(t_s=0.05, points_mm=bad), 0.05)
    assert np.all(np.isfinite(s.seg_tips_mm))
    # seg2_tip not measured but recovered from the nozzle markers: position right, age grows
    assert np.allclose(s.seg_tips_mm[1], [0, 0, 150.0], atol=0.5)
    assert s.marker_age_s["seg2_tip"] == pytest.approx(0.05)
    s = est.update(None, 1.0)
    assert s.marker_age_s["seg1_tip"] == pytest.approx(1.0 - 0.05)
    # a wild jump while tracking is gated out
    far = dict(pts, seg1_tip=np.array([60.0, 0, 100.0]))
    est.update(Measurement(t_s=1.05, points_mm=pts), 1.05)
    s = est.update(Measurement(t_s=1.1, points_mm=far), 1.1)
    assert np.linalg.norm(s.seg_tips_mm[0] - [0, 0, 100.0]) < 1.0 and est.rejected >= 1


def test_estimator_direction_is_the_nozzle_line_fit():
    """tip_direction: the line through seg2_tip and both blue markers (offsets 0, o1, o2): exact on a
    straight nozzle, 0.6x the two-marker direction's noise, the two markers' own without seg2_tip."""
    o1, o2 = G.markers.nozzle_offsets_mm
    axis = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    tip = np.array([5.0, -3.0, 150.0])
    truth = {"seg1_tip": np.array([0, 0, 100.0]), "seg2_tip": tip}
    truth |= {"tip_marker_1": tip + o1 * axis, "tip_marker_2": tip + o2 * axis}
    s = TipEstimator(G).update(Measurement(t_s=0.0, points_mm=truth), 0.0)
    assert np.allclose(s.tip_direction, axis, atol=1e-12)
    assert s.tip_angle_deg == pytest.approx(np.degrees(np.arctan2(np.hypot(axis[0], axis[1]), axis[2])), abs=1e-9)
    rng = np.random.default_rng(4)
    err_fit, err_two = [], []
    for _ in range(400):
        noisy = {k: v + rng.normal(0.0, 0.5, 3) for k, v in truth.items()}
        d = TipEstimator(G).update(Measurement(t_s=0.0, points_mm=noisy), 0.0).tip_direction
        two = noisy["tip_marker_2"] - noisy["tip_marker_1"]
        err_fit.append(np.linalg.norm(d - axis))
        err_two.append(np.linalg.norm(two / np.linalg.norm(two) - axis))
    ratio = np.sqrt(np.mean(np.square(err_fit)) / np.mean(np.square(err_two)))
    assert 0.5 < ratio < 0.7  # sqrt(lever^2 of 2 markers / spread^2 of 3) = 0.59 for (0, 11, 27)
    noisy = {k: v + rng.normal(0.0, 0.5, 3) for k, v in truth.items() if k != "seg2_tip"}
    d = TipEstimator(G).update(Measurement(t_s=0.0, points_mm=noisy), 0.0).tip_direction
    two = noisy["tip_marker_2"] - noisy["tip_marker_1"]  # seg2_tip unseen: only its pseudo-measurement
    assert np.allclose(d, two / np.linalg.norm(two), atol=1e-9)


def test_tracker_never_returns_non_finite_points():
    """Bad intrinsics (an unconfigured stream) or NaN depth give no measurement, never a NaN point."""
    import dataclasses

    rig, clock = _rig()
    tracker = MarkerTracker(rig.true_camera_to_rcm)
    frame = rig.camera.latest()
    assert len(tracker.track(frame).points_mm) >= 3
    bad_k = dataclasses.replace(frame.intrinsics, fx=0.0, fy=0.0)
    assert MarkerTracker(rig.true_camera_to_rcm).track(dataclasses.replace(frame, intrinsics=bad_k)).points_mm == {}
    nan_depth = dataclasses.replace(frame, depth_mm=np.full_like(frame.depth_mm, np.nan))
    m = MarkerTracker(rig.true_camera_to_rcm).track(nan_depth)
    assert all(np.all(np.isfinite(p)) for p in m.points_mm.values())
