"""Sweep specification (TOML) -> the list of tasks. Frozen, rejects unknown keys with their names.

[sweep]
name = "laws"
mode = "grid"          # "grid": every combination; "random": `samples` draws
samples = 24           # random only
seed = 0               # random only: the draw is reproducible
preroll_s = 3.0        # closed-loop hold at the first node before each trial

[axes]                 # each a list; a missing axis takes its default (first value)
trajectory = ["oval", "square"]        # core.trajectories names
speed = [1.0, 1.5]     # x the paper's speed: duration = paper duration / speed
law = ["improved", "paper"]
loop = ["closed", "open"]
scenario = ["paper"]   # simulated plant: ideal | paper | harsh
seed = [0, 1, 2]       # plant / camera noise seed

[gains]                # ControllerConfig fields: a list (a grid axis) or {min, max} (random only)
k_task = [0.3, 0.35]
"""

from __future__ import annotations

import itertools
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.errors import ConfigError

AXES = ("trajectory", "speed", "law", "loop", "scenario", "seed")
DEFAULTS: dict[str, Any] = {
    "trajectory": "oval",
    "speed": 1.0,
    "law": "improved",
    "loop": "closed",
    "scenario": "paper",
    "seed": 0,
}


@dataclass(frozen=True)
class SweepTask:
    """One simulated trial: everything the task function needs, nothing it must look up."""

    index: int
    trajectory: str
    speed: float
    law: str
    loop: str
    scenario: str
    seed: int
    gains: tuple[tuple[str, float], ...] = ()
    preroll_s: float = 3.0

    def params(self) -> dict[str, Any]:
        """The task's parameters as one flat row (gains prefixed ``gain_``)."""
        return {
            "index": self.index,
            "trajectory": self.trajectory,
            "speed": self.speed,
            "law": self.law,
            "loop": self.loop,
            "scenario": self.scenario,
            "seed": self.seed,
            **{f"gain_{k}": v for k, v in self.gains},
        }


@dataclass(frozen=True)
class SweepSpec:
    """A parsed sweep: grid or random mode, the axes' values and the gain values or ranges to vary."""

    name: str
    mode: str
    axes: tuple[tuple[str, tuple[Any, ...]], ...]
    gains: tuple[tuple[str, Any], ...]  # (field, tuple of values) or (field, (min, max)) for random ranges
    samples: int = 0
    seed: int = 0
    preroll_s: float = 3.0

    def tasks(self) -> list[SweepTask]:
        """Every task of the spec: the grid's product, or ``samples`` random draws seeded by ``seed``."""
        axes = dict(self.axes)
        if self.mode == "grid":
            names = list(AXES) + [g for g, _ in self.gains]
            values = [axes.get(a, (DEFAULTS[a],)) for a in AXES] + [v for _, v in self.gains]
            combos = [dict(zip(names, c, strict=False)) for c in itertools.product(*values)]
        else:
            rng = np.random.default_rng(self.seed)
            combos = []
            for _ in range(self.samples):
                c = {a: _pick(rng, axes.get(a, (DEFAULTS[a],))) for a in AXES}
                for g, v in self.gains:
                    c[g] = float(rng.uniform(*v)) if isinstance(v, _Range) else _pick(rng, v)
                combos.append(c)
        out = []
        for i, c in enumerate(combos):
            gains = tuple((g, float(c[g])) for g, _ in self.gains)
            out.append(
                SweepTask(
                    index=i,
                    trajectory=str(c["trajectory"]),
                    speed=float(c["speed"]),
                    law=str(c["law"]),
                    loop=str(c["loop"]),
                    scenario=str(c["scenario"]),
                    seed=int(c["seed"]),
                    gains=gains,
                    preroll_s=self.preroll_s,
                )
            )
        return out


class _Range(tuple):
    """(min, max) of a gain drawn uniformly in random mode."""


def _pick(rng: np.random.Generator, values: tuple) -> Any:
    return values[int(rng.integers(len(values)))]


