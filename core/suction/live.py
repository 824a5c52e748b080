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

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .basins import catchments
from .field import FieldState, step_field
from .field_scenes import FieldRenderer
from .homography import PlaneHomography
from .level import flow_mm3_s
from .live_level import PoolLevel
from .live_masks import area_mm2, blood_within, deep_elsewhere, full_mask, pool_of, small_mask, spot_plan_xy
from .live_targets import Dwell, Track
from .monitor import BloodMeasurement, BloodMonitor
from .plan import plan_suction


@dataclass(frozen=True)
class LiveConfig:
    """Settings of a simulated suction run: flow ml/min, lengths mm (RCM frame), times s, rates Hz;
    ``mode`` "live" (closed on the monitor) or "paper" (open-loop schedule)."""

    mode: str = "live"  # "live" | "paper"
    flow_ml_min: float = 80.0
    depth_mm: float = 1.0  # planned immersion under the surface
    floor_margin_mm: float = 0.5
    assumed_height_mm: float = 3.0  # the paper's open-loop schedule: liquid height at the start
    stop_when_cleared: float = 0.98
    continuous: bool = True
    dt_s: float = 0.05
    monitor_hz: float = 2.5
    tip_tau_s: float = 0.08
    t_max_s: float = 90.0
    footprint_mm: float = 3.6
    max_tip_speed_mm_s: float = 10.0
    drawdown_mm: float = 2.0  # live: the nozzle draws the surface down around itself; go this much deeper
    rim_depth_mm: float = 0.25  # live: liquid depth at the edge of the blood the monitor sees
    pool_min_mm2: float = 8.0  # live: less measured blood than this is a cleared field
    pulse_below_mm: float = 2.5  # live: liquid shallower than floor margin + this: the pump pulses
    pulse_below_bleed_mm: float = 1.5  # ... once a bleed into the pool is estimated (the level tracks it)
    pulse_period_s: float = 0.5  # ... one tick on per period, so the film gathers under the nozzle between
    deep_ring_share: float = 0.5  # live: at a dwell, this share of the ring round the tube deep (opaque) -> pump on
    dry_ring_share: float = 0.1  # live: ... less than this deep at a bleed: its blood is taken, drain the pool below
    gate_s: float = 1.0  # live: ... judged after this long at the bleed
    gate_xy_mm: float = 1.0  # live: pump on only with the tip this close to its target (it lags)
    gate_z_mm: float = 0.5  # ... and this close to its height
    film_stop_s: float = 2.5  # live: pulsing this long at a dwell, no deep blood near or elsewhere -> stop (a film)
    film_s: float = 1.0  # live: a shallow pool this long at a dwell, more deep blood in another basin -> go there
    move_min_mm2: float = 40.0  # ... that much at least (less is not worth the trip: it ping-ponged on slivers)
    idle_s: float = 2.0  # live: pump held off this long at a dwell with pool left -> sweep it
    stall_s: float = 4.0  # live: a pool that has not shrunk by a fifth in this long is fed (a bleed) -> go upstream
    top_gain: float = 1.5  # live: the pump's share at a bleed, over the share that held the pool below it
    top_s: float = 3.0  # live: held at a bleed this long (its stream drains into the pool) -> drain the pool again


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


