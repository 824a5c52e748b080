"""After a suction run (completed or aborted): what the operator is shown and the report keeps.

Built from the measured blood (BloodMonitor, a few Hz) sampled with the tip and the pump state;
no simulator ground truth. Immersion needs the liquid surface, which a monocular endoscope does
not see: it is estimated from the measured area and the planned initial height (the liquid
volume ``A0 h0`` falls with the removed fraction; ``h = V / A``), so it is an estimate and is
labelled as such.

RCM frame, +z toward the tissue: the tissue is at ``work_plane_z_mm``; a tip at z is under a
surface at ``work_plane_z_mm - h`` when ``z > work_plane_z_mm - h`` and above the tissue when
``z < work_plane_z_mm``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from vertip.core.errors import InvalidInputError
from vertip.core.suction.level import ML_MIN_TO_MM3_S

CLEAR_FRACTION = 0.98


@dataclass(frozen=True)
class SuctionSample:
    """One measurement during a run."""

    t_s: float  # since the run started (s)
    area_mm2: float  # blood measured (work plane)
    fraction_removed: float  # 1 - area / area at the run's start, in [0, 1]
    tip_z_mm: float | None  # measured tip z (RCM), None if unknown
    pump_on: bool


@dataclass(frozen=True)
class SuctionSummary:
    """The post-run report from measured blood: areas mm^2, times s, volumes ml; immersion is an estimate."""

    status: str  # done | aborted | fault | running
    reason: str
    time_s: float  # run time (s)
    initial_area_mm2: float | None
    final_area_mm2: float | None
    removed_fraction: float | None  # at the last measurement
    time_to_clear_s: float | None  # first measurement with >= 98 % removed
    removed_volume_ml: float | None  # estimate: A0 h0 x removed fraction
    aspirated_ml: float  # flow x pump-on time (what the pump drew, blood or air)
    pump_on_s: float
    immersion_fraction: float | None  # of pump-on samples with the tip under the estimated surface, above tissue
    air_exposure_s: float  # pump-on time with the tip above the estimated surface
    samples: int
    removed_over_time: tuple[tuple[float, float], ...] = field(default=())  # (t_s, fraction removed)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict: finite floats rounded to 4 places, the removed curve as [t_s, fraction] pairs."""
        d = {k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v) for k, v in self.__dict__.items()}
        d["removed_over_time"] = [[round(t, 3), round(f, 4)] for t, f in self.removed_over_time]
        d["immersion_is_estimate"] = True
        return d


def summarize(
    samples: list[SuctionSample] | tuple[SuctionSample, ...],
    *,
    status: str,
    reason: str,
    time_s: float,
    flow_ml_min: float,
    initial_height_mm: float,
    work_plane_z_mm: float,
) -> SuctionSummary:
    """The summary of one run from its samples (in time order)."""
    for name, v in (
        ("time_s", time_s),
        ("flow_ml_min", flow_ml_min),
        ("initial_height_mm", initial_height_mm),
        ("work_plane_z_mm", work_plane_z_mm),
    ):
        if not math.isfinite(float(v)):
            raise InvalidInputError(f"{name} must be finite, got {v!r}")
    s = sorted(samples, key=lambda x: x.t_s)
    pump_on_s = air_s = 0.0
    immersed = counted = 0
    a0 = s[0].area_mm2 if s else None
    for i, x in enumerate(s):
        dt = (s[i + 1].t_s - x.t_s) if i + 1 < len(s) else 0.0
        if not x.pump_on:
            continue
        pump_on_s += dt
        if x.tip_z_mm is None or a0 is None or a0 <= 0:
            continue
        volume = a0 * initial_height_mm * (1.0 - x.fraction_removed)
        h = min(initial_height_mm, volume / x.area_mm2) if x.area_mm2 > 1e-6 else 0.0
        surface = work_plane_z_mm - h
        counted += 1
        if surface < x.tip_z_mm < work_plane_z_mm:
            immersed += 1
        elif x.tip_z_mm <= surface:
            air_s += dt
    clear = next((x.t_s for x in s if x.fraction_removed >= CLEAR_FRACTION), None)
    last = s[-1] if s else None
    return SuctionSummary(
        status=status,
        reason=reason,
        time_s=float(time_s),
        initial_area_mm2=a0,
        final_area_mm2=None if last is None else last.area_mm2,
        removed_fraction=None if last is None else last.fraction_removed,
        time_to_clear_s=clear,
        removed_volume_ml=None
        if last is None or a0 is None
        else a0 * initial_height_mm * last.fraction_removed / 1000.0,
        aspirated_ml=float(flow_ml_min) * ML_MIN_TO_MM3_S * pump_on_s / 1000.0,
        pump_on_s=pump_on_s,
        immersion_fraction=None if counted == 0 else immersed / counted,
        air_exposure_s=air_s,
        samples=len(s),
        removed_over_time=tuple((x.t_s, x.fraction_removed) for x in s),
    )
