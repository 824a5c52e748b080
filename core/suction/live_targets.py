"""What live suction (live.py) sends the nozzle to: a dwell at one point, or a plan's path in time."""

from __future__ import annotations

import numpy as np

from .plan import SuctionPlan


class Dwell:
    """Hold the nozzle at one point with the pump on (draining a pool from its deepest point)."""

    def __init__(self, xy: np.ndarray, t0_s: float = 0.0, area_mm2: float = 0.0, top: bool = False):
        self.xy = np.asarray(xy, float)
        self.t0_s, self.area_mm2 = t0_s, area_mm2  # when it started and the blood measured then
        self.top = top  # at the upstream end of blood that keeps coming (a bleed), not at a pool's low point
        self.duty, self.acc = 1.0, 0.0  # top: the pump's share of ticks
        self.ticks = self.on_ticks = 0  # ticks on target, and those with the pump on
        self.shallow_ticks = 0  # ticks on target with the pump pulsing (a shallow pool estimated)
        self.film_mark: tuple[float, float] | None = None  # (t_s, mm^2): the last time its blood shrank

    def at(self, t_s: float) -> tuple[np.ndarray, float, bool, bool]:
        return self.xy, float("nan"), True, False


class Track:
    """A plan's path as a time-parametrised target (x, y), with the pump schedule."""

    def __init__(self, plan: SuctionPlan, t0_s: float):
        self.xy = np.asarray(plan.robot_path_mm(), float)[:, :2]
        self.t = np.asarray(plan.path_t_s, float)
        self.z = np.asarray(plan.tip_z_setpoint_mm, float)
        self.piece = np.asarray(plan.piece)
        self.t0 = t0_s
        self.plan = plan

    def lead_in(self, from_xy: np.ndarray, speed_mm_s: float) -> None:
        """Travel (pump off, lifted) from where the tip is to the path's start first."""
        self.from_xy = np.asarray(from_xy, float)
        self.t_lead = float(np.linalg.norm(self.xy[0] - self.from_xy)) / speed_mm_s
        self.t0 += self.t_lead

    def at(self, t_s: float) -> tuple[np.ndarray, float, bool, bool]:
        """(xy, open-loop z, sucking, finished)."""
        tau = t_s - self.t0
        lead = getattr(self, "t_lead", 0.0)
        if tau < 0 and lead > 0:
            a = float(np.clip(1.0 + tau / lead, 0.0, 1.0))
            return self.from_xy + a * (self.xy[0] - self.from_xy), float(self.z[0]), False, False
        x = np.interp(tau, self.t, self.xy[:, 0])
        y = np.interp(tau, self.t, self.xy[:, 1])
        k = min(int(np.searchsorted(self.t, tau, side="right")), len(self.t) - 1)
        return np.array([x, y]), float(np.interp(tau, self.t, self.z)), bool(self.piece[k] >= 0), tau >= self.t[-1]
