"""The tick's cheaper forms (issue 13 part 3) compute what the plain numpy forms do.

The default law's task Jacobian, the command guard, u-coordinates and the measured configuration
run on plain floats; the online map's condition check and inverse run once per map update (with a
Frobenius bound before any SVD): each is held here to the reference (array) form it replaced, on
many configurations.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.control import ControllerConfig, OnlineModel, TipController, clamp_command
from vertip.core.control.model import _inverse_if_cond_le, measured_config, psi_to_u, u_to_psi
from vertip.core.errors import InvalidInputError
from vertip.core.kinematics import cables_from_config, forward


def _jacobian_reference(ctrl: TipController, u: np.ndarray, h: float, u_meas: np.ndarray):
    """The numpy form the tick used before (forward differences over a stacked batch)."""
    eps = 1e-5
    y = ctrl._task(np.vstack([u, u + eps * np.eye(4), u_meas]), h)
    j = np.zeros((5, 5))
    j[:, :4] = ((y[1:5] - y[0]) / eps).T
    j[2, 4] = 1.0
    return j, y[5, 3:5]


def test_task_jacobian_is_the_numpy_form_bit_for_bit():
    ctrl = TipController(G, ControllerConfig())
    rng = np.random.default_rng(3)
    for _ in range(200):
        u = rng.uniform(-1.2, 1.2, 4)
        u_meas = u + rng.normal(0, 0.05, 4)
        h = float(rng.uniform(G.slide_min_mm, G.slide_max_mm))
        j, t = ctrl._task_jacobian(u, h, u_meas)
        j_ref, t_ref = _jacobian_reference(ctrl, u, h, u_meas)
        assert np.array_equal(j, j_ref)
        assert np.array_equal(t, t_ref)
    j0, _ = ctrl._task_jacobian(np.zeros(4), 20.0, np.zeros(4))  # straight robot: finite
    assert np.isfinite(j0).all()


def test_condition_check_decides_as_numpy_cond():
    rng = np.random.default_rng(5)
    cases = [np.eye(4), np.zeros((4, 4)), np.diag([1.0, 1.0, 1.0, 0.05]), np.diag([1, 1, 1, 1 / 10.5])]
    cases += [np.eye(4) + rng.normal(0, s, (4, 4)) for s in (0.01, 0.1, 0.3, 0.6, 1.0) for _ in range(40)]
    decided = []
    for m in cases:
        want = bool(np.linalg.cond(m) <= 10)
        assert (_inverse_if_cond_le(m, 10.0) is not None) == want
        decided.append(want)
    assert any(decided) and not all(decided)  # both branches were exercised


def test_cached_inverse_follows_every_map_update():
    """invert runs twice a tick on one map; the cache must never serve a stale map."""
    rng = np.random.default_rng(11)
    model, ref = OnlineModel(0.9, 0.01), OnlineModel(0.9, 0.01)
    conds = []
    for k in range(120):
        u_cmd = rng.uniform(-1, 1, 4)
        u_meas = 1.1 * u_cmd + rng.normal(0, 0.01, 4)
        if 40 <= k < 80:  # an ill-conditioned stretch: invert must stop inverting, then resume
            u_meas[1] = 0.01 * u_cmd[1]
        for mdl in (model, ref):
            mdl.update(u_cmd, u_meas, 1.0)
        u_d = rng.uniform(-1, 1, 4)
        m, b = ref.theta[:4].T, ref.theta[4]
        conds.append(np.linalg.cond(m))
        ok = ref.n >= 20 and np.isfinite(m).all() and np.linalg.cond(m) <= 10
        want = np.linalg.solve(m, u_d - b) if ok else u_d
        for _ in range(2):
            got = model.invert(u_d)
            assert (got is u_d) == (not ok)
            np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    assert max(conds[20:]) > 10 and conds[-1] < 10  # both decisions came up after the start


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_clamp_command_cables_are_eq_6(seed):
    rng = np.random.default_rng(seed)
    for _ in range(100):
        psi = rng.uniform([0, -4, 0, -4], [1.5, 4, 1.5, 4])
        cmd = clamp_command(G, psi, 20.0)
        if "cable_travel" not in cmd.clamped:
            np.testing.assert_allclose(cmd.cables_mm, cables_from_config(G, cmd.psi_rad), rtol=0, atol=1e-12)
        other = G.replace(cables=tuple(replace(c, radius_mm=1.2 * c.radius_mm) for c in G.cables))
        cmd_o = clamp_command(other, psi, 20.0)  # another geometry object: its own basis
        if "cable_travel" not in cmd_o.clamped:
            np.testing.assert_allclose(cmd_o.cables_mm, cables_from_config(other, cmd_o.psi_rad), rtol=0, atol=1e-12)


class _ArrayForm(np.ndarray):
    """An ndarray the float fast paths do not take (they check ``type(x) is np.ndarray``)."""


def test_float_forms_are_the_array_forms():
    """psi_to_u / u_to_psi / clamp_command / measured_config in floats against their array forms,
    over bends beyond theta_max, negative bends, phi far outside (-pi, pi] and the cable travel."""
    rng = np.random.default_rng(7)
    clamps = set()
    short = G.replace(cable_travel_mm=6.0)  # so that some bends run out of cable
    for k in range(400):
        g = short if k % 2 else G
        psi = rng.uniform([-0.5, -9, -0.5, -9], [2.0, 9, 2.0, 9])
        np.testing.assert_allclose(psi_to_u(psi), psi_to_u(psi[None])[0], rtol=0, atol=1e-15)
        u = psi_to_u(psi)
        np.testing.assert_allclose(u_to_psi(u), u_to_psi(u[None])[0], rtol=0, atol=1e-15)
        h = float(rng.uniform(G.slide_min_mm - 5, G.slide_max_mm + 5))
        fast, ref = clamp_command(g, psi, h), clamp_command(g, psi.view(_ArrayForm), h)
        assert fast.clamped == ref.clamped and fast.slide_mm == ref.slide_mm
        np.testing.assert_allclose(fast.psi_rad, ref.psi_rad, rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.cables_mm, ref.cables_mm, rtol=0, atol=1e-12)
        clamps.update(fast.clamped)
        ok = np.array([rng.uniform(0, 1.4), rng.uniform(-3, 3), rng.uniform(0, 1.4), rng.uniform(-3, 3)])
        tips = np.asarray(forward(G, ok, h).seg_tips_mm, float)
        np.testing.assert_allclose(
            measured_config(G, tips, h), measured_config(G, tips.view(_ArrayForm), h), rtol=0, atol=1e-12
        )
    assert {"theta_max", "cable_travel", "slide_travel"} <= clamps  # every guard branch came up
    psi_inf = np.array([1.0, np.inf, 0.5, 0.0])
    with np.errstate(invalid="ignore"):
        assert np.isnan(psi_to_u(psi_inf)[:2]).all()  # as numpy: NaN, not a math domain error
    with pytest.raises(InvalidInputError):
        clamp_command(G, psi_inf, 20.0)
