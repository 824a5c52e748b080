"""Scenario registry: one place that turns a scenario name into a plant.

Names: ``ideal``, ``paper``, ``harsh`` (PCC plant with deviations, core/plant.py), ``cosserat``
(Cosserat rod, core/plants/cosserat.py) and ``random:SEED`` (core/plants/random_family.py).
Everything that accepts a scenario name (the sim rig, `vertip serve/run --scenario`, the
benchmarks, `vertip calibrate dynamics`) resolves it here; nothing else knows which plant runs.
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import RobotGeometry
from ..errors import InvalidInputError
from ..plant import PcPlant, Plant, PlantParams, scenario_params
from .cosserat import CosseratPlant, RodParams
from .random_family import random_params

FIXED_SCENARIOS: tuple[str, ...] = ("ideal", "paper", "harsh", "cosserat")
RANDOM_PREFIX = "random:"


@dataclass(frozen=True)
class Scenario:
    """A parsed scenario name (see ``parse_scenario``): plant kind, camera profile and random seed."""

    name: str  # as given, normalised ("random:7")
    kind: str  # "pcc" | "cosserat"
    camera: str  # camera/calibration-error profile of drivers/sim: "ideal" | "paper" | "harsh"
    seed: int | None = None  # random:SEED only


def parse_scenario(name: str) -> Scenario:
    """Validate a scenario name; raises InvalidInputError naming the choices."""
    if not isinstance(name, str):
        raise InvalidInputError(f"scenario must be a string, got {name!r}")
    n = name.strip().lower()
    if n in ("ideal", "paper", "harsh"):
        return Scenario(n, "pcc", n)
    if n == "cosserat":
        return Scenario(n, "cosserat", "paper")
    if n.startswith(RANDOM_PREFIX):
        tail = n[len(RANDOM_PREFIX) :]
        if tail.isdigit():
            seed = int(tail)
            return Scenario(f"{RANDOM_PREFIX}{seed}", "pcc", "paper", seed)
    raise InvalidInputError(
        f"unknown scenario {name!r}; choose one of {FIXED_SCENARIOS} or random:SEED (SEED an integer >= 0)"
    )


def plant_params(name: str) -> PlantParams | RodParams:
    """Parameters of the scenario's plant: RodParams for cosserat, else PlantParams (random:SEED sampled).

    Raises InvalidInputError on an unknown scenario name."""
    s = parse_scenario(name)
    if s.kind == "cosserat":
        return RodParams()
    if s.seed is not None:
        return random_params(s.seed)
    return scenario_params(s.name)


def make_plant(geometry: RobotGeometry, name: str, params: PlantParams | RodParams | None = None) -> Plant:
    """The plant of scenario ``name`` (``params`` overrides the scenario's parameters)."""
    s = parse_scenario(name)
    p = params if params is not None else plant_params(name)
    if isinstance(p, RodParams):
        return CosseratPlant(geometry, p)
    if s.kind == "cosserat" and params is None:
        raise InvalidInputError("internal: cosserat scenario without RodParams")
    return PcPlant(geometry, p)
