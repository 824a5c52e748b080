"""Verticalised IK: exactness, workspace, projection reports, Algorithm 1 reference."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import RobotGeometry
from vertip.core.errors import InvalidInputError, UnreachableError
from vertip.core.ik import PointIK, ik_vertical, plane_reach_mm, vertical_psi, wrap_angle
from vertip.core.ik_paper import PointCloudLibrary, algorithm1
from vertip.core.kinematics import forward

G = RobotGeometry()


def test_default_workspace_radius_is_closed_form():
    reach = plane_reach_mm(G, G.work_plane_z_mm)
    assert reach.rho_min_mm == 0.0
    assert reach.rho_max_mm == pytest.approx(2 * 50 * (1 - math.cos(math.pi / 2)) / (math.pi / 2))  # 63.66 mm
    ring = plane_reach_mm(G, 140.0)  # too close to the RCM: h >= 0 forbids small bends
    assert ring.rho_min_mm > 30 and ring.rho_max_mm == pytest.approx(reach.rho_max_mm)
    assert plane_reach_mm(G, 260.0).empty


@settings(max_examples=80, deadline=None)
@given(st.floats(0, 1.57), st.floats(-math.pi, math.pi), st.floats(0, 80))
def test_fk_of_ik_is_exact_and_vertical(theta, phi1, h):
    target = forward(G, vertical_psi(theta, phi1), h).tip_mm
    r = ik_vertical(G, target, project=False)
    assert bool(r.reachable)
    pose = forward(G, r.psi_rad, r.h_mm)
    assert np.linalg.norm(pose.tip_mm - target) < 1e-9
    assert np.allclose(pose.tip_rotation, np.eye(3), atol=1e-12)
    assert float(pose.tip_angle_deg) < 1e-9
    single = PointIK(G).solve(*target)
    assert np.linalg.norm(forward(G, np.array(single[:4]), single[4]).tip_mm - target) < 1e-9


def test_strategy_24_25_holds_including_phi_zero():
    r = ik_vertical(G, [[20.0, 0.0, 170.0], [0.0, 20.0, 170.0], [-20.0, 0.0, 170.0]], project=False)
    th1, ph1, th2, ph2 = r.psi_rad.T
    assert np.allclose(th1, th2)
    assert np.allclose(np.cos(ph2 - ph1), -1.0)  # opposite bending planes, also at phi1 = 0
    assert np.all((ph2 > -math.pi) & (ph2 <= math.pi))
    assert wrap_angle(-math.pi) == pytest.approx(math.pi)


def test_unequal_segments_stay_vertical_and_exact():
    g = G.replace(segment_lengths_mm=(60.0, 35.0))
    target = np.array([[25.0, -10.0, 170.0], [0.0, 0.0, 150.0]])
    r = ik_vertical(g, target, project=False)
    pose = forward(g, r.psi_rad, r.h_mm)
    assert np.allclose(pose.tip_mm, target, atol=1e-9)
    assert np.allclose(pose.tip_rotation, np.eye(3), atol=1e-12)


def test_unreachable_targets_are_projected_and_reported_when_asked():
    targets = np.array([[10.0, 0.0, 170.0], [80.0, 0.0, 170.0], [0.0, 0.0, 100.0]])
    r = ik_vertical(G, targets, project=True)
    assert r.reachable.tolist() == [True, False, False]
    assert r.projection_mm[1] == pytest.approx(80 - 63.662, abs=1e-3)
    assert r.projection_mm[2] == pytest.approx(50.0, abs=1e-3)  # nearest: h = 0 with no bend
    rep = r.report()
    assert rep["n_unreachable"] == 2 and rep["unreachable_indices"] == [1, 2]
    assert np.allclose(forward(G, r.psi_rad, r.h_mm).tip_mm, r.tip_mm, atol=1e-9)  # projected tips are real


def test_unreachable_targets_are_refused_by_default_naming_each_point():
    targets = np.array([[10.0, 0.0, 170.0], [80.0, 0.0, 170.0], [0.0, 0.0, 100.0]])
    with pytest.raises(UnreachableError) as info:
        ik_vertical(G, targets)
    err = info.value
    assert err.indices == ((1,), (2,))
    assert err.points_mm == ((80.0, 0.0, 170.0), (0.0, 0.0, 100.0))
    msg = str(err)
    assert "2 target(s)" in msg and "project=True" in msg
    assert "#1 (80.0, 0.0, 170.0) mm: radius 80.00 mm > 63.66 mm" in msg
    assert "#2 (0.0, 0.0, 100.0) mm: needs slide h -50.00 mm outside [0.0, 80.0] mm" in msg
    assert bool(ik_vertical(G, targets[:1]).reachable)  # a reachable target is solved as before


@pytest.mark.parametrize("bad, msg", [([1.0, 2.0], "shape"), ([np.nan, 0.0, 170.0], "NaN")])
def test_ik_bad_input(bad, msg):
    with pytest.raises(InvalidInputError, match=msg):
        ik_vertical(G, bad)


def test_algorithm1_reference_is_close_but_not_exact():
    lib = PointCloudLibrary.generate(G, n_points=40_000, seed=1)
    t = np.linspace(0, 2 * np.pi, 60)
    path = np.column_stack([30 * np.cos(t), 30 * np.sin(t), np.full(60, 170.0)])
    res = algorithm1(G, lib, path)
    err = np.linalg.norm(forward(G, res.psi_rad, res.h_mm).tip_mm - path, axis=1)
    assert err.max() < 3.0  # library spacing + smoothing
    assert err.mean() > 1e-3  # it is an approximation, unlike ik_vertical
    # nearest, not farthest: every chosen point is within a few mm in XY
    assert np.all(np.linalg.norm(res.pseudo_path_mm[:, :2] - path[:, :2], axis=1) < 3.0)
