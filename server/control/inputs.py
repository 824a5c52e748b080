"""Inputs of the tick that come from outside the rig's devices: typed, timestamped values.

``BloodInput`` is the remaining blood measured on the endoscope frames (server/endoscope_stream.py,
a few Hz, off the control thread). Any thread hands the newest one to the step
(``ControlStep.submit_input``); the tick reads it once (``accept``): only the run it was measured
for takes it, and only if its frame was captured after that run started, so the blood measured
at the end of one run never stops the next.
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
