"""Settings of live suction (the strategy, live_strategy.py, and its simulated loop, live.py)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class LiveConfig:
    """Settings of a simulated suction run: flow ml/min, lengths mm (RCM frame), times s, rates Hz;
    ``mode`` "live" (closed on the monitor) or "paper" (open-loop schedule)."""

    mode: str = "live"  # "live" | "paper"
    flow_ml_min: float = 80.0
    depth_mm: float = 1.0  # planned immersion under the surface
    floor_margin_mm: float = 0.5
    xy_error_mm: float = 0.0  # the tip's xy tracking error: the floor is the tissue under the opening widened by this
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
    arrive_s: float = 0.5  # live: a dwell reached later than this (a rig's tip travels) starts its clock on arrival
    rise_stall_s: float = 0.5  # live: travelling up to the lift height, risen no further in this long -> go across
    rebleed_deep_mm2: float = 20.0  # live: cleared, bleeding again needs this much deep (opaque) blood measured

    def plan_kwargs(self) -> dict[str, Any]:
        """The planner's settings these give (``plan_suction`` keywords): the paper's single pass
        and the live re-plans plan with the same flow, depth, margins and speed."""
        return {
            "flow_ml_min": self.flow_ml_min,
            "depth_mm": self.depth_mm,
            "floor_margin_mm": self.floor_margin_mm,
            "initial_height_mm": self.assumed_height_mm,
            "footprint_mm": self.footprint_mm,
            "max_tip_speed_mm_s": self.max_tip_speed_mm_s,
        }


DEFAULT_LIVE_CONFIG = LiveConfig()
