"""GET /api/suction/summary/{run_id}: after a suction run (completed or aborted), what it did.

Made from the blood the live view measured during the run (core/suction/summary.py): removed
fraction over time, time to clear, estimated removed volume, what the pump drew, immersion and
air exposure. 404 for a run that is not a watched suction run.
"""

from __future__ import annotations

from fastapi import APIRouter, Depends

from vertip.server.deps import AppContext, ctx
from vertip.server.errors import NotFound

router = APIRouter(prefix="/summary")


def _end_reason(c: AppContext, run_id: str) -> str:
    for ev in reversed(list(getattr(c.loop, "events", ()))):
        if ev.get("kind") == "run_end" and run_id in ev.get("message", ""):
            return ev["message"].split(": ", 1)[-1]
    return ""


@router.get("/{run_id}")
async def suction_summary(run_id: str, c: AppContext = Depends(ctx)):
    """End-of-run summary of a suction run measured on the live endoscope view (blood area in mm^2 and
    fraction removed, times in s, volumes in ml, end reason). 404 for an unknown or unmeasured run."""
    info = c.loop.run_info(run_id)
    if info is None or info.get("kind") != "suction":
        raise NotFound(f"no suction run {run_id!r} (GET /api/runs lists the runs)")
    hub = getattr(c, "endoscope_hub", None)
    s = (
        None
        if hub is None
        else hub.summary(
            run_id,
            status=info["state"],
            reason=_end_reason(c, run_id),
            time_s=float(info.get("t_s") or 0.0),
            work_plane_z_mm=c.config.geometry.work_plane_z_mm,
        )
    )
    if s is None:
        raise NotFound(
            f"run {run_id!r} was not measured on the live endoscope view (an uploaded image has no "
            "live measurement): its recording has the run"
        )
    return {"run_id": run_id, **s.to_dict()}
