"""Cosserat-rod plant: PCC in its exact limit, closed-form cantilever, physics effects, speed."""

import math
import time

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import InvalidInputError
from vertip.core.kinematics import cables_from_config
from vertip.core.plant import PcPlant, PlantParams
from vertip.core.plants.cosserat import CosseratPlant, RodParams

# PCC is exact for straight tendons on a weightless, frictionless, inextensible body with rigid
# tendons (the tendon moment is then the same at every s of a segment)
PCC_LIMIT = RodParams(
    gravity_mm_s2=0.0, friction_mu=0.0, axial_stiffness_scale=1e6, cable_ea_n=1e8, viscosity_mpa_s=0.0, quantise=False
)
PCC_LIMIT_TOL_MM = 0.01
CANTILEVER_TOL = 0.02  # relative, small-deflection Euler-Bernoulli + Timoshenko shear


def _ei_ea():
    e = G.youngs_modulus_mpa
    ro, ri = G.body_outer_radius_mm, G.body_inner_radius_mm
    return e * math.pi / 4 * (ro**4 - ri**4), e * math.pi * (ro**2 - ri**2)


@pytest.mark.parametrize("psi", [(0.6, 0.4, 0.5, -2.0), (1.2, -2.0, 1.2, 1.14), (0.3, 2.5, 0.9, 0.3)])
def test_matches_pcc_in_its_exact_limit(psi):
    q = cables_from_config(G, np.array(psi))
    pcc = PcPlant(G, PlantParams(quantise=False)).reset(q, 10.0)
    rod = CosseratPlant(G, PCC_LIMIT).reset(q, 10.0)
    assert np.abs(rod.seg_tips_mm - pcc.seg_tips_mm).max() < PCC_LIMIT_TOL_MM
    assert np.abs(rod.tip_rotation - pcc.tip_rotation).max() < 1e-3
    assert np.allclose(rod.psi_true, pcc.psi_true, atol=1e-3)


def test_realistic_rod_is_not_pcc():
    """The default rod (weight, friction, compliant tendons and body) misses the PCC tip by mm."""
    q = cables_from_config(G, np.array([0.8, 0.4, 0.8, 0.4 + math.pi]))
    pcc = PcPlant(G, PlantParams(quantise=False)).reset(q, 10.0)
    rod = CosseratPlant(G, RodParams(quantise=False)).reset(q, 10.0)
    assert np.linalg.norm(rod.seg_tips_mm[1] - pcc.seg_tips_mm[1]) > 1.0


def test_cantilever_under_a_tip_load_matches_closed_form():
    """Tendons released (slack), no weight: a transverse tip force F bends the 100 mm rod by
    F L^3 / (3 E I) + F L / (k G A) (small deflection); an axial pull stretches it by F L / (E A)."""
    ei, ea = _ei_ea()
    length = sum(G.segment_lengths_mm)
    f = 1e-3  # N: small deflection (about 1.3 mm)
    p = RodParams(
        gravity_mm_s2=0.0,
        friction_mu=0.0,
        tip_force_n=(f, 0.0, 0.0),
        viscosity_mpa_s=0.0,
        axial_stiffness_scale=1.0,
        elements_per_segment=16,
        quantise=False,
        pretension_n=0.0,
    )
    rod = CosseratPlant(G, p)
    s = rod.reset(np.full(6, 3.0), 0.0)  # every cable released by 3 mm
    assert np.all(rod.tensions_n == 0.0)
    g_mod = G.youngs_modulus_mpa / 3.0
    area = ea / G.youngs_modulus_mpa
    expected = f * length**3 / (3 * ei) + f * length / (5 / 6 * g_mod * area)
    assert s.seg_tips_mm[1][0] == pytest.approx(expected, rel=CANTILEVER_TOL)
    pull = 0.5
    rod2 = CosseratPlant(
        G,
        RodParams(
            gravity_mm_s2=0.0,
            friction_mu=0.0,
            tip_force_n=(0.0, 0.0, pull),
            viscosity_mpa_s=0.0,
            axial_stiffness_scale=1.0,
            quantise=False,
            pretension_n=0.0,
        ),
    )
    s2 = rod2.reset(np.full(6, 3.0), 0.0)
    assert s2.seg_tips_mm[1][2] - (G.rcm_to_base_mm + length) == pytest.approx(pull * length / ea, rel=CANTILEVER_TOL)


