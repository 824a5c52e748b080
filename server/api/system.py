"""Health, status, state requests (enable/disable/home/reset/pause/resume/abort), jog, control lease."""

from __future__ import annotations

import numpy as np
from fastapi import APIRouter, Depends, Request, Response

from vertip.core.ik import ik_vertical
from vertip.server.auth import lease_of
from vertip.server.deps import AppContext, ctx, lease_header, require_token, take_control
from vertip.server.errors import field_error
from vertip.server.models import AbortRequest, ControlRequest, Empty, JogRequest, ReleaseRequest
from vertip.server.recording import dumps, software_version
from vertip.server.states import Request as Req
from vertip.server.suction_continuous import continuous_status, end_continuous
from vertip.server.suction_live import live_status

public = APIRouter(tags=["system"])
router = APIRouter(prefix="/api", tags=["system"], dependencies=[Depends(require_token)])


@public.get("/api/health")
async def health(c: AppContext = Depends(ctx)):
    """Liveness without a token: ok, software version, rig mode, state."""
    return {"ok": True, "version": software_version(), "mode": c.loop.rig.mode, "state": c.loop.state.value}


def full_status(c: AppContext, snap: dict | None = None) -> dict:
    """The loop snapshot plus loop and telemetry statistics, the control holder, the viser URL and the last 20
    events."""
    snap = dict(snap if snap is not None else c.loop.snapshot)
    snap["loop"] = c.loop.loop_stats()
    snap["telemetry"] = c.hub.stats()
    if c.loop_lag is not None:
        snap["telemetry"]["event_loop"] = c.loop_lag.stats()
    snap["control"] = {"holder": c.lease.holder(), "lease_s": c.lease.lease_s}
    snap["viser_url"] = c.viser_url
    snap["events"] = list(c.loop.events)[-20:]
    snap["suction_continuous"] = continuous_status(c)
    snap["suction_live"] = live_status(c)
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
    end_continuous(c, f"{req.value} requested")  # before any await: a re-plan in progress starts nothing after it
    return full_status(c, await c.loop.request(req, payload))


@router.post("/enable")
async def enable(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Enable the actuators (torque on); returns the full status. 409 when another client holds control or the state
    does not allow it."""
    take_control(c, request)
    return await _do(c, Req.ENABLE)


@router.post("/disable")
async def disable(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Disable the actuators (torque off); returns the full status. 409 when another client holds control or the state
    does not allow it."""
    take_control(c, request)
    return await _do(c, Req.DISABLE)


@router.post("/home")
async def home(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Start homing; returns the full status. 409 when another client holds control or the state does not allow it."""
    take_control(c, request)
    return await _do(c, Req.HOME)


@router.post("/reset")
async def reset(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Clear a FAULT; returns the full status. 409 when another client holds control or the state does not allow it."""
    take_control(c, request)
    return await _do(c, Req.RESET)


@router.post("/servos/reboot")
async def reboot_servos(
    request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Reboot the cable servos (Dynamixel reboot instruction): clears a hardware error (overload,
    overheating) that only a reboot clears. Allowed in FAULT or DISABLED; then reset and home."""
    take_control(c, request)
    return await _do(c, Req.REBOOT)


@router.post("/pause")
async def pause(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Pause the current run, holding position; returns the full status. 409 when another client holds control or the
    state does not allow it."""
    take_control(c, request)
    return await _do(c, Req.PAUSE)


@router.post("/resume")
async def resume(request: Request, body: Empty | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Resume a paused run under the caller's lease; returns the full status. 409 when another client holds control or
    the state does not allow it."""
    take_control(c, request)  # the loop rebinds the resumed run to this holder (its heartbeat keeps it going)
    return await _do(c, Req.RESUME)


@router.post("/abort")
async def abort(body: AbortRequest | None = None, c: AppContext = Depends(ctx)):
    """Anyone with the token may abort (no lease needed); applied on the next tick."""
    return await _do(c, Req.ABORT, {"reason": (body.reason if body else "operator")})


@router.post("/jog")
async def jog(request: Request, body: JogRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Move the tip by ``delta_mm`` or to ``target_mm`` (RCM frame, mm) at ``speed_mm_s`` (capped); returns the reached
    and requested targets (mm). 422 unless exactly one is given or when no pose reaches it; 409 when another client
    holds control or the state does not allow it."""
    take_control(c, request)
    end_continuous(c, "jog requested")
    loop = c.loop
    if (body.delta_mm is None) == (body.target_mm is None):
        raise field_error(
            "give exactly one of delta_mm (relative step) or target_mm (absolute)",
            "delta_mm" if body.delta_mm is not None else "target_mm",
        )
    if body.delta_mm is not None:
        target = loop.reference_tip() + np.asarray(body.delta_mm, float)
    else:
        target = np.asarray(body.target_mm, float)
    ik = ik_vertical(loop.geometry, target, project=True)
    reached = np.asarray(ik.tip_mm, float)
    if not np.all(np.isfinite(reached)):
        raise field_error(
            f"no verticalised pose reaches {target.tolist()} mm", "target_mm" if body.target_mm else "delta_mm"
        )
    speed = min(body.speed_mm_s, c.config.jog_speed_max_mm_s)
    await loop.request(Req.JOG, {"target_mm": reached, "speed_mm_s": speed})
    return {
        "target_mm": reached.tolist(),
        "requested_mm": target.tolist(),
        "reachable": bool(ik.reachable),
        "projected_mm": float(ik.projection_mm),
        "speed_mm_s": speed,
    }


def _control(c: AppContext, extra: dict | None = None) -> dict:
    return {"holder": c.lease.holder(), "lease_s": c.lease.lease_s, **(extra or {})}


@router.get("/control")
async def control_get(c: AppContext = Depends(ctx)):
    """Who holds control: public short id and display name (never the lease secret)."""
    return _control(c)


@router.post("/control/acquire")
async def control_acquire(
    request: Request, body: ControlRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Take the control lease. The answer's ``lease`` is the secret: send it as ``X-Lease`` with
    every moving request and heartbeat; it is shown to nobody else. Renew with your X-Lease."""
    holder, secret = c.lease.acquire(body.client_id or "client", body.name, lease_of(request.headers))
    return _control(c, {"holder": holder, "lease": secret})


@router.post("/control/release")
async def control_release(
    request: Request, body: ReleaseRequest | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Release the caller's control lease; returns the holder now (none). 409 when another client holds it."""
    c.lease.release(lease_of(request.headers))
    return _control(c)


@router.post("/control/heartbeat")
async def control_heartbeat(
    request: Request, body: ReleaseRequest | None = None, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Renew the lease (X-Lease); ``renewed`` is false when it is not the holder's."""
    ok = c.lease.heartbeat(lease_of(request.headers))
    return _control(c, {"renewed": ok})
