"""Evaluation sweeps: `vertip sweep SPEC.toml` over laws, gains, plants, seeds, trajectories and speeds."""

from .runner import SweepResult, run_local, run_ray, run_serial
from .spec import SweepSpec, SweepTask, load_spec, parse_spec
from .tasks import TIMING_COLUMNS, run_task, simulate_trial

__all__ = [
    "SweepResult",
    "SweepSpec",
    "SweepTask",
    "TIMING_COLUMNS",
    "load_spec",
    "parse_spec",
    "run_local",
    "run_ray",
    "run_serial",
    "run_task",
    "simulate_trial",
]
