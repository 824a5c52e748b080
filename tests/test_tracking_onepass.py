"""One labelling pass per frame (core/tracking.py): same measurements as the legacy per-group
labelling, and stacked boxes never leak components into each other."""

import numpy as np

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config
from vertip.core.tracking import MarkerTracker, _label_boxes
from vertip.drivers.sim import make_sim_rig
from vertip.server.commands.bench_baselines import LegacyMarkerTracker


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_same_measurements_as_legacy_labelling_through_motion_occlusion_and_loss():
    clock = Clock()
    rig = make_sim_rig(G, scenario="harsh", seed=4, clock=clock, with_endoscope=False)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 3.0
    new = MarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    old = LegacyMarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    rng = np.random.default_rng(7)
    seen, last = 0, -1
    for k in range(60):
        if k % 12 == 0:  # jumps far enough to leave the ROI: full-frame search in both
            r = ik_vertical(G, [rng.uniform(-40, 40), rng.uniform(-40, 40), rng.uniform(150, 180)], project=True)
            rig.actuators.write_displacements(cables_from_config(G, r.psi_rad))
            rig.slide.move_to(float(r.h_mm), 50.0)
        if k in (20, 40):
            rig.faults.occlude("tip_marker_1" if k == 20 else "seg2_tip", 0.3)
        clock.t += 0.05
        frame = rig.camera.latest()
        if frame.seq == last:
            continue
        last = frame.seq
        a, b = new.track(frame), old.track(frame)
        assert set(a.points_mm) == set(b.points_mm)
        for n in a.points_mm:
            assert np.allclose(a.points_mm[n], b.points_mm[n], rtol=0, atol=1e-9)
            assert np.allclose(a.pixel_uv[n], b.pixel_uv[n], rtol=0, atol=1e-9)
        seen += len(a.points_mm)
    assert seen > 150 and new.partial_rejects == old.partial_rejects


def test_stacked_boxes_keep_their_own_components():
    a = np.zeros((4, 5), np.uint8)
    a[3, :] = 255  # touches the bottom edge of its box ...
    b = np.zeros((3, 3), np.uint8)
    b[0, 0] = b[0, 2] = 255  # ... and these the top edge of the next one
    out = _label_boxes([(10, 20, a), None, (100, 200, b)])
    assert out[1] is None
    x, y, labels, stats, cents, ids = out[0]
    assert (x, y) == (10, 20) and len(ids) == 1 and stats[0, 4] == 5 and stats[0, 1] == 3
    assert np.array_equal(labels == ids[0], a > 0) and np.allclose(cents[0], (2.0, 3.0))
    x, y, labels, stats, cents, ids = out[2]
    assert (x, y) == (100, 200) and len(ids) == 2 and list(stats[:, 4]) == [1, 1]
    assert list(stats[:, 1]) == [0, 0] and np.allclose(cents[:, 1], 0.0)
    assert [tuple(np.argwhere(labels == i)[0]) for i in ids] == [(0, 0), (0, 2)]
    assert _label_boxes([None, None]) == [None, None]
