"""A randomised family of plants: ``random:SEED`` draws one PcPlant deviation set per seed.

Every deviation of :class:`~vertip.core.plant.PlantParams` is drawn independently and uniformly
from :data:`RANGES`. Each range contains the ``paper`` scenario's value and is wider than it on
both sides (where the physics allows), so the family covers robots the controller was never
tuned on: a body lag from 0.04 to 0.22 s, cable play up to 0.25 mm, cable slack up to 0.2 mm,
inter-segment coupling up to 0.18, cable radius -8 % .. +15 %, segment lengths +-3 mm, a
curvature that is up to 25 % non-uniform along each segment, gravity sag up to 0.06 rad and a
slide offset of +-2 mm. The same seed always gives the same plant (numpy's PCG64 seeded with
``[seed, 13]``).

:data:`CI_SEEDS` is the fixed set the tests and the benchmark use; any seed >= 0 works on demand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InvalidInputError
from ..plant import PlantParams, scenario_params

CI_SEEDS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)


@dataclass(frozen=True)
class Range:
    """Sampling range [low, high] of one randomised plant parameter and its ``paper`` value."""

    low: float
    high: float
    paper: float  # the ``paper`` scenario's value, for the documentation and the test


RANGES: dict[str, Range] = {
    "radius_scale": Range(0.92, 1.15, 1.05),
    "length_delta_1_mm": Range(-3.0, 3.0, -1.5),
    "length_delta_2_mm": Range(-3.0, 3.0, 1.0),
    "coupling": Range(0.0, 0.18, 0.10),
    "slack_mm": Range(0.0, 0.20, 0.10),
    "hysteresis_mm": Range(0.02, 0.25, 0.12),
    "lag_s": Range(0.04, 0.22, 0.12),
    "gravity_rad": Range(0.0, 0.06, 0.03),
    "slide_offset_mm": Range(-2.0, 2.0, 0.8),
    "curvature_skew": Range(-0.25, 0.25, 0.0),
}


def random_params(seed: int) -> PlantParams:
    """The plant of ``random:SEED``."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InvalidInputError(f"random plant seed must be an int >= 0, got {seed!r}")
    rng = np.random.default_rng([int(seed), 13])
    v = {name: float(rng.uniform(r.low, r.high)) for name, r in RANGES.items()}
    return PlantParams(
        radius_scale=v["radius_scale"],
        length_delta_mm=(v["length_delta_1_mm"], v["length_delta_2_mm"]),
        coupling=v["coupling"],
        slack_mm=v["slack_mm"],
        hysteresis_mm=v["hysteresis_mm"],
        lag_s=v["lag_s"],
        gravity_rad=v["gravity_rad"],
        slide_offset_mm=v["slide_offset_mm"],
        curvature_skew=v["curvature_skew"],
    )


def paper_values() -> dict[str, float]:
    """The ``paper`` scenario in the RANGES' names (checked against scenario_params by the tests)."""
    p = scenario_params("paper")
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
