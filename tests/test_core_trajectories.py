"""Trajectory library and metrics."""

import math

import numpy as np
import pytest

from vertip.core.config import RobotGeometry
from vertip.core.errors import InvalidInputError
from vertip.core.ik import ik_vertical
from vertip.core.metrics import PAPER_TABLE_I, rmse_table
from vertip.core.trajectories import (
    TRAJECTORY_NAMES,
    make_trajectory,
    pen_path,
    resample_constant_speed,
    trajectory_from_csv,
    trajectory_from_points,
)

G = RobotGeometry()


@pytest.mark.parametrize("name", TRAJECTORY_NAMES)
def test_every_trajectory_reachable_and_timed(name):
    tr = make_trajectory(name, G, duration_s=20.0, rate_hz=20.0)
    assert len(tr.t_s) == 401 and tr.t_s[-1] == pytest.approx(20.0)
    assert np.all(ik_vertical(G, tr.points_mm, project=False).reachable)
    assert np.all(np.isfinite(tr.points_mm))


@pytest.mark.parametrize("name", ["oval", "heart", "star", "spiral"])
def test_constant_speed_along_arc(name):
    tr = make_trajectory(name, G, duration_s=30.0, rate_hz=20.0)
    step = np.linalg.norm(np.diff(tr.points_mm, axis=0), axis=1)
    expected = tr.length_mm / 30.0 / 20.0
    # chords of a smooth curve at ~1 mm spacing are within a few % of the arc steps
    assert np.median(step) == pytest.approx(expected, rel=0.03)
    assert step.min() > 0.7 * expected


def test_spiral_rises_three_turns_and_shapes_have_paper_sizes():
    sp = make_trajectory("spiral", G)
    assert sp.points_mm[0, 2] - sp.points_mm[:, 2].min() == pytest.approx(6 * math.pi, rel=1e-3)
    oval = make_trajectory("oval", G).points_mm
    assert np.ptp(oval[:, 0]) == pytest.approx(70, abs=0.1) and np.ptp(oval[:, 1]) == pytest.approx(80, abs=0.1)
    sq = make_trajectory("square", G).points_mm
    assert np.allclose(np.abs(sq[:, 0]) + np.abs(sq[:, 1]), 20.0, atol=1e-6)


def test_polytechnic_is_one_continuous_path():
    p = pen_path("polytechnic")
    assert np.max(np.linalg.norm(np.diff(p, axis=0), axis=1)) < 20.0
    assert np.ptp(p[:, 0]) > 80
    with pytest.raises(InvalidInputError, match="no stroke"):
        pen_path("xyz!")


def test_custom_paths_and_csv():
    tr = trajectory_from_points([[0, 0, 170], [10, 0, 170]], duration_s=1.0, rate_hz=10)
    assert np.allclose(tr.points_mm[:, 0], np.linspace(0, 10, 11))
    csv = "x,y\n0,0\n0,10\n10,10\n"
    tc = trajectory_from_csv(csv, duration_s=2.0, rate_hz=10, z_mm=165.0)
    assert tc.points_mm[-1].tolist() == [10.0, 10.0, 165.0] and len(tc.t_s) == 21
    with pytest.raises(InvalidInputError, match="line 3"):
        trajectory_from_csv("x,y\n0,0\nfoo,1\n", duration_s=1, z_mm=170)
    with pytest.raises(InvalidInputError, match="z_mm"):
        trajectory_from_csv("0,0\n1,1\n", duration_s=1)
    with pytest.raises(InvalidInputError, match="unknown trajectory"):
        make_trajectory("circle", G)
    with pytest.raises(InvalidInputError, match="duration"):
        resample_constant_speed(np.zeros((2, 3)) + [[0, 0, 0], [1, 0, 0]], duration_s=-1, rate_hz=20)


def test_rmse_formula_hand_computed():
    d = np.zeros((2, 2, 3))
    c = np.zeros((2, 2, 3))
    c[0, 0] = [3.0, 0, 0]  # trial 1: x errors 3, 0 -> mean sq 4.5
    c[1, 1] = [1.0, 0, 0]  # trial 2: x errors 0, 1 -> mean sq 0.5
    th = np.array([[2.0, 0.0], [0.0, 0.0]])
    r = rmse_table(d, c, th)
    assert r["x_mm"] == pytest.approx(math.sqrt((4.5 + 0.5) / 2))
    assert r["y_mm"] == 0.0 and r["norm_mm"] == pytest.approx(r["x_mm"])
    assert r["theta_deg"] == pytest.approx(math.sqrt((2.0 + 0.0) / 2))
    t1 = PAPER_TABLE_I["oval"]
    assert math.sqrt(t1["x_mm"] ** 2 + t1["y_mm"] ** 2 + t1["z_mm"] ** 2) == pytest.approx(t1["norm_mm"], abs=1e-3)
    with pytest.raises(InvalidInputError):
        rmse_table(d, c[:1], th)
