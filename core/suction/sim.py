"""A pure simulated suction run: an ideal tip follows a SuctionPlan at its planned timing,
the slide follows the level setpoint, the pool drains (pool.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import cast

import numpy as np

from vertip.core.errors import InvalidInputError

from .plan import SuctionPlan
from .pool import PoolState, step_pool


@dataclass(frozen=True)
class SimResult:
    """A simulated run: the final pool, the sampled tip (RCM mm) and immersion (mm), volume (mm^3) and fractions."""

    pool: PoolState  # final state
    t_s: np.ndarray  # (K,) sample times
    tip_mm: np.ndarray  # (K, 3) commanded tip
    immersion_mm: np.ndarray  # (K,) tip depth under the local surface (-inf: no liquid)
    volume_mm3: np.ndarray  # (K,)
    fraction_removed: float
    fraction_in_band: float
    fraction_immersed: float
    duration_s: float


def tip_at(plan: SuctionPlan, t_s: float) -> np.ndarray:
    """Commanded tip (RCM mm) at time t: path (x, y) interpolated in time, z = level setpoint.
    The pump runs on segments whose arriving point has ``piece >= 0``."""
    path = plan.robot_path_mm()
    # robot_path_mm raised for an uncalibrated plan; a calibrated one has its timing and setpoint.
    t = cast(np.ndarray, plan.path_t_s)
    x = np.interp(t_s, t, path[:, 0])
    y = np.interp(t_s, t, path[:, 1])
    z = np.interp(t_s, t, cast(np.ndarray, plan.tip_z_setpoint_mm))
    return np.array([x, y, z])


def simulate_suction(
    plan: SuctionPlan,
    pool: PoolState,
    *,
    dt_s: float = 0.05,
    flow_ml_min: float = 80.0,
    work_plane_z_mm: float | None = None,
    band_mm: tuple[float, float] = (0.25, 2.0),
    floor_margin_mm: float = 0.5,
    max_time_s: float | None = None,
    stop_fraction: float = 0.995,
    relax_tau_s: float = 0.05,
) -> SimResult:
    """Step until ``stop_fraction`` of the liquid is gone or the time runs out
    (default: 1.5 x the plan's estimated time). After the path ends the tip holds its last point."""
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise InvalidInputError(f"dt_s must be > 0, got {dt_s}")
    path = plan.robot_path_mm()
    path_t_s = cast(np.ndarray, plan.path_t_s)  # calibrated (robot_path_mm raised otherwise): timed
    z_plane = float(path[0, 2]) if work_plane_z_mm is None else float(work_plane_z_mm)
    t_end = 1.5 * max(plan.estimated_time_s or 0.0, float(path_t_s[-1])) if max_time_s is None else max_time_s
    n = int(math.ceil(t_end / dt_s))
    ts, tips, imm, vol = [], [], [], []
    p = pool
    for k in range(n):
        t = k * dt_s
        tip = tip_at(plan, t)
        k_seg = min(int(np.searchsorted(path_t_s, t, side="right")), len(plan.piece) - 1)
        p = step_pool(
            p,
            tip_mm=tip,
            dt_s=dt_s,
            suction_on=bool(plan.piece[k_seg] >= 0),
            work_plane_z_mm=z_plane,
            flow_ml_min=flow_ml_min,
            footprint_mm=plan.footprint_mm or 3.6,
            band_mm=band_mm,
            floor_margin_mm=floor_margin_mm,
            relax_tau_s=relax_tau_s,
        )
        ts.append(t)
        tips.append(tip)
        imm.append(p.last_immersion_mm)
        vol.append(p.volume_mm3)
        if p.fraction_removed >= stop_fraction:
            break
    return SimResult(
        pool=p,
        t_s=np.array(ts),
        tip_mm=np.array(tips),
        immersion_mm=np.array(imm),
        volume_mm3=np.array(vol),
        fraction_removed=p.fraction_removed,
        fraction_in_band=p.fraction_in_band,
        fraction_immersed=p.fraction_immersed,
        duration_s=p.t_s,
    )
