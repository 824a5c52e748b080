"""Liquid-level following (Section V-C): the pump removes Q, so the surface of a pool of area A
falls at Q / A; the tip is kept a set depth under it and never closer than a margin to tissue.

RCM frame, +z toward the surface: the tissue floor is at ``work_plane_z_mm``; liquid of height
h above it has its surface at z = work_plane_z_mm - h; "deeper" means larger z.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vertip.core.errors import InvalidInputError

ML_MIN_TO_MM3_S = 1000.0 / 60.0
DEFAULT_FLOW_ML_MIN = 80.0
DEFAULT_DEPTH_MM = 1.0
DEFAULT_FLOOR_MARGIN_MM = 0.5


def _pos(name: str, v: float, allow_zero: bool = False) -> float:
    x = float(v)
    if not math.isfinite(x) or x < 0 or (x == 0 and not allow_zero):
        raise InvalidInputError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {v!r}")
    return x


def flow_mm3_s(flow_ml_min: float) -> float:
    """Pump flow ml/min -> mm^3/s; raises InvalidInputError unless > 0 and finite."""
    return _pos("flow_ml_min", flow_ml_min) * ML_MIN_TO_MM3_S


def surface_fall_rate_mm_s(area_mm2: float, flow_ml_min: float = DEFAULT_FLOW_ML_MIN) -> float:
    """dh/dt = Q / A (mm/s) for a pool with vertical walls and a flat floor."""
    return flow_mm3_s(flow_ml_min) / _pos("area_mm2", area_mm2)


def time_to_empty_s(area_mm2: float, liquid_height_mm: float, flow_ml_min: float = DEFAULT_FLOW_ML_MIN) -> float:
    """V / Q with V = A h."""
    return _pos("liquid_height_mm", liquid_height_mm, True) / surface_fall_rate_mm_s(area_mm2, flow_ml_min)


def liquid_height_mm(
    initial_height_mm: float, area_mm2: float, elapsed_s: float, flow_ml_min: float = DEFAULT_FLOW_ML_MIN
) -> float:
    """h(t) = max(0, h0 - Q t / A)."""
    h0 = _pos("initial_height_mm", initial_height_mm, True)
    t = _pos("elapsed_s", elapsed_s, True)
    return max(0.0, h0 - surface_fall_rate_mm_s(area_mm2, flow_ml_min) * t)


@dataclass(frozen=True)
class LevelSetpoint:
    """Where to put the tip now (RCM z, mm) and why."""

    tip_z_mm: float
    surface_z_mm: float
    liquid_height_mm: float
    immersion_mm: float  # planned depth of the tip under the surface (negative: above it)
    floor_limited: bool  # True when the floor margin, not the depth, decides tip_z_mm


def tip_depth_setpoint(
    *,
    work_plane_z_mm: float,
    initial_height_mm: float,
    area_mm2: float,
    elapsed_s: float,
    flow_ml_min: float = DEFAULT_FLOW_ML_MIN,
    depth_mm: float = DEFAULT_DEPTH_MM,
    floor_margin_mm: float = DEFAULT_FLOOR_MARGIN_MM,
) -> LevelSetpoint:
    """RCM z that keeps the tip ``depth_mm`` under the falling surface, never deeper than
    ``work_plane_z_mm - floor_margin_mm`` (the tissue is at work_plane_z_mm)."""
    zp = float(work_plane_z_mm)
    if not math.isfinite(zp):
        raise InvalidInputError(f"work_plane_z_mm must be finite, got {work_plane_z_mm!r}")
    d = _pos("depth_mm", depth_mm, True)
    m = _pos("floor_margin_mm", floor_margin_mm, True)
    h = liquid_height_mm(initial_height_mm, area_mm2, elapsed_s, flow_ml_min)
    surface = zp - h
    want = surface + d
    floor = zp - m
    tip = min(want, floor)
    return LevelSetpoint(
        tip_z_mm=tip, surface_z_mm=surface, liquid_height_mm=h, immersion_mm=tip - surface, floor_limited=want > floor
    )
