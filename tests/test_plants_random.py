"""Randomised plant family random:SEED, the scenario registry and the curvature skew."""

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.errors import InvalidInputError
from vertip.core.kinematics import cables_from_config, forward
from vertip.core.plant import PcPlant, PlantParams
from vertip.core.plants.cosserat import CosseratPlant
from vertip.core.plants.random_family import CI_SEEDS, RANGES, paper_values, random_params
from vertip.core.plants.registry import make_plant, parse_scenario


def _vals(p: PlantParams) -> dict:
    return {
        "radius_scale": p.radius_scale,
        "length_delta_1_mm": p.length_delta_mm[0],
        "length_delta_2_mm": p.length_delta_mm[1],
        "coupling": p.coupling,
        "slack_mm": p.slack_mm,
        "hysteresis_mm": p.hysteresis_mm,
        "lag_s": p.lag_s,
        "gravity_rad": p.gravity_rad,
        "slide_offset_mm": p.slide_offset_mm,
        "curvature_skew": p.curvature_skew,
    }


def test_ranges_are_wider_than_paper_and_documented_values_match():
    pv = paper_values()
    for name, r in RANGES.items():
        assert r.paper == pytest.approx(pv[name])
        assert r.low <= r.paper <= r.high
        assert r.high - r.low > 0
    assert RANGES["lag_s"].low < pv["lag_s"] < RANGES["lag_s"].high
    assert RANGES["hysteresis_mm"].high >= 2 * pv["hysteresis_mm"]


def test_same_seed_same_plant_and_draws_stay_in_range():
    assert len(CI_SEEDS) >= 8
    assert random_params(5) == random_params(5)
    draws = [_vals(random_params(s)) for s in range(40)]
    assert draws[0] != draws[1]
    for d in draws:
        for name, r in RANGES.items():
            assert r.low <= d[name] <= r.high
    lags = [d["lag_s"] for d in draws]
    assert max(lags) - min(lags) > 0.1  # the family really spreads


def test_registry_resolves_every_scenario_name():
    assert parse_scenario("random:7").seed == 7
    assert parse_scenario("Cosserat").name == "cosserat"
    assert isinstance(make_plant(G, "cosserat"), CosseratPlant)
    assert make_plant(G, "random:3").params == random_params(3)
    for bad in ("random:", "random:-1", "random:x", "rigid", ""):
        with pytest.raises(InvalidInputError):
            parse_scenario(bad)


def test_sim_rig_accepts_the_new_scenarios():
    from vertip.drivers.sim import make_sim_rig

    t = [0.0]
    for name in ("cosserat", "random:2"):
        rig = make_sim_rig(G, scenario=name, clock=lambda: t[0], with_endoscope=False)
        rig.open_all()
        t[0] += 0.2
        assert rig.camera.latest() is not None
        assert rig.scenario == name
        assert rig.world.plant.state.backbone_mm.shape[1] == 3


def test_curvature_skew_moves_the_tip_but_keeps_its_orientation():
    psi = np.array([0.8, 0.5, 0.6, -2.2])
    q = cables_from_config(G, psi)
    flat = PcPlant(G, PlantParams(quantise=False)).reset(q, 5.0)
    skew = PcPlant(G, PlantParams(quantise=False, curvature_skew=0.25)).reset(q, 5.0)
    assert np.allclose(skew.tip_rotation, flat.tip_rotation, atol=1e-12)
    assert np.linalg.norm(skew.seg_tips_mm[1] - flat.seg_tips_mm[1]) > 1.0
    tiny = PcPlant(G, PlantParams(quantise=False, curvature_skew=1e-12)).reset(q, 5.0)
    assert np.allclose(tiny.seg_tips_mm, forward(G, psi, 5.0).seg_tips_mm, atol=1e-9)
