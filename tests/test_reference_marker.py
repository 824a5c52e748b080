"""The fixed reference marker (#13): its layout config, the correction of the camera calibration's
bias (core/reference.py) on synthetic measurements and on the product's step, dropouts, and a rig
without a reference (tracked as before, reported as "no reference marker")."""

from types import SimpleNamespace

import numpy as np
import pytest
from control_harness import StepRig

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import ConfigError
from vertip.core.markers import REFERENCE, MarkerLayout, layout_from_dict, layout_to_dict
from vertip.core.reference import NO_REFERENCE, ReferenceConfig, ReferenceCorrection, reference_status
from vertip.core.tracking import MarkerTracker
from vertip.core.types import D435_640x480, Measurement
from vertip.drivers.hwconfig import RealSenseConfig, build
from vertip.drivers.sim import make_sim_rig
from vertip.server.pipeline import default_pipeline, make_tracker
from vertip.server.states import Request

REF = np.asarray(G.markers.reference.position_mm)
TIP = np.array([3.0, -4.0, 168.0])
BIAS = np.array([0.05, -0.2, -0.3])  # a calibration's translation error, the size of the `paper` scenario's


def _frames(corr, n, *, t0=0.0, bias=BIAS, with_ref=True, seed=0, fps=20.0):
    """Feed ``n`` frames of a still tip and the reference, both seen ``bias`` off (plus 0.1 mm noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        pts = {"seg2_tip": TIP + bias + rng.normal(0, 0.1, 3)}
        if with_ref:
            pts[REFERENCE] = REF + bias + rng.normal(0, 0.1, 3)
        out.append(corr.apply(Measurement(t_s=t0 + i / fps, points_mm=pts)))
    return out


def test_the_correction_removes_a_constant_camera_offset():
    corr = ReferenceCorrection(REF)
    out = _frames(corr, 200)  # 10 s
    late = np.array([m.points_mm["seg2_tip"] for m in out[-60:]])
    assert np.linalg.norm(late.mean(axis=0) - TIP) < 0.04  # was 0.36 mm off
    assert np.allclose(corr.offset_mm, BIAS, atol=0.04)
    assert corr.status.state == "tracking" and corr.status.frames == 200


def test_the_correction_disabled_leaves_the_offset():
    corr = ReferenceCorrection(REF)
    corr.enabled = False
    late = np.array([m.points_mm["seg2_tip"] for m in _frames(corr, 200)[-60:]])
    assert np.linalg.norm(late.mean(axis=0) - TIP) > 0.3


def test_the_correction_never_jumps():
    c = ReferenceConfig()
    corr = ReferenceCorrection(REF, c)
    big = np.array([1.5, -1.0, 2.0])  # a large (3 mm) but credible bias, seen from the first frame on
    offs = [np.array(corr.offset_mm)]
    for i in range(200):
        _frames(corr, 1, t0=i / 20.0, bias=big, seed=i)
        offs.append(corr.offset_mm)
    steps = np.linalg.norm(np.diff(offs, axis=0), axis=1)
    assert steps.max() <= c.max_rate_mm_s / 20.0 + 1e-9  # rate-limited, first sight included
    assert np.allclose(offs[-1], big, atol=0.05)  # and it gets there (3 mm at 0.5 mm/s: 6 s)


def test_a_dropout_of_the_reference_holds_the_last_correction():
    corr = ReferenceCorrection(REF)
    _frames(corr, 200)
    held = corr.offset_mm
    out = _frames(corr, 40, t0=10.0, with_ref=False, seed=1)  # 2 s without the bead
    assert corr.status.state == "held"
    assert np.array_equal(corr.offset_mm, held)
    tip = np.array([m.points_mm["seg2_tip"] for m in out])
    assert np.linalg.norm(tip.mean(axis=0) - TIP) < 0.06  # still corrected
    _frames(corr, 1, t0=12.0, seed=2)
    step = np.linalg.norm(corr.offset_mm - held)
    assert corr.status.state == "tracking" and step <= ReferenceConfig().max_rate_mm_s / 20.0 + 1e-9  # back: no jump


def test_outliers_are_refused_and_counted():
    corr = ReferenceCorrection(REF)
    _frames(corr, 100)
    held = corr.offset_mm
    far = Measurement(t_s=5.0, points_mm={REFERENCE: REF + (9.0, 0.0, 0.0), "seg2_tip": TIP})
    corr.apply(far)  # beyond max_offset_mm: a moved bead or a wrong calibration
    assert corr.status.state == "refused"
    corr.apply(Measurement(t_s=5.05, points_mm={REFERENCE: REF + BIAS + (2.5, 0.0, 0.0)}))  # one frame off
    assert corr.status.state == "held" and corr.status.outliers == 2
    assert np.allclose(corr.offset_mm, held, atol=1e-3)


def test_a_frame_without_a_usable_time_is_corrected_but_not_filtered():
    corr = ReferenceCorrection(REF)
    _frames(corr, 100)
    held = corr.offset_mm
    m = corr.apply(Measurement(t_s=float("nan"), points_mm={REFERENCE: REF + BIAS + 0.3, "seg2_tip": TIP}))
    assert np.array_equal(corr.offset_mm, held) and np.allclose(m.points_mm["seg2_tip"], TIP - held)
    assert corr.status.last_seen_t_s == pytest.approx(99 / 20.0)  # its time never enters (nor the status's JSON)
    _frames(corr, 1, t0=5.0)
    assert corr.status.state == "tracking" and np.all(np.isfinite(corr.offset_mm))


@pytest.mark.parametrize(
    "reference, key",
    [
        ({"position_mm": [1.0, 2.0]}, "markers.reference.position_mm"),
        ({"position_mm": [1.0, 2.0, float("nan")]}, "markers.reference.position_mm[2]"),
        ({"radius_mm": 0.0}, "markers.reference.radius_mm"),
        ({"group": "blue"}, "markers.reference.group"),  # shares a robot marker's colour group
        ({"hsv_lo": [100, 110, 50], "hsv_hi": [110, 255, 255]}, "markers.reference.hsv_lo"),  # blue's hues
        ({"hsv_lo": [30, 110, 50], "hsv_hi": [20, 255, 255]}, "markers.reference.hsv_hi"),  # empty band
        ({"hsv_hi": [190, 255, 255]}, "markers.reference.hsv_hi[0]"),  # OpenCV hue is 0..180
        ({"colour": "yellow"}, "geometry.markers.reference.colour"),
        ("yes", "geometry.markers.reference"),
    ],
)
def test_the_layout_refuses_a_bad_reference_naming_the_key(reference, key):
    with pytest.raises(ConfigError) as info:
        layout_from_dict({"reference": reference})
    assert info.value.key == key


def test_a_layout_without_a_reference_is_the_four_markers_as_before():
    layout = layout_from_dict({"reference": None})
    assert layout.reference is None and layout.specs == MarkerLayout().specs
    assert sorted(layout.spec_dict()) == sorted(["seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2"])
    assert layout_from_dict(layout_to_dict(layout)) == layout
    assert layout_from_dict(layout_to_dict(G.markers)) == G.markers  # the default one, reference included
    # the simulator paints none, the tracker finds the four robot markers, as before the reference
    g = G.replace(markers=layout)
    rig = make_sim_rig(g, scenario="ideal", seed=0, clock=lambda: 1.0, with_endoscope=False)
    rig.open_all()
    frame = rig.camera.latest()
    assert sorted(MarkerTracker(rig.true_camera_to_rcm, specs=G.markers.spec_dict()).track(frame).points_mm) == sorted(
        ["seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2"]
    )
    pipe = default_pipeline(g, rig)
    assert pipe.tracker.status.state == NO_REFERENCE
    plain = MarkerTracker(rig.camera_to_rcm, specs=g.markers.spec_dict()).track(frame)
    seen = pipe.tracker.track(frame)
    assert all(np.array_equal(seen.points_mm[n], plain.points_mm[n]) for n in plain.points_mm)


def test_a_hardware_rig_without_the_reference_says_so():
    assert build(RealSenseConfig, {}, "camera").reference_marker is False  # today's rigs: none
    with pytest.raises(ConfigError):  # a typo is refused, not read as "no reference"
        build(RealSenseConfig, {"reference_markers": True}, "camera")
    rig = SimpleNamespace(camera=SimpleNamespace(intrinsics=D435_640x480), camera_to_rcm=np.eye(4))
    rig.reference_marker = False  # HardwareRig's default: [camera] reference_marker = false
    pipe = default_pipeline(G, rig)
    assert pipe.tracker.reference_tracker is None and pipe.tracker.correction is None
    assert reference_status(pipe.tracker)["state"] == NO_REFERENCE
    rig.reference_marker = True
    assert REFERENCE in default_pipeline(G, rig).tracker.reference_tracker.specs


def _biases_mm(tmp_path, geometry) -> tuple[float, float, dict]:
    """On the product's step (`paper` scenario: its camera calibration is 0.3 mm / 0.04 deg off) during
    a 12 s oval: |mean(camera's tip - true tip)|, |mean(true tip - reference)| (mm), and the status."""
    s = StepRig(tmp_path, scenario="paper", geometry=geometry)
    s.to_ready()
    s.tick(60)  # the correction settles while the robot stands (2 s time constant)
    s.loop.submit(Request.RUN, s.run_spec(duration_s=12.0))
    seen, err = [], []
    while s.loop.state.value in ("READY", "RUNNING") and len(s.records) < 2000:
        rec = s.tick()
        if rec.run is not None and rec.run.phase == "track":
            true = s.rig.ground_truth()["tip_mm"]
            seen.append(np.asarray(rec.tip_mm, float) - true)
            err.append(true - np.asarray(rec.desired_tip_mm, float))
        elif err:
            break
    assert len(err) > 200
    bias = [float(np.linalg.norm(np.mean(v, axis=0))) for v in (seen, err)]
    return bias[0], bias[1], s.loop.snapshot["reference_marker"]


def test_on_the_product_step_the_true_tip_loses_the_calibration_bias(tmp_path):
    seen, err, status = _biases_mm(tmp_path / "a", G)
    seen0, err0, status0 = _biases_mm(tmp_path / "b", G.replace(markers=layout_from_dict({"reference": None})))
    assert status["state"] == "tracking" and status["frames"] > 60  # 5 looks a second
    assert status0["state"] == NO_REFERENCE
    assert seen0 > 0.25  # the calibration's bias (0.36 mm here), invisible to the loop
    assert seen < 0.12  # what stays (0.05): the rotation over the tip's ~105 mm from the bead, and noise
    assert err0 - err > 0.2  # and the true tip follows the reference that much closer (0.56 -> 0.24 mm)


class _Clock:
    t = 1.0

    def __call__(self) -> float:
        return self.t


def test_the_bead_is_looked_at_5_times_a_second_and_the_robot_markers_are_as_they_were():
    """The bead has a tracker of its own, run every 0.2 s of frame time: the robot's tracker is the one of a
    rig without a bead (to the bit), and every frame is corrected with the offset in use."""
    clock = _Clock()
    rig = make_sim_rig(G, scenario="paper", seed=3, clock=clock, with_endoscope=False)
    rig.open_all()
    tracker = make_tracker(G, rig)
    robot_only = MarkerTracker(rig.camera_to_rcm, specs=dict(G.markers.specs))
    beads = []
    for _ in range(60):  # 3 s of 20 fps frames
        clock.t += 0.05
        frame = rig.camera.latest()
        plain = robot_only.track(frame)
        raw = tracker.tracker.track(frame)
        assert set(raw.points_mm) == set(plain.points_mm)
        assert all(np.array_equal(raw.points_mm[n], plain.points_mm[n]) for n in plain.points_mm)
        out = tracker.refer(frame, raw)
        off = tracker.correction.offset_mm
        assert all(np.allclose(out.points_mm[n], plain.points_mm[n] - off) for n in plain.points_mm)
        if REFERENCE in out.points_mm:
            beads.append(out.points_mm[REFERENCE])
    assert 14 <= tracker.looks <= 15 and len(beads) == tracker.looks  # a dropped frame may shift one
    assert np.linalg.norm(np.mean(beads[-5:], axis=0) - REF) < 0.2  # corrected: the bead where it is