def run_live(
    field: FieldState,
    homography: PlaneHomography,
    *,
    work_plane_z_mm: float,
    tissue_map_mm: np.ndarray | None = None,
    config: LiveConfig = LiveConfig(),
    frame_size: tuple[int, int] = (640, 480),
) -> LiveResult:
    """Run ``config.mode`` on ``field`` (its floor_mm is the truth; ``tissue_map_mm`` what the live
    mode believes, default: the truth). Returns the graded result."""
    if config.mode not in ("live", "paper"):
        raise InvalidInputError(f"mode must be 'live' or 'paper', got {config.mode!r}")
    cfg, z0 = config, float(work_plane_z_mm)
    live = cfg.mode == "live"
    tissue = field.floor_mm if tissue_map_mm is None else np.asarray(tissue_map_mm, float)
    renderer = FieldRenderer(field, homography, frame_size)
    monitor = BloodMonitor(homography, frame_size=frame_size)
    # tissue elevation at the monitor's pixels
    gx = ((monitor.plane_xy[..., 0] - field.origin_mm[0]) / field.cell_mm - 0.5).astype(np.float32)
    gy = ((monitor.plane_xy[..., 1] - field.origin_mm[1]) / field.cell_mm - 0.5).astype(np.float32)
    tissue_px = cv2.remap(tissue.astype(np.float32), gx, gy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    res = LiveResult(mode=cfg.mode)
    every = max(1, int(round(1.0 / (cfg.monitor_hz * cfg.dt_s))))
    q_mm3_s = flow_mm3_s(cfg.flow_ml_min)
    tip = None
    track: Track | Dwell | None = None
    cleared, contact, ever_planned = False, False, False
    r_c, c_c = field.floor_mm.shape
    ci = np.floor((monitor.plane_xy[..., 1] - field.origin_mm[1]) / field.cell_mm).astype(int)
    cj = np.floor((monitor.plane_xy[..., 0] - field.origin_mm[0]) / field.cell_mm).astype(int)
    cell_of_px = np.where((ci >= 0) & (ci < r_c) & (cj >= 0) & (cj < c_c), ci * c_c + cj, -1)
    surf = PoolLevel(tissue, field.cell_mm, cell_of_px)
    pump, idle_s, left_mm2, deep_near = False, 0.0, 0.0, 0.0
    shallow_basins: set[int] = set()  # catchments left with only a film (not gone back to unless it bleeds)
    blood_near, last_pulse_s = False, -math.inf
    pump_ticks = good_ticks = 0
    t, k = 0.0, 0
    frame_rgb = renderer.render(field.depth_mm, None)

    xs_c, ys_c = field.cell_centres_mm()
    basin = catchments(tissue)  # which low point each cell's liquid runs to
    px_basin = np.where(cell_of_px >= 0, basin.ravel()[np.clip(cell_of_px, 0, None)], -1)
    ring_mm = 1.15 * monitor.tip_radius_mm + 3.0  # the tube hides its disk: look in the ring around it

    def _cell(xy: np.ndarray) -> tuple[int, int]:
        return (
            int(np.clip((xy[1] - field.origin_mm[1]) // field.cell_mm, 0, r_c - 1)),
            int(np.clip((xy[0] - field.origin_mm[0]) // field.cell_mm, 0, c_c - 1)),
        )

    def ring_deep(m: BloodMeasurement) -> float:
        """The share of the ring around the tube that shows deep (opaque) blood: 0 on a film or dry tissue."""
        if m.opaque is None or tip is None:
            return 0.0
        d = np.hypot(monitor.plane_xy[..., 0] - tip[0], monitor.plane_xy[..., 1] - tip[1])
        ring = (d > 1.15 * monitor.tip_radius_mm) & (d <= ring_mm)
        return float(m.opaque[ring].mean()) if ring.any() else 0.0

    def own_mm2(seen: np.ndarray | None, xy: np.ndarray) -> float:
        """Blood of ``seen`` (a monitor mask) in the catchment of ``xy``, the tube's disk at the ring's share."""
        if seen is None or tip is None:
            return 0.0
        d = np.hypot(monitor.plane_xy[..., 0] - tip[0], monitor.plane_xy[..., 1] - tip[1])
        disk, ring = d <= 1.15 * monitor.tip_radius_mm, (d > 1.15 * monitor.tip_radius_mm) & (d <= ring_mm)
        mine = px_basin == basin[_cell(xy)]
        share = float(seen[ring].mean()) if ring.any() else 0.0
        return area_mm2(monitor, seen & mine & ~disk) + share * area_mm2(monitor, disk & mine)

    lift_elev = float(tissue[field.depth_mm > 0].max()) + 1.0 if (field.depth_mm > 0).any() else float(tissue.max())

    def foot_cells(xy: np.ndarray) -> np.ndarray:
        d2 = (xs_c[None, :] - xy[0]) ** 2 + (ys_c[:, None] - xy[1]) ** 2
        m = d2 <= (0.5 * cfg.footprint_mm) ** 2
        return np.asarray(m if m.any() else d2 <= d2.min() + 1e-9)

    def film_stalled(dwell: Dwell, mine_mm2: float) -> bool:
        """Pulsing on a film whose blood (its catchment's) has not halved in ``film_stop_s``."""
        if dwell.shallow_ticks == 0:
            return False
        if dwell.film_mark is None or mine_mm2 < 0.5 * dwell.film_mark[1]:
            dwell.film_mark = (t, mine_mm2)
        return t - dwell.film_mark[0] >= cfg.film_stop_s

    def event(kind: str, msg: str) -> None:
        res.events.append({"t_s": round(t, 3), "kind": kind, "message": msg})

    def replan(reason: str, m: BloodMeasurement, region: np.ndarray | None = None) -> None:
        nonlocal track, ever_planned
        mask = monitor.full_mask(m) if region is None else region
        try:
            if not live:
                under = tissue[field.depth_mm > 0.05]
                plane = z0 - float(under.mean() if len(under) else 0.0)
            else:
                plane = z0
            plan = plan_suction(
                frame_rgb,
                region=mask,
                homography=homography,
                flow_ml_min=cfg.flow_ml_min,
                depth_mm=cfg.depth_mm,
                floor_margin_mm=cfg.floor_margin_mm,
                initial_height_mm=cfg.assumed_height_mm,
                stay_in_blood=live,
                work_plane_z_mm=plane,
                footprint_mm=cfg.footprint_mm,
                max_tip_speed_mm_s=cfg.max_tip_speed_mm_s,
            )
        except InvalidInputError as exc:
            xy = spot_plan_xy(m.mask if region is None else small_mask(region, monitor), monitor)
            event("replan", f"{reason}: no in-blood path ({exc}); dwelling on the largest patch")
            track = None if xy is None else Dwell(xy)
        else:
            track = Track(plan, t)
            if tip is not None and live:
                track.lead_in(tip[:2], cfg.max_tip_speed_mm_s)
            monitor.set_roi(plan.mask)
            # the worst plan of the run
            res.path_over_blood_fraction = float(np.nanmin([res.path_over_blood_fraction, plan.path_over_blood]))
            res.coverage_fraction = float(np.nanmin([res.coverage_fraction, plan.coverage]))
            event(
                "plan" if not ever_planned else "replan",
                f"{reason}: {plan.region_area_mm2:.0f} mm^2, path {plan.path_length_mm:.0f} mm, "
                f"{plan.estimated_time_s:.1f} s",
            )
        if ever_planned:
            res.replans += 1
        ever_planned = True

    def drain(m: BloodMeasurement, reason: str, where: np.ndarray | None = None) -> None:
        """Dwell at the lowest tissue point under the measured blood (or under ``where``): the pool flows to it."""
        nonlocal track
        pick = m.mask if where is None else where
        i, j = np.unravel_index(np.argmin(np.where(pick, tissue_px, np.inf)), tissue_px.shape)
        track = Dwell(monitor.plane_xy[i, j], t, m.area_mm2)
        monitor.set_roi(monitor.full_mask(m))
        event(
            "drain",
            f"{reason}: draining {area_mm2(monitor, pick):.0f} mm^2 of pool from its lowest point "
            f"({track.xy[0]:.1f}, {track.xy[1]:.1f}) mm",
        )

    def move_on(m: BloodMeasurement, here: int, deep: np.ndarray, back: str) -> None:
        """Leave catchment ``here`` (a film left) for the deep blood ``deep`` in another one."""
        shallow_basins.add(here)
        why = (
            f"only a film left here, moving {back}to the deep pool elsewhere ({area_mm2(monitor, deep):.0f} mm^2 deep)"
        )
        drain(m, why, deep)

    def at_top(m: BloodMeasurement, reason: str) -> None:
        """Dwell at the upstream end of the measured blood (its upper stream, not the films stranded
        above it): a bleed's blood runs down from there, so it is taken as it comes."""
        nonlocal track
        core = cv2.erode(m.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        ii, jj = np.nonzero(core if core.any() else m.mask)
        el = tissue_px[ii, jj]
        lo, hi = np.percentile(el, [70, 90])
        xy = monitor.plane_xy[ii, jj][(el >= lo) & (el <= hi)]
        # the share of the time the pump ran while that pool held its level: the bleed's inflow over Q
        duty = float(np.clip(track.on_ticks / max(track.ticks, 1), 0.1, 1.0)) if isinstance(track, Dwell) else 0.3
        surf.inflow_mm3_s = duty * q_mm3_s  # the pool's level tracking counts the bleed from now on
        track = Dwell(xy[np.argmin(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))], t, m.area_mm2, top=True)
        track.duty = min(1.0, cfg.top_gain * duty)  # more than the bleed: its stream drains too
        event(
            "drain",
            f"{reason}: taking it where it runs from ({track.xy[0]:.1f}, {track.xy[1]:.1f}) mm, "
            f"pump {100 * track.duty:.0f} % of the time",
        )

    while t < cfg.t_max_s - 1e-9:
        if k % every == 0:  # a frame and its measurement (the tip as the rig knows it)
            frame_rgb = renderer.render(field.depth_mm, None if tip is None else np.r_[tip[:2], tip[2]])
            m = monitor.update(frame_rgb, t, tip_mm=None if tip is None else tip[:2])
            res.measured_remaining_fraction = m.remaining_fraction
            res.removed_curve.append((round(t, 3), round(field.removed_fraction, 4)))
            if live:
                pool_mm2 = area_mm2(monitor, m.mask)
                target_xy = None if track is None else track.at(t)[0]
                hidden = None
                if tip is not None:
                    dt = np.hypot(monitor.plane_xy[..., 0] - tip[0], monitor.plane_xy[..., 1] - tip[1])
                    hidden = dt <= 1.15 * monitor.tip_radius_mm + 0.5
                deep_near = ring_deep(m)
                blood_near = tip is not None and blood_within(
                    m.mask, monitor, tip[:2], 1.15 * monitor.tip_radius_mm + 3.0
                )
                surf.measure(m.mask, pool_of(m.mask, tissue_px, monitor, target_xy, field), hidden, tissue_px)
                if pool_mm2 < cfg.pool_min_mm2 and not cleared:
                    cleared, track, left_mm2 = True, None, pool_mm2
                    event(
                        "clear",
                        f"measured blood {pool_mm2:.0f} mm^2 ({100 * m.remaining_fraction:.1f}% of the start)",
                    )
                    if not cfg.continuous:
                        break
                elif cleared and pool_mm2 > max(cfg.pool_min_mm2, 1.5 * left_mm2 + 20.0):
                    cleared = False
                    shallow_basins.clear()
                    replan(f"bleeding again ({pool_mm2:.0f} mm^2 of pool)", m)
                    drain(m, "bleeding again")
                elif not cleared and not ever_planned:
                    replan("start", m)  # the operator's plan of everything measured
                    drain(m, "start")
                elif not cleared and isinstance(track, Dwell) and track.top:
                    if t - track.t0_s >= cfg.top_s:
                        drain(m, f"{pool_mm2:.0f} mm^2 of blood below the bleed")
                    elif t - track.t0_s >= cfg.gate_s and deep_near < cfg.dry_ring_share:
                        drain(m, f"no deep blood left at the bleed, {pool_mm2:.0f} mm^2 below it")
                elif not cleared and isinstance(track, Dwell):
                    # the tube hides the blood in its disk: look in the ring around it too
                    near = blood_within(m.mask, monitor, track.xy, 1.15 * monitor.tip_radius_mm + 3.0)
                    here = int(basin[_cell(track.xy)])
                    other = deep_elsewhere(m.opaque, monitor, px_basin, {here} | shallow_basins, cfg.move_min_mm2)
                    if not near:
                        drain(m, "the pool here is gone")
                    elif (
                        other is not None
                        and track.shallow_ticks * cfg.dt_s >= cfg.film_s
                        and area_mm2(monitor, other) > own_mm2(m.opaque, track.xy)
                    ):
                        # a shallow pool here, more deep blood in another catchment: the film joining
                        # them hardly flows, so that pool is drained from its own low point (and this
                        # one is not gone back to for its film: opacity flickers, it ping-ponged)
                        move_on(m, here, other, "")
                    elif deep_near < cfg.dry_ring_share and film_stalled(track, own_mm2(m.mask, track.xy)):
                        back = deep_elsewhere(m.opaque, monitor, px_basin, {here}, cfg.move_min_mm2)
                        if back is not None:  # a basin left for its film shows deep blood again
                            shallow_basins.clear()
                            move_on(m, here, back, "back ")
                        else:
                            cleared, track, left_mm2 = True, None, pool_mm2
                            event("clear", f"{pool_mm2:.0f} mm^2 of film left, too shallow to suck immersed; stopped")
                    elif t - track.t0_s >= cfg.stall_s and idle_s < cfg.idle_s:
                        # a window: a pool the pump works on that has not shrunk by a fifth in it is fed
                        fed = track.on_ticks >= 0.15 * max(track.ticks, 1)
                        if m.area_mm2 > 0.8 * track.area_mm2 and fed:
                            at_top(m, f"{pool_mm2:.0f} mm^2 of pool is not shrinking")
                        else:
                            track.t0_s, track.area_mm2 = t, m.area_mm2
                    elif idle_s >= cfg.idle_s:  # deep blood that does not drain to this point
                        why = f"{pool_mm2:.0f} mm^2 of pool does not drain here, sweeping it"
                        replan(why, m, full_mask(monitor, m.mask))
                        idle_s = 0.0
                elif not cleared and track is not None and track.at(t)[3]:
                    if idle_s >= cfg.idle_s:
                        cleared, track, left_mm2 = True, None, pool_mm2
                        event("clear", f"{pool_mm2:.0f} mm^2 of blood is too shallow to suck immersed; stopped")
                    else:
                        drain(m, f"path done, {pool_mm2:.0f} mm^2 of pool left")
                elif not cleared and track is None:
                    drain(m, "resume")
            elif track is None:
                if ever_planned:
                    break
                replan("start", m)
        if not live and track is not None and track.at(t)[3]:
            break
        if track is None:
            target = tip
            pump = False
            if target is not None and cleared:  # hold lifted above the field
                target = np.r_[target[:2], z0 - float(tissue.max()) - 2.0]
        else:
            xy, z_open, sucking, _ = track.at(t)
            if not live:
                z, pump = z_open, sucking
            else:
                # level following on the measured surface; the tip lags, so clear the tissue under
                # where it is and where it heads as well as under the target
                ahead = track.at(t + cfg.tip_tau_s)[0]
                spots = [xy, ahead] if tip is None else [xy, ahead, tip[:2]]
                local = max(float(tissue[foot_cells(p)].max()) for p in spots)
                floor_z = z0 - local - cfg.floor_margin_mm
                s_now = surf.now()
                depth_est = -math.inf if s_now is None else s_now - local
                on_xy = tip is not None and float(np.linalg.norm(tip[:2] - xy)) < cfg.gate_xy_mm
                if not (sucking and on_xy):
                    pump = False
                elif isinstance(track, Dwell) and deep_near >= cfg.deep_ring_share:
                    # deep blood all round the tube, whatever the estimate says (it cannot know a
                    # bleed's inflow): the liquid is deep here, so the pump runs
                    pump = True
                elif isinstance(track, Dwell) and track.top:
                    track.acc += track.duty
                    pump = track.acc >= 1.0
                    track.acc -= float(pump)
                elif depth_est >= cfg.floor_margin_mm + (
                    cfg.pulse_below_bleed_mm if surf.inflow_mm3_s > 0 else cfg.pulse_below_mm
                ):
                    pump = True
                else:  # a shallow pool: short pulses while blood is seen around the tube
                    pump = blood_near and t - last_pulse_s >= cfg.pulse_period_s - 1e-9
                    if isinstance(track, Dwell):
                        track.shallow_ticks += 1
                    if pump:
                        last_pulse_s = t
                if isinstance(track, Dwell) and not on_xy and tip is not None:
                    # on the way to a dwell: up first, then across, clear of the tissue along the way
                    way = [tip[:2] + a * (xy - tip[:2]) for a in np.linspace(0.0, 1.0, 12)]
                    z = z0 - max(lift_elev, max(float(tissue[foot_cells(p)].max()) for p in way) + 1.5)
                    if tip[2] > z + 0.3:
                        xy = tip[:2].copy()
                elif isinstance(track, Dwell) and track.top:  # at the floor where the blood runs
                    z = floor_z
                elif sucking and s_now is not None:
                    z = min(z0 - s_now + cfg.depth_mm + cfg.drawdown_mm, floor_z)
                elif (
                    isinstance(track, Dwell) and blood_near
                ):  # no level left by the estimate, blood seen: pulses at the floor
                    z = floor_z
                else:
                    z = z0 - lift_elev
                if pump and tip is not None and abs(float(tip[2]) - z) > cfg.gate_z_mm:
                    pump = False  # still coming down to its height (it lags): it would suck air
                idle_s = 0.0 if pump or not sucking else idle_s + cfg.dt_s
                if isinstance(track, Dwell) and on_xy:
                    track.ticks += 1
                    track.on_ticks += int(pump)
            target = np.r_[xy, z]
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
        surf.tick(cfg.dt_s, pump, q_mm3_s)
        if tip is not None:
            touching = field.last_clearance_mm <= 0.0
            if touching and not contact:
                res.tissue_contacts += 1
            res.tissue_contact_s += cfg.dt_s * touching
            contact = touching
        if pump:  # immersed: the opening under the liquid's surface and above the tissue (truth)
            pump_ticks += 1
            ok = field.last_immersion_mm > 0 and field.last_clearance_mm > 0
            good_ticks += ok
            if not field.last_immersion_mm > 0:
                res.air_exposure_s += cfg.dt_s
        if res.time_to_clear_s is None and field.removed_fraction >= 0.98:
            res.time_to_clear_s = round(t, 3)
    res.duration_s = round(t, 3)
    res.removed_fraction = field.removed_fraction
    res.pump_on_s = round(pump_ticks * cfg.dt_s, 3)
    res.immersion_fraction = good_ticks / pump_ticks if pump_ticks else float("nan")
    return res
