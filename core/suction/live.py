"""Suction on a changing field, simulated end to end (pure): the paper's single pass vs live mode.

The control product's step is not used here: the nozzle follows the commanded path through a
first-order lag (``tip_tau_s``) and the field model (field.py) reacts; frames are rendered with
the nozzle in them and measured by BloodMonitor at ``monitor_hz``, exactly as on the console.

- ``paper``: Algorithm 2 (stay_in_blood=False) planned once on the first frame; the tip's z is
  the open-loop schedule h(t) = h0 - Q t / A over a flat work plane (the mean tissue height
  under the region); the run ends with the path.
- ``live`` (default): the in-blood plan of the measured blood is made (and shown); then each
  pool is drained from its lowest point (tissue map, a scan of the empty site) where it flows
  to, the tip kept under the level: the level is measured from the frame (the highest one whose
  basin in the tissue map the measured blood covers, no higher than the blood's edge says),
  turned into a volume by the tissue map, and lowered by Q dt while the pump runs; the tip goes
  ``depth_mm + drawdown_mm`` under it (the nozzle draws the surface down around itself), never
  closer than ``floor_margin_mm`` to the tissue under the opening, and the pump runs only while
  the estimated liquid there is deep enough, or the ring round the tube shows deep blood (the
  estimate cannot know a bleed's inflow), and the tip is on its target (it lags). A pool that
  does not drain to its point is swept along an in-blood re-plan; a new pool (bleeding) is
  drained again; a pool left as a film (the pump pulsing) while another catchment of the tissue
  map shows deep blood is left for that one's low point; a film that pulses do not halve in
  ``film_stop_s`` is left (too shallow to suck immersed); it is clear when less than
  ``pool_min_mm2`` of blood is measured (continuous mode: it keeps watching until ``t_max_s``).
Immersion (graded on the truth): of all pump-on time, the share with the opening under the
liquid's surface (the mean over the opening, the field's depth map) and above the tissue.
Ground truth (field volumes) only grades the run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field as dc_field
from typing import Any

import numpy as np

from vertip.core.errors import InvalidInputError

from .field import FieldState, step_field
from .field_scenes import FieldRenderer
from .homography import PlaneHomography
from .live_config import DEFAULT_LIVE_CONFIG, LiveConfig
from .live_masks import TissueMap, spot_plan_xy
from .live_strategy import LiveCommand, LiveStrategy
from .live_targets import Dwell, Track
from .monitor import BloodMeasurement, BloodMonitor
from .plan import plan_suction

__all__ = ["LiveConfig", "LiveResult", "run_live"]


@dataclass
class LiveResult:
    """Outcome of one run: fractions of the ground-truth volume, times s, counts and the event log."""

    mode: str
    duration_s: float = 0.0
    removed_fraction: float = 0.0
    time_to_clear_s: float | None = None
    immersion_fraction: float = float("nan")  # of pump-on time: opening under the surface, above the tissue
    pump_on_s: float = 0.0
    air_exposure_s: float = 0.0
    tissue_contacts: int = 0  # times the opening came down onto the tissue (counted alike in both modes)
    tissue_contact_s: float = 0.0  # time on it
    replans: int = 0
    path_over_blood_fraction: float = float("nan")
    coverage_fraction: float = float("nan")
    measured_remaining_fraction: float = float("nan")
    events: list[dict[str, Any]] = dc_field(default_factory=list)
    removed_curve: list[tuple[float, float]] = dc_field(
        default_factory=list
    )  # [(t_s, removed_fraction)] at the monitor rate

    def summary(self) -> dict[str, Any]:
        """The scalar fields as a JSON-ready dict: floats rounded to 4 places, non-finite ones None."""
        d = {k: v for k, v in self.__dict__.items() if k not in ("events", "removed_curve")}
        return {
            k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else (None if isinstance(v, float) else v))
            for k, v in d.items()
        }


class _Paper:
    """The paper's single pass: Algorithm 2 planned once on the first frame, the open-loop level
    schedule over a flat work plane at the mean (true) tissue height under the blood; ends with the path."""

    def __init__(self, field: FieldState, homography: PlaneHomography, z0: float, cfg: LiveConfig, mon: BloodMonitor):
        self.field0, self.hom, self.z0, self.cfg, self.monitor = field, homography, z0, cfg, mon
        self.track: Track | Dwell | None = None
        self.ever_planned = self.done = False
        self.t, self.replans = 0.0, 0
        self.events: list[dict[str, Any]] = []
        self.path_over_blood_fraction = self.coverage_fraction = float("nan")

    def observe(self, m: BloodMeasurement, frame_rgb: np.ndarray, t_s: float, tip_mm: Any) -> None:
        self.t = t_s
        if self.track is not None:
            return
        if self.ever_planned:
            self.done = True
            return
        under = self.field0.floor_mm[self.field0.depth_mm > 0.05]
        cfg = self.cfg
        try:
            plan = plan_suction(
                frame_rgb,
                region=self.monitor.full_mask(m),
                homography=self.hom,
                stay_in_blood=False,
                work_plane_z_mm=self.z0 - float(under.mean() if len(under) else 0.0),
                **cfg.plan_kwargs(),
            )
        except InvalidInputError as exc:
            xy = spot_plan_xy(m.mask, self.monitor)
            self.events.append({"t_s": round(t_s, 3), "kind": "replan", "message": f"start: no path ({exc})"})
            self.track = None if xy is None else Dwell(xy)
        else:
            self.track = Track(plan, t_s)
            self.monitor.set_roi(plan.mask)
            self.path_over_blood_fraction, self.coverage_fraction = float(plan.path_over_blood), float(plan.coverage)
            msg = (
                f"start: {plan.region_area_mm2:.0f} mm^2, path {plan.path_length_mm:.0f} mm, "
                f"{plan.estimated_time_s:.1f} s"
            )
            self.events.append({"t_s": round(t_s, 3), "kind": "plan", "message": msg})
        self.ever_planned = True

    def command(self, t_s: float, tip_mm: Any, dt_s: float) -> LiveCommand:
        if self.track is None:
            return LiveCommand(None if tip_mm is None else np.asarray(tip_mm, float), False)
        xy, z_open, sucking, finished = self.track.at(t_s)
        self.done = self.done or finished
        return LiveCommand(np.r_[xy, z_open], bool(sucking))

    def advance(self, dt_s: float, pump_on: bool) -> None:
        pass


def run_live(
    field: FieldState,
    homography: PlaneHomography,
    *,
    work_plane_z_mm: float,
    tissue_map_mm: np.ndarray | None = None,
    config: LiveConfig = DEFAULT_LIVE_CONFIG,
    frame_size: tuple[int, int] = (640, 480),
) -> LiveResult:
    """Run ``config.mode`` on ``field`` (its floor_mm is the truth; ``tissue_map_mm`` what the live
    mode believes, default: the truth): the simulated plant (a lagging nozzle on the field model,
    frames rendered and measured at ``monitor_hz``) around the strategy, graded on the truth."""
    if config.mode not in ("live", "paper"):
        raise InvalidInputError(f"mode must be 'live' or 'paper', got {config.mode!r}")
    cfg, z0 = config, float(work_plane_z_mm)
    renderer = FieldRenderer(field, homography, frame_size)
    monitor = BloodMonitor(homography, frame_size=frame_size)
    ctl: LiveStrategy | _Paper
    if cfg.mode == "live":
        tissue = field.floor_mm if tissue_map_mm is None else np.asarray(tissue_map_mm, float)
        tmap = TissueMap(tissue, field.origin_mm, field.cell_mm)
        ctl = LiveStrategy(homography, work_plane_z_mm=z0, tissue=tmap, config=cfg, monitor=monitor)
    else:
        ctl = _Paper(field, homography, z0, cfg, monitor)
    res = LiveResult(mode=cfg.mode)
    every = max(1, int(round(1.0 / (cfg.monitor_hz * cfg.dt_s))))
    xs_c, ys_c = field.cell_centres_mm()

    def foot_cells(xy: np.ndarray) -> np.ndarray:
        d2 = (xs_c[None, :] - xy[0]) ** 2 + (ys_c[:, None] - xy[1]) ** 2
        m = d2 <= (0.5 * cfg.footprint_mm) ** 2
        return np.asarray(m if m.any() else d2 <= d2.min() + 1e-9)

    tip: np.ndarray | None = None
    contact = False
    pump_ticks = good_ticks = 0
    t, k = 0.0, 0
    while t < cfg.t_max_s - 1e-9:
        if k % every == 0:  # a frame and its measurement (the tip as the rig knows it)
            frame_rgb = renderer.render(field.depth_mm, None if tip is None else np.r_[tip[:2], tip[2]])
            m = monitor.update(frame_rgb, t, tip_mm=None if tip is None else tip[:2])
            res.measured_remaining_fraction = m.remaining_fraction
            res.removed_curve.append((round(t, 3), round(field.removed_fraction, 4)))
            ctl.observe(m, frame_rgb, t, tip)
            if ctl.done:
                break
        cmd = ctl.command(t, tip, cfg.dt_s)
        if ctl.done:
            break
        target, pump = cmd.target_mm, cmd.pump_on
        if target is not None:
            if tip is None:
                tip = np.asarray(target, float).copy()
            a = 1.0 - math.exp(-cfg.dt_s / cfg.tip_tau_s)
            tip = tip + a * (np.asarray(target, float) - tip)
        if tip is not None:  # the (true) tissue stops the tip: commanded under it, it rests on it (a contact)
            tip[2] = min(float(tip[2]), z0 - float(field.floor_mm[foot_cells(tip[:2])].max()))
        field = step_field(
            field,
            dt_s=cfg.dt_s,
            tip_mm=tip,
            pump_on=pump,
            flow_ml_min=cfg.flow_ml_min,
            footprint_mm=cfg.footprint_mm,
            work_plane_z_mm=z0,
        )
        t += cfg.dt_s
        k += 1
        ctl.advance(cfg.dt_s, pump)
        if tip is not None:
            touching = field.last_clearance_mm <= 0.0
            if touching and not contact:
                res.tissue_contacts += 1
            res.tissue_contact_s += cfg.dt_s * touching
            contact = touching
        if pump:  # immersed: the opening under the liquid's surface and above the tissue (truth)
            pump_ticks += 1
            good_ticks += field.last_immersion_mm > 0 and field.last_clearance_mm > 0
            if not field.last_immersion_mm > 0:
                res.air_exposure_s += cfg.dt_s
        if res.time_to_clear_s is None and field.removed_fraction >= 0.98:
            res.time_to_clear_s = round(t, 3)
    res.events, res.replans = list(ctl.events), ctl.replans
    res.path_over_blood_fraction, res.coverage_fraction = ctl.path_over_blood_fraction, ctl.coverage_fraction
    res.duration_s = round(t, 3)
    res.removed_fraction = field.removed_fraction
    res.pump_on_s = round(pump_ticks * cfg.dt_s, 3)
    res.immersion_fraction = good_ticks / pump_ticks if pump_ticks else float("nan")
    return res
