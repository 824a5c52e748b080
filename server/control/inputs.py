"""Inputs of the tick that come from outside the rig's devices: typed, timestamped values.

``BloodInput`` is the remaining blood measured on the endoscope frames (server/endoscope_stream.py,
a few Hz, off the control thread). Any thread hands the newest one to the step
(``ControlStep.submit_input``); the tick reads it once (``accept``): only the run it was measured
for takes it, and only if its frame was captured after that run started, so the blood measured
at the end of one run never stops the next.

``TargetInput`` is the live suction strategy's target (server/suction_live.py): the tick of a live
run reads the newest one once (``accept_target``); one too old, or for another run, holds the run
where it is with the pump off.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class BloodInput:
    """The blood measured on one endoscope frame, for one suction run."""

    t_s: float
    """Capture time of the measured frame, on the control loop's clock (s; time.monotonic in the console)."""
    run_id: str
    """The run it was measured for (the hub measures relative to the blood at that run's start)."""
    fraction_removed: float
    """1 - remaining/initial blood area inside the plan's region, in [0, 1]."""
    area_mm2: float
    """Blood area measured on the work plane (mm²)."""

    def __post_init__(self) -> None:
        for name in ("t_s", "fraction_removed", "area_mm2"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"BloodInput.{name} must be finite, got {getattr(self, name)!r}")
        if not 0.0 <= self.fraction_removed <= 1.0:
            raise ValueError(f"BloodInput.fraction_removed must be in [0, 1], got {self.fraction_removed!r}")


def accept(m: BloodInput | None, run_id: str | None, run_started_s: float | None) -> BloodInput | None:
    """``m`` if it belongs to the active run and was captured at or after its start, else None."""
    if m is None or run_id is None or run_started_s is None:
        return None
    if m.run_id != run_id or m.t_s < run_started_s:
        return None
    return m


TARGET_MAX_AGE_S = 0.5  # a live target older than this (its strategy stalled or died) holds the run


@dataclass(frozen=True)
class TargetInput:
    """The live suction strategy's newest answer for one run (server/suction_live.py, off the
    control thread): where the tip should go and whether the pump runs."""

    t_s: float
    """When it was computed, on the control loop's clock (s; time.monotonic in the console)."""
    run_id: str
    """The live suction run it is for."""
    target_mm: tuple[float, float, float]
    """Tip target (x, y, z) in the RCM frame (mm, +z toward the tissue)."""
    pump_on: bool
    clear: bool = False
    """The strategy measured the field clear: the run ends (done)."""
    events: tuple[tuple[int, str, str], ...] = ()
    """The strategy's latest decisions (number, kind, message), newest last; each is recorded once."""

    def __post_init__(self) -> None:
        vals = (self.t_s, *self.target_mm)
        if len(self.target_mm) != 3 or not all(math.isfinite(float(v)) for v in vals):
            raise ValueError(f"TargetInput needs a finite t_s and (x, y, z), got {self.t_s!r}, {self.target_mm!r}")


def accept_target(
    m: TargetInput | None, run_id: str | None, run_started_s: float | None, now_s: float
) -> TargetInput | None:
    """``m`` if it is for the active run, computed at or after its start and at most
    ``TARGET_MAX_AGE_S`` before ``now_s``; else None (the run holds still with the pump off)."""
    if m is None or run_id is None or run_started_s is None:
        return None
    if m.run_id != run_id or m.t_s < run_started_s or now_s - m.t_s > TARGET_MAX_AGE_S:
        return None
    return m