def _check_keys(d: Mapping[str, Any], allowed, where: str) -> None:
    unknown = sorted(set(d) - set(allowed))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _axis_values(name: str, v: Any) -> tuple:
    from vertip.core.control import LAWS, MODES
    from vertip.core.plant import SCENARIOS
    from vertip.core.trajectories import TRAJECTORY_NAMES

    vals = tuple(v) if isinstance(v, list) else (v,)
    if not vals:
        raise ConfigError(f"axes.{name} is empty")
    allowed = {"trajectory": TRAJECTORY_NAMES, "law": LAWS, "loop": MODES, "scenario": SCENARIOS}.get(name)
    for x in vals:
        if allowed is not None and x not in allowed:
            raise ConfigError(f"axes.{name}: {x!r} is not one of {list(allowed)}")
        if name == "speed" and not (isinstance(x, (int, float)) and 0.1 <= x <= 10 and math.isfinite(x)):
            raise ConfigError(f"axes.speed: {x!r} must be a number in [0.1, 10] (x the paper's speed)")
        if name == "seed" and not (isinstance(x, int) and x >= 0):
            raise ConfigError(f"axes.seed: {x!r} must be an integer >= 0")
    return vals


def parse_spec(data: Mapping[str, Any]) -> SweepSpec:
    """A SweepSpec from a parsed TOML mapping. Raises ConfigError for unknown keys, a bad mode, or bad axis/gain
    values."""
    from vertip.core.control import ControllerConfig

    _check_keys(data, ("sweep", "axes", "gains"), "sweep spec")
    sw = dict(data.get("sweep", {}))
    _check_keys(sw, ("name", "mode", "samples", "seed", "preroll_s"), "[sweep]")
    mode = sw.get("mode", "grid")
    if mode not in ("grid", "random"):
        raise ConfigError(f"[sweep] mode must be 'grid' or 'random', got {mode!r}")
    samples = sw.get("samples", 0)
    if mode == "random" and not (isinstance(samples, int) and samples >= 1):
        raise ConfigError("[sweep] mode = 'random' needs samples = N (an integer >= 1)")
    axes_d = dict(data.get("axes", {}))
    _check_keys(axes_d, AXES, "[axes]")
    axes = tuple((a, _axis_values(a, axes_d[a])) for a in AXES if a in axes_d)
    gains_d = dict(data.get("gains", {}))
    gain_fields = {f.name for f in fields(ControllerConfig)} - {"mode", "law"}
    _check_keys(gains_d, gain_fields, "[gains]")
    gains: list[tuple[str, Any]] = []  # (field, values) or (field, _Range) as SweepSpec.gains
    for g, v in gains_d.items():
        if isinstance(v, Mapping):
            _check_keys(v, ("min", "max"), f"[gains] {g}")
            if mode != "random":
                raise ConfigError(f"[gains] {g}: a {{min, max}} range needs mode = 'random'; give a list for a grid")
            lo, hi = float(v["min"]), float(v["max"])
            if not lo < hi:
                raise ConfigError(f"[gains] {g}: min must be < max")
            gains.append((g, _Range((lo, hi))))
        else:
            gains.append((g, tuple(float(x) for x in (v if isinstance(v, list) else [v]))))
    spec = SweepSpec(
        name=str(sw.get("name", "sweep")),
        mode=mode,
        axes=axes,
        gains=tuple(gains),
        samples=int(samples),
        seed=int(sw.get("seed", 0)),
        preroll_s=float(sw.get("preroll_s", 3.0)),
    )
    for t in spec.tasks()[:64]:  # every gain value must make a valid controller (4xx-style message, not a crash)
        # keys checked against ControllerConfig's fields above; the constructor checks the values
        task_gains: dict[str, Any] = dict(t.gains)
        try:
            ControllerConfig(mode=t.loop, law=t.law, **task_gains)
        except Exception as exc:
            raise ConfigError(f"[gains] give an invalid controller for task {t.index}: {exc}") from None
    return spec


def load_spec(path: Path) -> SweepSpec:
    """A SweepSpec from a TOML file. Raises ConfigError for a missing file or invalid TOML or spec."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    return parse_spec(data)
