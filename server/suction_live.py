"""Live suction on the console (issue 14): the drain strategy beside the endoscope hub.

POST /api/suction/start with ``strategy: "live"`` starts a live run (``make_live_spec``: the
run's reference is not a path but the strategy's newest target) and a ``LiveSuction``: a worker
thread in the API process (never the control thread: the strategy re-plans and does heavy
numpy), ``period_s`` apart. Each iteration (``step``) feeds the strategy
(core/suction/live_strategy.py, the same object the bench's simulated loop runs) the hub's
newest BloodMeasurement with the frame it was made on and the tip as the rig knows it, asks it
for the target and the pump, and hands the step a ``TargetInput`` (``loop.submit_input``: in this
process or over the control process's pipe). The step reads the newest once per tick, moves the
reference toward it at a bounded speed, holds on a stale one, records the strategy's decisions
as events and ends the run when the strategy measures the field clear (server/control/live_run.py).

The strategy needs the site's tissue map (a scan of the empty site: the simulator's field has
one; on a rig without one the start is refused with a 422 and strategy "path" remains). The
worker idles while the run is paused, and ends once its run is no longer the loop's (done,
aborted, faulted, replaced); a new suction start ends it first.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vertip.core.suction.live_config import LiveConfig
from vertip.core.suction.live_masks import TissueMap
from vertip.core.suction.live_strategy import LiveStrategy
from vertip.server.control.inputs import TargetInput
from vertip.server.runs import RunSpec

PERIOD_S = 0.05  # the strategy's tick (its dwell and pulse bookkeeping counts these)
# the tip's tracking error on the console (~0.5 mm) is the bench plant's floor margin: keep twice that
FLOOR_MARGIN_MM = 1.0
XY_ERROR_MM = 0.7  # ... and it stands up to ~0.7 mm beside its target in x, y: over a slope, the floor beside counts
SEEN_WITHIN_S = 10.0  # the run must show in the loop's snapshot by then
EVENTS_SENT = 16  # the newest decisions each target carries (the step records each once)
RECENT_SHOWN = 5  # the newest decisions the console's status shows


def live_config(geometry: Any, body: Any) -> LiveConfig:
    """The strategy's settings for a start request: flow, depth, speed as given; the console's
    tick; the run's t_max; continuous: keep watching after the field is clear."""
    kw: dict[str, Any] = {"dt_s": PERIOD_S, "footprint_mm": float(geometry.suction_channel_mm)}
    kw["floor_margin_mm"] = FLOOR_MARGIN_MM
    kw["xy_error_mm"] = XY_ERROR_MM
    kw["continuous"] = bool(body.continuous)
    kw["t_max_s"] = float(body.t_max_s)
    if body.flow_ml_min is not None:
        kw["flow_ml_min"] = float(body.flow_ml_min)
    if body.depth_mm is not None:
        kw["depth_mm"] = float(body.depth_mm)
    if body.speed_mm_s is not None:
        kw["max_tip_speed_mm_s"] = float(body.speed_mm_s)
    return LiveConfig(**kw)


def make_live_spec(start_mm: Any, cfg: LiveConfig, body: Any, client_id: str, tissue: dict[str, Any]) -> RunSpec:
    """A live suction run: it starts where the tip is (``start_mm``, RCM mm) and lasts at most
    ``cfg.t_max_s``; its reference comes from the strategy's targets (``meta["live"]``)."""
    p = np.asarray(start_mm, float).reshape(3)
    return RunSpec(
        kind="suction",
        name="suction-live",
        t_s=np.array([0.0, cfg.t_max_s]),
        points_mm=np.stack([p, p]),
        duration_s=cfg.t_max_s,
        origin=body.origin,
        client_id=client_id,
        pump=True,
        meta={
            "live": {"speed_mm_s": cfg.max_tip_speed_mm_s, "t_max_s": cfg.t_max_s, "continuous": cfg.continuous},
            "flow_ml_min": cfg.flow_ml_min,
            "depth_mm": cfg.depth_mm,
            "stop_when_cleared": None,  # the strategy says when the field is clear
            "tissue_map": {"shape": list(np.shape(tissue["floor_mm"])), "cell_mm": float(tissue["cell_mm"])},
        },
    )


def make_strategy(homography: Any, frame_size: tuple[int, int], geometry: Any, tissue: dict[str, Any], cfg: LiveConfig):
    """The strategy for the endoscope's frames (the hub's monitor geometry: same homography and size)."""
    return LiveStrategy(
        homography,
        work_plane_z_mm=float(geometry.work_plane_z_mm),
        tissue=TissueMap.from_dict(tissue),
        config=cfg,
        frame_size=frame_size,
    )