def test_gravity_pulls_the_hanging_body_toward_the_vertical():
    q = cables_from_config(G, np.array([0.9, 0.0, 0.0, 0.0]))
    light = CosseratPlant(G, RodParams(gravity_mm_s2=0.0, quantise=False)).reset(q, 0.0)
    heavy = CosseratPlant(G, RodParams(quantise=False)).reset(q, 0.0)
    # the taut tendons carry most of the weight; the proximal segment still sags back, by about 2 deg
    assert heavy.psi_true[0] < light.psi_true[0] - 0.02


def test_tendon_friction_makes_curvature_decay_and_hysteresis():
    q = cables_from_config(G, np.array([0.9, 0.0, 0.0, 0.0]))
    rod = CosseratPlant(G, RodParams(gravity_mm_s2=0.0, quantise=False, viscosity_mpa_s=0.0))
    rod.reset(np.zeros(6), 0.0)
    for k in range(1, 21):  # pull in slowly
        rod.step(q * k / 20, 0.0, 0.025)
    kappa = np.hypot(rod._u[:, 0], rod._u[:, 1])[: rod.params.elements_per_segment]
    assert kappa[0] > 1.05 * kappa[-1]  # less tension distally: curvature decays along segment 1
    from_below = rod.state.seg_tips_mm[1].copy()
    for _k in range(20):  # overshoot, come back to the same goal
        rod.step(q * 1.3, 0.0, 0.025)
    for _k in range(20):
        rod.step(q, 0.0, 0.025)
    from_above = rod.state.seg_tips_mm[1]
    assert np.linalg.norm(from_above - from_below) > 0.2  # friction: the path matters
    frictionless = CosseratPlant(G, RodParams(gravity_mm_s2=0.0, quantise=False, viscosity_mpa_s=0.0, friction_mu=0.0))
    frictionless.reset(np.zeros(6), 0.0)
    a = frictionless.step(q, 0.0, 0.025).seg_tips_mm[1].copy()
    frictionless.step(q * 1.3, 0.0, 0.025)
    b = frictionless.step(q, 0.0, 0.025).seg_tips_mm[1]
    assert np.linalg.norm(a - b) < 0.02


def test_viscoelastic_response_lags_a_step():
    q = cables_from_config(G, np.array([0.6, 0.3, 0.4, 0.3 + math.pi]))
    final = CosseratPlant(G, RodParams(quantise=False)).reset(q, 0.0).seg_tips_mm[1]
    rod = CosseratPlant(G, RodParams(quantise=False))
    start = rod.reset(np.zeros(6), 0.0).seg_tips_mm[1]
    d0 = np.linalg.norm(final - start)
    after_one = np.linalg.norm(rod.step(q, 0.0, 0.025).seg_tips_mm[1] - final)
    for _ in range(120):
        s = rod.step(q, 0.0, 0.025)
    assert after_one > 0.3 * d0  # rate-dependent: not there after 25 ms
    assert np.linalg.norm(s.seg_tips_mm[1] - final) < 0.1 * d0  # creeps to the static solution


def test_warm_started_steps_are_real_time_and_converged():
    """Two iterations per 25 ms step stay within 0.01 mm of an 8-iteration solve; CPU per step is
    printed (about 4 ms on the shared 2-core dev machine) and bounded loosely for CI."""
    psi = np.array([0.4, 0.4, 0.3, -2.0])
    fast, ref = CosseratPlant(G), CosseratPlant(G, RodParams(iterations=8))
    cpu = []
    for k in range(40):
        q = cables_from_config(G, psi * (1 + 0.5 * math.sin(2 * math.pi * k * 0.025)))
        c = time.process_time()
        a = fast.step(q, 10.0, 0.025)
        cpu.append(time.process_time() - c)
        b = ref.step(q, 10.0, 0.025)
    assert np.linalg.norm(a.seg_tips_mm[1] - b.seg_tips_mm[1]) < 0.01
    print(f"cosserat step cpu: median {np.median(cpu) * 1e3:.2f} ms")
    assert np.median(cpu) < 0.02  # < 20 ms per 25 ms of simulated time


def test_inputs_are_checked():
    rod = CosseratPlant(G)
    with pytest.raises(InvalidInputError):
        rod.step(np.full(6, np.nan), 0.0, 0.025)
    with pytest.raises(InvalidInputError):
        rod.step(np.zeros(6), 0.0, -1.0)
    with pytest.raises(InvalidInputError):
        RodParams(cable_ea_n=0.0)
