"""The two decision steps of the live strategy (live_strategy.py), pure: per frame and per tick."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from .live_masks import area_mm2, blood_within, deep_elsewhere, full_mask, pool_of
from .live_targets import Dwell
from .monitor import BloodMeasurement

if TYPE_CHECKING:
    from .live_strategy import LiveStrategy


def observe(s: LiveStrategy, m: BloodMeasurement) -> None:
    """A frame: the level estimate, and the drain decisions (a new dwell, a sweep, cleared)."""
    cfg, mon, t, tip = s.cfg, s.monitor, s.t, s.tip
    pool_mm2 = area_mm2(mon, m.mask)
    target_xy = None if s.track is None else s.track.at(t)[0]
    hidden = None
    near_r = 1.15 * mon.tip_radius_mm + 3.0
    if tip is not None:
        hidden = s._d_tip(tip) <= 1.15 * mon.tip_radius_mm + 0.5
    s.deep_near = s.ring_deep(m)
    s.blood_near = tip is not None and blood_within(m.mask, mon, tip[:2], near_r)
    s.surf.measure(m.mask, pool_of(m.mask, s.tissue_px, mon, target_xy, s.map), hidden, s.tissue_px)
    track = s.track
    if pool_mm2 < cfg.pool_min_mm2 and not s.cleared:
        s._clear(pool_mm2, f"measured blood {pool_mm2:.0f} mm^2 ({100 * m.remaining_fraction:.1f}% of the start)")
    elif (
        s.cleared
        and pool_mm2 > max(cfg.pool_min_mm2, 1.5 * s.left_mm2 + 20.0)
        and area_mm2(mon, m.opaque) >= cfg.rebleed_deep_mm2  # new blood is deep: a film gathering again is not
    ):
        s.cleared, s.done = False, False
        s.shallow_basins.clear()
        s.replan(f"bleeding again ({pool_mm2:.0f} mm^2 of pool)", m)
        s.drain(m, "bleeding again")
    elif not s.cleared and not s.ever_planned:
        s.replan("start", m)  # the operator's plan of everything measured
        s.drain(m, "start")
    elif not s.cleared and isinstance(track, Dwell) and track.top:
        if t - track.t0_s >= cfg.top_s:
            s.drain(m, f"{pool_mm2:.0f} mm^2 of blood below the bleed")
        elif t - track.t0_s >= cfg.gate_s and s.deep_near < cfg.dry_ring_share:
            s.drain(m, f"no deep blood left at the bleed, {pool_mm2:.0f} mm^2 below it")
    elif not s.cleared and isinstance(track, Dwell):
        # the tube hides the blood in its disk: look in the ring around it too
        near = blood_within(m.mask, mon, track.xy, near_r)
        here = int(s.basin[s._cell(track.xy)])
        other = deep_elsewhere(m.opaque, mon, s.px_basin, {here} | s.shallow_basins, cfg.move_min_mm2)
        if not near:
            s.drain(m, "the pool here is gone")
        elif (
            other is not None
            and track.shallow_ticks * cfg.dt_s >= cfg.film_s
            and area_mm2(mon, other) > s.own_mm2(m.opaque, track.xy)
        ):
            # a shallow pool here, more deep blood in another catchment: the film joining them
            # hardly flows, so that pool is drained from its own low point (and this one is not
            # gone back to for its film: opacity flickers, it ping-ponged)
            s.move_on(m, here, other, "")
        elif s.deep_near < cfg.dry_ring_share and s.film_stalled(track, s.own_mm2(m.mask, track.xy)):
            back = deep_elsewhere(m.opaque, mon, s.px_basin, {here}, cfg.move_min_mm2)
            if back is not None:  # a basin left for its film shows deep blood again
                s.shallow_basins.clear()
                s.move_on(m, here, back, "back ")
            else:
                s._clear(pool_mm2, f"{pool_mm2:.0f} mm^2 of film left, too shallow to suck immersed; stopped")
        elif t - track.t0_s >= cfg.stall_s and s.idle_s < cfg.idle_s:
            # a window: a pool the pump works on that has not shrunk by a fifth in it is fed
            fed = track.on_ticks >= 0.15 * max(track.ticks, 1)
            if m.area_mm2 > 0.8 * track.area_mm2 and fed:
                s.at_top(m, f"{pool_mm2:.0f} mm^2 of pool is not shrinking")
            else:
                track.t0_s, track.area_mm2 = t, m.area_mm2
        elif s.idle_s >= cfg.idle_s:  # deep blood that does not drain to this point
            s.replan(f"{pool_mm2:.0f} mm^2 of pool does not drain here, sweeping it", m, full_mask(mon, m.mask))
            s.idle_s = 0.0
    elif not s.cleared and track is not None and track.at(t)[3]:
        if s.idle_s >= cfg.idle_s:
            s._clear(pool_mm2, f"{pool_mm2:.0f} mm^2 of blood is too shallow to suck immersed; stopped")
        else:
            s.drain(m, f"path done, {pool_mm2:.0f} mm^2 of pool left")
    elif not s.cleared and track is None:
        s.drain(m, "resume")


def command(s: LiveStrategy, dt_s: float) -> tuple[np.ndarray | None, bool]:
    """The tick: (tip target (x, y, z) RCM mm or None, pump on)."""
    cfg, t, tip, track, z0 = s.cfg, s.t, s.tip, s.track, s.z0
    lift_elev = float(s.tissue.max()) if s.lift_elev is None else s.lift_elev
    if track is None:
        if tip is None:
            return None, False
        # hold where the last target was (following the measured tip let it drift: the tracking
        # error moved the target, which moved the tip, into the container's wall), lifted to the
        # travel height over the tissue there, which the rig can reach (the field's highest tissue,
        # the wall, it cannot: the reference went out of reach and the tip swung)
        xy = tip[:2].copy() if s.last_xy is None else s.last_xy
        here = float(s.tissue[s.foot_cells(xy, cfg.xy_error_mm)].max()) + 1.5
        z = z0 - max(lift_elev, here) if s.cleared else float(tip[2])
        return np.r_[xy, z], False
    xy, _z_open, sucking, _ = track.at(t)
    # level following on the measured surface; the tip lags, so clear the tissue under where it
    # is and where it heads as well as under the target
    ahead = track.at(t + cfg.tip_tau_s)[0]
    spots = [xy, ahead] if tip is None else [xy, ahead, tip[:2]]
    local = max(float(s.tissue[s.foot_cells(p)].max()) for p in spots)
    # the floor over the opening widened by the tip's xy error: on a slope the tissue beside the
    # target is higher, and a tip 0.5 mm off at the floor margin touched it
    local_err = max(float(s.tissue[s.foot_cells(p, cfg.xy_error_mm)].max()) for p in spots)
    floor_z = z0 - local_err - cfg.floor_margin_mm
    s_now = s.surf.now()
    depth_est = -math.inf if s_now is None else s_now - local
    on_xy = tip is not None and float(np.linalg.norm(tip[:2] - xy)) < cfg.gate_xy_mm
    if not (sucking and on_xy):
        pump = False
    elif isinstance(track, Dwell) and s.deep_near >= cfg.deep_ring_share:
        # deep blood all round the tube, whatever the estimate says (it cannot know a bleed's
        # inflow): the liquid is deep here, so the pump runs
        pump = True
    elif isinstance(track, Dwell) and track.top:
        track.acc += track.duty
        pump = track.acc >= 1.0
        track.acc -= float(pump)
    elif depth_est >= cfg.floor_margin_mm + (
        cfg.pulse_below_bleed_mm if s.surf.inflow_mm3_s > 0 else cfg.pulse_below_mm
    ):
        pump = True
    else:  # a shallow pool: short pulses while blood is seen around the tube
        pump = s.blood_near and t - s.last_pulse_s >= cfg.pulse_period_s - 1e-9
        if isinstance(track, Dwell):
            track.shallow_ticks += 1
        if pump:
            s.last_pulse_s = t
    travel = (not on_xy) if isinstance(track, Dwell) else not sucking  # (a sweep's lead-in or a gap in its path)
    if travel and tip is not None:
        # on the way to a dwell or a path: up first, then across, clear of the tissue along the way
        # (a sweep's lead-in crossed the ridge between two pools at the travel height, under the ridge);
        # a path's target moves on: look 1 s ahead along it
        far = xy if isinstance(track, Dwell) else track.at(t + 1.0)[0]
        a = np.linspace(0.0, 1.0, 12)[:, None]
        way = np.vstack([tip[:2] + a * (xy - tip[:2]), xy + a * (far - xy)])
        over_way = max(float(s.tissue[s.foot_cells(p, cfg.xy_error_mm)].max()) for p in way) + 1.5
        z = z0 - max(lift_elev, over_way)
        if tip[2] > z + 0.3 and tip[2] > z0 - over_way:  # not up yet, nor clear of the tissue on the way
            if tip[2] < s.rise[0] - 0.05:  # still rising
                s.rise = (float(tip[2]), t)
            if t - s.rise[1] < cfg.rise_stall_s:
                # straight up from where the rise began (re-reading the noisy tip each tick walked
                # the target sideways, on a slope into the tissue)
                if s.rise_xy is None or float(np.linalg.norm(s.rise_xy - tip[:2])) > 2.0:
                    s.rise_xy = tip[:2].copy()
                xy = s.rise_xy
            # else: it rises no further (a rig's reach): across from as high as it goes
        else:
            s.rise, s.rise_xy = (math.inf, t), None
    elif isinstance(track, Dwell) and track.top:  # at the floor where the blood runs
        z = floor_z
    elif sucking and s_now is not None:
        z = min(z0 - s_now + cfg.depth_mm + cfg.drawdown_mm, floor_z)
    elif isinstance(track, Dwell) and s.blood_near:  # no level left by the estimate, blood seen: pulses at the floor
        z = floor_z
    else:
        z = z0 - lift_elev
    if pump and tip is not None and abs(float(tip[2]) - z) > cfg.gate_z_mm:
        pump = False  # still coming down to its height (it lags): it would suck air
    if pump or not sucking:
        s.idle_s = 0.0
    elif on_xy or not isinstance(track, Dwell):  # (on the way to a dwell is not idle: a rig's tip travels)
        s.idle_s += dt_s
    if isinstance(track, Dwell) and on_xy:
        if track.ticks == 0 and t - track.t0_s > cfg.arrive_s:  # a long way there: its clock starts on arrival
            track.t0_s = t
        track.ticks += 1
        track.on_ticks += int(pump)
    s.last_xy = np.asarray(xy, float).copy()
    return np.r_[xy, z], bool(pump)
