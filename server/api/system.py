"""Health, status, state requests (enable/disable/home/reset/pause/resume/abort), jog, control lease."""
from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request, Response

from vertip.core.errors import InvalidInputError
from vertip.core.ik import ik_vertical
from vertip.server.deps import AppContext, ctx, require_control, require_token
from vertip.server.models import AbortRequest, ControlRequest, Empty, JogRequest
from vertip.server.recording import dumps, software_version
from vertip.server.states import Request as Req

public = APIRouter(tags=["system"])
router = APIRouter(prefix="/api", tags=["system"], dependencies=[Depends(require_token)])


@public.get("/api/health")
async def health(c: AppContext = Depends(ctx)):
    return {"ok": True, "version": software_version(), "mode": c.loop.rig.mode, "state": c.loop.state.value}


def full_status(c: AppContext, snap: dict | None = None) -> dict:
    snap = dict(snap if snap is not None else c.loop.snapshot)
    snap["loop"] = c.loop.loop_stats()
    snap["telemetry"] = c.hub.stats()
    snap["control"] = {"holder": c.lease.holder(), "lease_s": c.lease.lease_s}
    snap["viser_url"] = c.viser_url
    snap["events"] = list(c.loop.events)[-20:]
    return snap


@router.get("/status")
async def status(c: AppContext = Depends(ctx)):
    """Serialised at most once per tick and without FastAPI's generic encoder: 100 polls a
    second must not steal GIL time from the control tick."""
    holder = c.lease.holder()
    holder_id = None if holder is None else holder["client_id"]
    snap = c.loop.snapshot
    hit = c.status_cache
    # Identity of the kept snapshot object, not id(): an id can be reused once an object is freed.
    if hit is None or hit[0] is not snap or hit[1] != holder_id:  # new tick/request, or a new holder
        hit = (snap, holder_id, dumps(full_status(c, snap)).encode())
        c.status_cache = hit
    return Response(hit[2], media_type="application/json")


async def _do(c: AppContext, req: Req, payload=None) -> dict:
    return full_status(c, await c.loop.request(req, payload))


@router.post("/enable")
async def enable(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.ENABLE)


@router.post("/disable")
async def disable(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.DISABLE)


@router.post("/home")
async def home(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.HOME)


@router.post("/reset")
async def reset(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.RESET)


@router.post("/pause")
async def pause(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.PAUSE)


@router.post("/resume")
async def resume(body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(require_control)):
    return await _do(c, Req.RESUME)


@router.post("/abort")
async def abort(body: AbortRequest | None = None, c: AppContext = Depends(ctx)):
    """Anyone with the token may abort (no lease needed); applied on the next tick."""
    return await _do(c, Req.ABORT, {"reason": (body.reason if body else "operator")})


@router.post("/jog")
async def jog(body: JogRequest, c: AppContext = Depends(ctx), _=Depends(require_control)):
    loop = c.loop
    if (body.delta_mm is None) == (body.target_mm is None):
        raise InvalidInputError("give exactly one of delta_mm (relative step) or target_mm (absolute)")
    if body.delta_mm is not None:
        d = np.asarray(body.delta_mm, float)
        if np.any(np.abs(d) > 20.0):
            e = InvalidInputError(f"delta_mm components must be within +-20 mm per jog, got {d.tolist()}")
            e.field = "delta_mm"
            raise e
        target = loop.reference_tip() + d
    else:
        target = np.asarray(body.target_mm, float)
    ik = ik_vertical(loop.geometry, target, project=True)
    reached = np.asarray(ik.tip_mm, float)
    await loop.request(Req.JOG, {"target_mm": reached, "speed_mm_s": min(body.speed_mm_s, c.config.jog_speed_max_mm_s)})
    return {"target_mm": reached.tolist(), "requested_mm": target.tolist(), "reachable": bool(ik.reachable),
            "projected_mm": float(ik.projection_mm), "speed_mm_s": min(body.speed_mm_s, c.config.jog_speed_max_mm_s)}


@router.get("/control")
async def control_get(c: AppContext = Depends(ctx)):
    return {"holder": c.lease.holder(), "lease_s": c.lease.lease_s}


@router.post("/control/acquire")
async def control_acquire(body: ControlRequest, c: AppContext = Depends(ctx)):
    return {"holder": c.lease.acquire(body.client_id, body.name), "lease_s": c.lease.lease_s}


@router.post("/control/release")
async def control_release(body: ControlRequest, c: AppContext = Depends(ctx)):
    c.lease.release(body.client_id)
    return {"holder": c.lease.holder(), "lease_s": c.lease.lease_s}


@router.post("/control/heartbeat")
async def control_heartbeat(body: ControlRequest, c: AppContext = Depends(ctx)):
    ok = c.lease.heartbeat(body.client_id)
    return {"holder": c.lease.holder(), "lease_s": c.lease.lease_s, "renewed": ok}
