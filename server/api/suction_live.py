"""POST /api/suction/start with strategy "live" (server/suction_live.py): checks, the run, the worker."""

from __future__ import annotations

import asyncio
from typing import Any

from vertip.server.deps import AppContext
from vertip.server.errors import StateConflict, field_error


async def start_live(c: AppContext, body: Any, client_id: str, *, has_endoscope: bool) -> dict[str, Any]:
    """Start a live suction run (201 body: run id, recording, run). 422 naming the field to fix:
    a plan_id given, no endoscope, no tissue map, an uncalibrated endoscope; 409 without a tip estimate."""
    from vertip.server.api.suction_field import tissue_map_of
    from vertip.server.endoscope_stream import hub_of
    from vertip.server.states import Request as Req
    from vertip.server.suction_continuous import end_continuous
    from vertip.server.suction_live import LiveSuction, end_live, live_config, make_live_spec, make_strategy

    if body.plan_id is not None:
        raise field_error(
            "strategy 'live' decides on the live measurement, not on a plan: leave out plan_id, or use strategy 'path'",
            "plan_id",
        )
    if not has_endoscope:
        raise field_error(
            "strategy 'live' measures the blood on the endoscope's frames: this rig has no endoscope; "
            "use strategy 'path' with a plan on an uploaded image",
            "strategy",
        )
    aloop = asyncio.get_running_loop()
    tissue = await aloop.run_in_executor(c.executor, tissue_map_of, c)  # blocking (a pipe call on `serve`)
    if tissue is None:
        raise field_error(
            "strategy 'live' drains each pool from its lowest point on the site's tissue map (a scan of the empty "
            "site), and this rig has none: use strategy 'path' with a plan_id",
            "strategy",
        )
    rgb, calib = await aloop.run_in_executor(c.executor, c.loop.capture_endoscope)
    if calib is None:
        raise field_error(
            "strategy 'live' needs the endoscope calibrated to the work surface "
            "(POST /api/suction/calibration with >= 4 points)",
            "strategy",
        )
    tip = (getattr(c.loop, "snapshot", None) or {}).get("tip_mm")
    if tip is None:
        state = str((getattr(c.loop, "snapshot", None) or {}).get("state", "?"))
        raise StateConflict("no tip estimate yet: home and wait for tracking first", state=state, needed=("READY",))
    geometry = c.config.geometry
    cfg = live_config(geometry, body)
    h, w = rgb.shape[:2]
    strategy = await aloop.run_in_executor(c.executor, make_strategy, calib, (w, h), geometry, tissue, cfg)
    end_continuous(c, "a new suction run was requested")  # one motion at a time
    end_live(c, "a new suction run was requested")
    spec = make_live_spec(tip, cfg, body, client_id, tissue)
    snap = await c.loop.request(Req.RUN, spec)
    rid = snap["run"]["run_id"]
    hub = hub_of(c)
    hub.watch_run(rid, {"_request": None, "plan_id": None})  # measured blood -> the strategy, the record
    c.live_suction = session = LiveSuction(c.loop, hub, strategy, run_id=rid)
    session.start()
    return {"run_id": rid, "recording_id": snap["run"]["recording_id"], "run": snap["run"], "strategy": "live"}