class LiveSuction:
    """One live suction run's strategy, fed by the hub, feeding the step."""

    def __init__(
        self,
        loop: Any,
        hub: Any,
        strategy: LiveStrategy,
        *,
        run_id: str,
        clock: Callable[[], float] = time.monotonic,
        period_s: float = PERIOD_S,
    ):
        self.loop, self.hub, self.strategy, self.run_id = loop, hub, strategy, run_id
        self.clock, self.period_s = clock, float(period_s)
        self.started_s = clock()  # the strategy's events are stamped on this clock (step's ``now``)
        self.ended: str | None = None
        self.observed = 0  # measurements fed to the strategy
        self.last_target: TargetInput | None = None
        self.error: str | None = None
        self._last_m: Any = None
        self._last_t: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        """Run ``step`` on a daemon thread every ``period_s`` until the run ends."""
        self._thread = threading.Thread(target=self._run, name="suction-live", daemon=True)
        self._thread.start()

    def end(self, why: str, level: str = "info") -> None:
        """Stop (idempotent): no target is submitted afterwards; logged in the console's events."""
        if self.ended is None:
            self.ended = why
            snap = getattr(self.loop, "snapshot", None) or {}
            events = getattr(self.loop, "events", None)
            if events is not None:
                msg = f"live suction of run {self.run_id} ended: {why}"
                events.append({"t_s": snap.get("t_s", 0.0), "level": level, "kind": "live", "message": msg})
        self._stop.set()

    def status(self) -> dict[str, Any]:
        """What the console shows: active, the run, measurements fed, cleared, the last decision, why it ended."""
        s = self.strategy
        return {
            "active": self.ended is None,
            "run_id": self.run_id,
            "observed": self.observed,
            "cleared": bool(s.cleared),
            "decisions": len(s.events),
            "last_decision": None if not s.events else dict(s.events[-1]),
            # the page lists these, newest last; t_s on the strategy's clock, t_run_s since this session began
            "recent": [{**e, "t_run_s": round(e["t_s"] - self.started_s, 3)} for e in s.events[-RECENT_SHOWN:]],
            "ended": self.ended,
            "error": self.error,
        }

    def _why_ended(self) -> str:
        """'the run ended (aborted)': its state from the loop, when it knows it."""
        try:
            info = self.loop.run_info(self.run_id) or {}
        except Exception:  # (a pipe call on `serve`: the reason is only for the operator)
            info = {}
        return f"the run ended ({info['state']})" if info.get("state") else "the run ended"

    def _run_now(self) -> tuple[bool, bool]:
        """(the run is the loop's active one, the loop is RUNNING it)."""
        snap = getattr(self.loop, "snapshot", None) or {}
        run = snap.get("run") or {}
        mine = run.get("run_id") == self.run_id
        return mine, mine and snap.get("state") == "RUNNING"

    def step(self, now: float) -> TargetInput | None:
        """One iteration at ``now`` (the loop's clock): the newest measurement in, the target out."""
        if self.ended is not None:
            return None
        m, rgb = self.hub.measured()
        snap = getattr(self.loop, "snapshot", None) or {}
        tip = snap.get("tip_mm")
        tip = None if tip is None else np.asarray(tip, float).reshape(3)
        s = self.strategy
        if m is not None and m is not self._last_m and rgb is not None:
            self._last_m = m
            s.observe(m, rgb, now, tip)
            self.observed += 1
        dt = self.period_s if self._last_t is None else max(0.0, now - self._last_t)
        self._last_t = now
        cmd = s.command(now, tip, dt)
        s.advance(dt, cmd.pump_on)
        if cmd.target_mm is None:
            return None
        events = tuple((int(e["n"]), str(e["kind"]), str(e["message"])) for e in s.events[-EVENTS_SENT:])
        x, y, z = (float(v) for v in cmd.target_mm)
        target = TargetInput(
            t_s=float(now), run_id=self.run_id, target_mm=(x, y, z), pump_on=cmd.pump_on, clear=s.done, events=events
        )
        self.loop.submit_input(target)
        self.last_target = target
        return target

    def _run(self) -> None:
        seen, started = False, self.clock()
        while not self._stop.is_set():
            t0 = self.clock()
            mine, running = self._run_now()
            seen = seen or mine
            if seen and not mine:
                self.end(self._why_ended())
                return
            if not seen and t0 - started > SEEN_WITHIN_S:
                self.end(f"run {self.run_id} never showed as running", "warning")
                return
            if running:
                self.hub.touch()  # the hub's threads stop when nobody watches: keep it measuring
                try:
                    self.step(t0)
                except Exception as exc:  # a bug or bad frame: stop feeding; the step holds, then t_max ends it
                    self.error = f"{type(exc).__name__}: {exc}"
                    self.end(f"the strategy failed: {self.error}; the run holds still, pump off", "warning")
                    return
            self._stop.wait(max(0.0, self.period_s - (self.clock() - t0)))


def end_live(c: Any, why: str) -> None:
    """End the live session (a new suction start, shutdown)."""
    s = getattr(c, "live_suction", None)
    if s is not None:
        s.end(why)


def live_status(c: Any) -> dict[str, Any] | None:
    """The current (or last) live session's status; None if none was started."""
    s = getattr(c, "live_suction", None)
    return None if s is None else s.status()
