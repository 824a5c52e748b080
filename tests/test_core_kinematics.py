"""PCC kinematics: round trips, derivatives against finite differences, paper special cases."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core import kinematics as K
from vertip.core.config import RobotGeometry, paper_routing
from vertip.core.errors import ConfigError, InvalidInputError

G = RobotGeometry()
G60 = G.replace(cables=paper_routing(distal_offset_rad=math.pi / 3))
theta = st.floats(0.0, math.pi / 2)
phi = st.floats(-math.pi, math.pi)
psi_st = st.tuples(theta, phi, theta, phi).map(np.array)


def _fd(f, x, eps=1e-6):
    cols = []
    for i in range(len(x)):
        d = np.zeros(len(x))
        d[i] = eps
        cols.append((f(x + d) - f(x - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_exact_position_is_smooth_and_finite_at_zero_bend():
    p0 = K.segment_position(50.0, 0.0, 0.7)
    assert np.allclose(p0, [0, 0, 50.0], atol=0)
    t = np.array([1e-12, 1e-8, 1e-5, 1e-3])
    p = K.segment_position(50.0, t, 0.0)
    # (1 - cos t)/t ~ t/2 and sin t/t ~ 1 - t^2/6 without cancellation
    assert np.allclose(p[:, 0], 50.0 * (t / 2 - t**3 / 24), rtol=1e-12)
    assert np.allclose(p[:, 2], 50.0 * (1 - t**2 / 6), rtol=1e-14)


def test_exact_matches_eq3_away_from_zero():
    t, f = 1.1, -0.4
    p = K.segment_position(50.0, t, f)
    ref = 50.0 / t * np.array([(1 - math.cos(t)) * math.cos(f), (1 - math.cos(t)) * math.sin(f), math.sin(t)])
    assert np.allclose(p, ref, atol=1e-12)


def test_taylor_error_bounded_as_paper_claims():
    t = np.linspace(0, math.pi / 2, 200)
    err = np.linalg.norm(K.segment_position(50.0, t, 0.3, "taylor") - K.segment_position(50.0, t, 0.3), axis=-1)
    assert err[0] == 0.0
    assert err.max() < 0.2  # mm at theta_max = pi/2 on a 50 mm segment (0.147 mm): small, as Fig. S1 says
    assert err.max() > 0.1  # but it is an approximation: the two models differ


@settings(max_examples=60, deadline=None)
@given(psi_st)
def test_segment_inverse_round_trip(psi):
    p = K.segment_position(50.0, psi[0], psi[1])
    th, ph = K.segment_config_from_position(p)
    assert th == pytest.approx(psi[0], abs=1e-9)
    if psi[0] > 1e-6:
        assert math.cos(ph - psi[1]) == pytest.approx(1.0, abs=1e-9)


@settings(max_examples=60, deadline=None)
@given(psi_st)
def test_rotation_is_so3_and_tangent_matches_arc(psi):
    r = K.segment_rotation(psi[0], psi[1])
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)
    # the arc's tangent at its tip is d p / d s: the third column
    t = K.segment_position_jacobian(50.0, psi[0], psi[1])[:, 0]
    if psi[0] > 1e-3:
        ds = (
            K.segment_position(50.0 * (1 + 1e-7), psi[0] * (1 + 1e-7), psi[1])
            - K.segment_position(50.0, psi[0], psi[1])
        ) / (50e-7)
        assert np.allclose(ds, r[:, 2], atol=1e-5)
    assert t.shape == (3,)


@settings(max_examples=40, deadline=None)
@given(psi_st)
def test_tip_jacobians_match_finite_differences(psi):
    psi = psi + np.array([1e-4, 0, 1e-4, 0])  # keep theta > eps so central differences stay in the domain
    j = K.tip_jacobians(G, psi)
    jfd = _fd(lambda x: K.forward(G, x).seg_tips_mm, psi)
    assert np.allclose(j, jfd, atol=2e-6)


@settings(max_examples=40, deadline=None)
@given(psi_st, st.tuples(*[st.floats(-1, 1)] * 4).map(np.array))
def test_velocity_recursion_matches_finite_differences(psi, psi_dot):
    if min(psi[0], psi[2]) < 1e-3:
        psi = psi + np.array([1e-3, 0, 1e-3, 0])
    v, w = K.tip_velocity(G, psi, psi_dot, h_dot_mm_s=0.5)
    eps = 1e-6
    a = K.forward(G, psi + eps * psi_dot, 0.5 * eps)
    b = K.forward(G, psi - eps * psi_dot, -0.5 * eps)
    assert np.allclose(v, (a.tip_mm - b.tip_mm) / (2 * eps), atol=1e-5)
    r = K.forward(G, psi).tip_rotation
    wm = ((a.tip_rotation - b.tip_rotation) / (2 * eps)) @ r.T
    assert np.allclose(w, [wm[2, 1], wm[0, 2], wm[1, 0]], atol=1e-6)


def test_paper_eq18_is_the_normal_part_of_the_angular_velocity():
    th, ph, thd, phd = 0.8, 0.4, 0.3, -0.7
    _, w = K.segment_velocity(50.0, th, ph, thd, phd)
    w18 = K.tangent_angular_velocity_paper(th, ph, thd, phd)
    t = K.segment_rotation(th, ph)[:, 2]
    assert np.allclose(w - np.dot(w, t) * t, w18, atol=1e-12)
    assert not np.allclose(w, w18)  # (18) drops the twist-rate part along T


@settings(max_examples=60, deadline=None)
@given(psi_st)
def test_cables_round_trip_any_routing(psi):
    for g in (G, G60):
        q = K.cables_from_config(g, psi)
        back = K.config_from_cables(g, q)
        assert np.allclose(K.forward(g, back).seg_tips_mm, K.forward(g, psi).seg_tips_mm, atol=1e-9)


def test_eq6_clockwise_numbering_and_eqs_10_11():
    th, ph = 0.9, 0.35
    q = K.cables_from_config(G, [th, ph, 0.0, 0.0])
    r = 3.15
    expected = [-th * r * math.cos(ph + i * 2 * math.pi / 3) for i in range(3)]
    assert np.allclose(q[:3], expected, atol=1e-12)
    assert abs(sum(q[:3])) < 1e-12  # sum of L_k,i displacements is zero (6)
    t, p = K.config_from_cables_paper(q[:3], r)
    assert t == pytest.approx(th) and p == pytest.approx(ph)
    # the "fixed" cos(phi - sigma_i) would mirror the robot: cable 2 differs
    mirrored = -th * r * math.cos(ph - 2 * math.pi / 3)
    assert abs(q[1] - mirrored) > 0.1


def test_actuation_jacobian_is_paper_A_structure_and_fd():
    psi = np.array([0.7, 0.2, 0.4, -1.3])
    j = K.actuation_jacobian(G, psi)
    j1 = j[:3, :2]
    assert np.allclose(j[:3, 2:], 0)  # proximal cables do not see segment 2
    assert np.allclose(j[3:, :2], j1)  # distal cables pass through segment 1 at the same angles: A = [[I,0],[I,I]]
    jfd = _fd(lambda x: K.cables_from_config(G, x), psi)
    assert np.allclose(j, jfd, atol=1e-7)
    # eq. (8) column 2 = r theta sin(phi + (i-1) xi)
    assert np.allclose(j1[:, 1], [3.15 * 0.7 * math.sin(0.2 + i * 2 * math.pi / 3) for i in range(3)])
    j60 = K.actuation_jacobian(G60, psi)
    assert not np.allclose(j60[3:, :2], j1)
    assert np.allclose(j60, _fd(lambda x: K.cables_from_config(G60, x), psi), atol=1e-7)


def test_transform_is_homogeneous():
    pose = K.forward(G, [0.5, 0.1, 0.5, 0.1 - math.pi], 12.0)
    h = pose.transform()
    assert np.allclose(h[3], [0, 0, 0, 1]) and np.allclose(h[:3, 3], pose.tip_mm)
    assert pose.base_z_mm == pytest.approx(62.0)


@pytest.mark.parametrize(
    "bad, msg",
    [
        ([0.1, 0.2, 0.3], "shape"),
        ([np.nan, 0, 0, 0], "NaN"),
        ([-0.1, 0, 0, 0], ">= 0"),
    ],
)
def test_bad_psi_rejected_with_message(bad, msg):
    with pytest.raises(InvalidInputError, match=msg):
        K.forward(G, bad)


def test_bad_geometry_rejected():
    with pytest.raises(ConfigError, match="unknown key"):
        RobotGeometry.from_dict({"segment_length": 50})
    with pytest.raises(ConfigError, match="finite"):
        RobotGeometry(theta_max_rad=float("nan"))
    with pytest.raises(ConfigError, match="rank"):
        RobotGeometry(cables=paper_routing()[:3])
    with pytest.raises(ConfigError, match="slide_max_mm"):
        RobotGeometry(slide_min_mm=10, slide_max_mm=5)
    assert RobotGeometry.from_dict(G60.to_dict()) == G60
