"""Live suction's strategy (issue 14), pure: fed measurements, it answers the nozzle's target.

    s = LiveStrategy(homography, work_plane_z_mm=z0, tissue=TissueMap(...), config=LiveConfig())
    s.observe(m, frame_rgb, t_s, tip_mm)       # a frame's BloodMeasurement (a few Hz)
    cmd = s.command(t_s, tip_mm, dt_s)         # every tick: LiveCommand(target_mm, pump_on)
    s.advance(dt_s, cmd.pump_on)               # the level estimate's Q dt while the pump runs

The same object runs in the bench's simulated loop (live.py) and on the console
(server/suction_live.py, beside the endoscope hub, never on the control thread). ``tip_mm`` is
the tip as the rig knows it (RCM frame, mm); ``t_s`` any one clock. Each pool is drained from
its lowest point (the tissue map: a scan of the empty site) with the tip under the level
measured from the frames (live_level.PoolLevel), the pump gated on the estimated depth, the
ring of deep blood round the tube and the tip on its target; see live.py for the whole story.
Every plan and drain decision is an event (``events``: t_s, kind, message, n). ``cleared``: the
measured blood is below ``pool_min_mm2`` (or only an unsuckable film is left); ``done``: cleared
and not ``continuous``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .basins import catchments
from .homography import PlaneHomography
from .level import flow_mm3_s
from .live_config import DEFAULT_LIVE_CONFIG, LiveConfig
from .live_level import PoolLevel
from .live_masks import TissueMap, area_mm2, small_mask, spot_plan_xy
from .live_targets import Dwell, Track
from .monitor import BloodMeasurement, BloodMonitor
from .plan import plan_suction


@dataclass(frozen=True)
class LiveCommand:
    """What the strategy asks of the nozzle now."""

    target_mm: np.ndarray | None
    """(x, y, z) tip target in the RCM frame (mm, +z toward the tissue); None before the first frame."""
    pump_on: bool


class LiveStrategy:
    """The live drain strategy's state and decisions (one thread calls it)."""

    def __init__(
        self,
        homography: PlaneHomography,
        *,
        work_plane_z_mm: float,
        tissue: TissueMap,
        config: LiveConfig = DEFAULT_LIVE_CONFIG,
        frame_size: tuple[int, int] = (640, 480),
        monitor: BloodMonitor | None = None,
    ):
        if not isinstance(tissue, TissueMap):
            raise InvalidInputError("LiveStrategy needs a TissueMap (a scan of the empty site)")
        self.cfg, self.z0, self.hom, self.map = config, float(work_plane_z_mm), homography, tissue
        mon = self.monitor = monitor if monitor is not None else BloodMonitor(homography, frame_size=frame_size)
        tis = self.tissue = np.asarray(tissue.floor_mm, float)
        ox, oy, cell = float(tissue.origin_mm[0]), float(tissue.origin_mm[1]), float(tissue.cell_mm)
        gx = ((mon.plane_xy[..., 0] - ox) / cell - 0.5).astype(np.float32)
        gy = ((mon.plane_xy[..., 1] - oy) / cell - 0.5).astype(np.float32)
        self.tissue_px = cv2.remap(tis.astype(np.float32), gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        r_c, c_c = tis.shape
        ci = np.floor((mon.plane_xy[..., 1] - oy) / cell).astype(int)
        cj = np.floor((mon.plane_xy[..., 0] - ox) / cell).astype(int)
        cell_of_px = np.where((ci >= 0) & (ci < r_c) & (cj >= 0) & (cj < c_c), ci * c_c + cj, -1)
        self.surf = PoolLevel(tis, cell, cell_of_px)
        self.xs_c, self.ys_c = ox + (np.arange(c_c) + 0.5) * cell, oy + (np.arange(r_c) + 0.5) * cell
        self.basin = catchments(tis)  # which low point each cell's liquid runs to
        self.px_basin = np.where(cell_of_px >= 0, self.basin.ravel()[np.clip(cell_of_px, 0, None)], -1)
        self.ring_mm = 1.15 * mon.tip_radius_mm + 3.0  # the tube hides its disk: look in the ring around it
        self.lift_elev: float | None = None  # the highest tissue under the first measured blood + 1 mm
        self.q_mm3_s = flow_mm3_s(config.flow_ml_min)
        self.track: Track | Dwell | None = None
        self.cleared = self.ever_planned = self.done = False
        self.pump, self.idle_s, self.left_mm2, self.deep_near = False, 0.0, 0.0, 0.0
        self.shallow_basins: set[int] = set()  # catchments left with only a film (not gone back to unless it bleeds)
        self.blood_near, self.last_pulse_s = False, -math.inf
        self.rise = (math.inf, 0.0)  # travelling up to a dwell: the highest tip z yet (mm) and when (s)
        self.rise_xy: np.ndarray | None = None  # ... and the (x, y) it rises at
        self.last_xy: np.ndarray | None = None  # the last target's (x, y): where it holds without a track
        self.t = 0.0
        self.tip: np.ndarray | None = None
        self.frame_rgb: np.ndarray = np.zeros((mon.frame_size[1], mon.frame_size[0], 3), np.uint8)  # the last observed
        self.events: list[dict[str, Any]] = []
        self.replans = 0
        self.path_over_blood_fraction = self.coverage_fraction = float("nan")  # the worst plan of the run

    # ---- helpers -----------------------------------------------------------------------------
    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        r_c, c_c = self.tissue.shape
        o, cell = self.map.origin_mm, self.map.cell_mm
        return (
            int(np.clip((xy[1] - o[1]) // cell, 0, r_c - 1)),
            int(np.clip((xy[0] - o[0]) // cell, 0, c_c - 1)),
        )

    def _d_tip(self, tip: np.ndarray) -> np.ndarray:
        """Distance (mm) of each monitor pixel's plane point from the tip's (x, y)."""
        p = self.monitor.plane_xy
        return np.asarray(np.hypot(p[..., 0] - tip[0], p[..., 1] - tip[1]))

    def ring_deep(self, m: BloodMeasurement) -> float:
        """The share of the ring around the tube that shows deep (opaque) blood: 0 on a film or dry tissue."""
        if m.opaque is None or self.tip is None:
            return 0.0
        d = self._d_tip(self.tip)
        ring = (d > 1.15 * self.monitor.tip_radius_mm) & (d <= self.ring_mm)
        return float(m.opaque[ring].mean()) if ring.any() else 0.0

    def own_mm2(self, seen: np.ndarray | None, xy: np.ndarray) -> float:
        """Blood of ``seen`` (a monitor mask) in the catchment of ``xy``, the tube's disk at the ring's share."""
        if seen is None or self.tip is None:
            return 0.0
        d, r_t = self._d_tip(self.tip), 1.15 * self.monitor.tip_radius_mm
        disk, ring = d <= r_t, (d > r_t) & (d <= self.ring_mm)
        mine = self.px_basin == self.basin[self._cell(xy)]
        share = float(seen[ring].mean()) if ring.any() else 0.0
        return area_mm2(self.monitor, seen & mine & ~disk) + share * area_mm2(self.monitor, disk & mine)

    def foot_cells(self, xy: np.ndarray, pad_mm: float = 0.0) -> np.ndarray:
        """The tissue-map cells under the nozzle's opening at ``xy`` (its radius widened by ``pad_mm``)."""
        d2 = (self.xs_c[None, :] - xy[0]) ** 2 + (self.ys_c[:, None] - xy[1]) ** 2
        m = d2 <= (0.5 * self.cfg.footprint_mm + pad_mm) ** 2
        return np.asarray(m if m.any() else d2 <= d2.min() + 1e-9)

    def film_stalled(self, dwell: Dwell, mine_mm2: float) -> bool:
        """Pulsing on a film whose blood (its catchment's) has not halved in ``film_stop_s``."""
        if dwell.shallow_ticks == 0:
            return False
        if dwell.film_mark is None or mine_mm2 < 0.5 * dwell.film_mark[1]:
            dwell.film_mark = (self.t, mine_mm2)
        return self.t - dwell.film_mark[0] >= self.cfg.film_stop_s

    def event(self, kind: str, msg: str) -> None:
        self.events.append({"t_s": round(self.t, 3), "kind": kind, "message": msg, "n": len(self.events) + 1})

    def _clear(self, pool_mm2: float, msg: str) -> None:
        self.cleared, self.track, self.left_mm2 = True, None, pool_mm2
        self.event("clear", msg)
        self.done = not self.cfg.continuous

    # ---- decisions -----------------------------------------------------------------------------
    def replan(self, reason: str, m: BloodMeasurement, region: np.ndarray | None = None) -> None:
        """An in-blood sweep of the measured blood (or of ``region``, a full-frame mask)."""
        cfg, mon = self.cfg, self.monitor
        mask = mon.full_mask(m) if region is None else region
        try:
            plan = plan_suction(
                self.frame_rgb,
                region=mask,
                homography=self.hom,
                stay_in_blood=True,
                work_plane_z_mm=self.z0,
                **cfg.plan_kwargs(),
            )
        except InvalidInputError as exc:
            xy = spot_plan_xy(m.mask if region is None else small_mask(region, mon), mon)
            self.event("replan", f"{reason}: no in-blood path ({exc}); dwelling on the largest patch")
            self.track = None if xy is None else Dwell(xy)
        else:
            self.track = Track(plan, self.t)
            if self.tip is not None:
                self.track.lead_in(self.tip[:2], cfg.max_tip_speed_mm_s)
            mon.set_roi(plan.mask)
            self.path_over_blood_fraction = float(np.nanmin([self.path_over_blood_fraction, plan.path_over_blood]))
            self.coverage_fraction = float(np.nanmin([self.coverage_fraction, plan.coverage]))
            self.event(
                "plan" if not self.ever_planned else "replan",
                f"{reason}: {plan.region_area_mm2:.0f} mm^2, path {plan.path_length_mm:.0f} mm, "
                f"{plan.estimated_time_s:.1f} s",
            )
        if self.ever_planned:
            self.replans += 1
        self.ever_planned = True

    def drain(self, m: BloodMeasurement, reason: str, where: np.ndarray | None = None) -> None:
        """Dwell at the lowest tissue point under the measured blood (or under ``where``): the pool flows to it."""
        mon, pick = self.monitor, m.mask if where is None else where
        i, j = np.unravel_index(np.argmin(np.where(pick, self.tissue_px, np.inf)), self.tissue_px.shape)
        self.track = Dwell(mon.plane_xy[i, j], self.t, m.area_mm2)
        mon.set_roi(mon.full_mask(m))
        self.event(
            "drain",
            f"{reason}: draining {area_mm2(mon, pick):.0f} mm^2 of pool from its lowest point "
            f"({self.track.xy[0]:.1f}, {self.track.xy[1]:.1f}) mm",
        )

    def move_on(self, m: BloodMeasurement, here: int, deep: np.ndarray, back: str) -> None:
        """Leave catchment ``here`` (a film left) for the deep blood ``deep`` in another one."""
        self.shallow_basins.add(here)
        deep_mm2 = area_mm2(self.monitor, deep)
        why = f"only a film left here, moving {back}to the deep pool elsewhere ({deep_mm2:.0f} mm^2 deep)"
        self.drain(m, why, deep)

    def at_top(self, m: BloodMeasurement, reason: str) -> None:
        """Dwell at the upstream end of the measured blood (its upper stream, not the films stranded
        above it): a bleed's blood runs down from there, so it is taken as it comes."""
        core = cv2.erode(m.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        ii, jj = np.nonzero(core if core.any() else m.mask)
        el = self.tissue_px[ii, jj]
        lo, hi = np.percentile(el, [70, 90])
        xy = self.monitor.plane_xy[ii, jj][(el >= lo) & (el <= hi)]
        # the share of the time the pump ran while that pool held its level: the bleed's inflow over Q
        tr = self.track
        duty = float(np.clip(tr.on_ticks / max(tr.ticks, 1), 0.1, 1.0)) if isinstance(tr, Dwell) else 0.3
        self.surf.inflow_mm3_s = duty * self.q_mm3_s  # the pool's level tracking counts the bleed from now on
        top = self.track = Dwell(xy[np.argmin(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))], self.t, m.area_mm2, True)
        top.duty = min(1.0, self.cfg.top_gain * duty)  # more than the bleed: its stream drains too
        self.event(
            "drain",
            f"{reason}: taking it where it runs from ({top.xy[0]:.1f}, {top.xy[1]:.1f}) mm, "
            f"pump {100 * top.duty:.0f} % of the time",
        )

    def observe(self, m: BloodMeasurement, frame_rgb: np.ndarray, t_s: float, tip_mm: Any) -> None:
        """A frame's measurement (``m`` made by a monitor of this one's geometry on ``frame_rgb``)."""
        from .live_observe import observe

        self.t, self.frame_rgb = float(t_s), frame_rgb
        self.tip = None if tip_mm is None else np.asarray(tip_mm, float)
        if m.mask.shape != self.monitor.plane_xy.shape[:2]:
            raise InvalidInputError(f"measurement mask {m.mask.shape} != monitor {self.monitor.plane_xy.shape[:2]}")
        if self.lift_elev is None:  # the travel height: 1 mm over the tissue under the blood first measured
            under = self.tissue_px[m.mask]  # (its 99th percentile: the rim's pixels catch the container's wall)
            self.lift_elev = float(np.percentile(under, 99.0)) + 1.0 if under.size else float(self.tissue.max())
        observe(self, m)

    def command(self, t_s: float, tip_mm: Any, dt_s: float) -> LiveCommand:
        """The target and pump for now (``dt_s``: the time since the last command)."""
        from .live_observe import command

        self.t = float(t_s)
        self.tip = None if tip_mm is None else np.asarray(tip_mm, float)
        target, self.pump = command(self, float(dt_s))
        return LiveCommand(None if target is None else np.asarray(target, float), bool(self.pump))

    def advance(self, dt_s: float, pump_on: bool) -> None:
        """``dt_s`` s passed with the pump ``pump_on``: the level estimate drains by Q dt."""
        self.surf.tick(dt_s, pump_on, self.q_mm3_s)
