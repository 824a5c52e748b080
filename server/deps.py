"""Shared FastAPI dependencies: the app context, the token check, the control lease."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fastapi import Header, Request

from vertip.server.auth import LEASE_RE, Lease, check_token, lease_of
from vertip.server.config import ServerConfig
from vertip.server.telemetry import Hub


@dataclass
class AppContext:
    """What route handlers share: config, control loop, lease, telemetry hub, scene, replays, suction store and
    executors."""

    config: ServerConfig
    loop: Any  # ControlLoop
    lease: Lease
    hub: Hub
    scene: Any = None
    replays: dict[str, Any] = field(default_factory=dict)
    suction: Any = None
    executor: Any = None  # planning executor
    viser_url: str | None = None
    pool: Any = None  # simulator blood pool (sim only)
    endoscope_hub: Any = None  # live endoscope view and blood measurement (created on first use)
    endoscope_frames: Any = None  # in-process mode: endoscope frames into run recordings
    planner: Any = None  # process pool for suction planning (created on first plan)
    # GET /api/status body for (snapshot object, lease holder); the snapshot is kept, not its id()
    status_cache: tuple | None = None
    loop_lag: Any = None  # server/loop_lag.py: how late this process's event loop runs (telemetry fan-out)
    continuous: Any = None  # server/suction_continuous.py: the current (or last) continuous suction session
    live_suction: Any = None  # server/suction_live.py: the current (or last) live suction session


# Dependencies are async on purpose: FastAPI runs sync ones in its threadpool, one thread hop
# per dependency per request (100 status polls a second made that a visible cost).
async def ctx(request: Request) -> AppContext:
    """FastAPI dependency: the app's AppContext."""
    return request.app.state.ctx


async def require_token(request: Request) -> None:
    """The operator token; a request carrying the holder's X-Lease also renews the lease."""
    c: AppContext = request.app.state.ctx
    check_token(c.config.token, request.headers, request.query_params)
    s = request.headers.get("x-lease")
    if s and LEASE_RE.match(s):
        c.lease.heartbeat(s)


async def lease_header(
    x_lease: str | None = Header(
        None,
        alias="X-Lease",
        pattern=LEASE_RE.pattern,
        description="the lease secret from POST /api/control/acquire (needed by every moving request)",
    ),
) -> str | None:
    """Declares X-Lease in the OpenAPI schema; the check itself is ``take_control`` (called by the
    handler once the body is valid, so a refused request never grants or renews anything)."""
    return x_lease


def take_control(c: AppContext, request: Request) -> str:
    """The caller must hold the lease (or get the anonymous one while nobody holds it); returns
    the public id the request acts under. Call it first in the handler, after body validation."""
    # The loop binds the motion to ``lease.holder()["client_id"]`` when the request is submitted
    # (and the control process gets that holder with the request), so it cannot lag this check.
    cid, granted = c.lease.require_granting(lease_of(request.headers))
    if granted is not None:  # withdrawn again if this request is refused (RefusedRequestsGrantNothing)
        request.state.lease_grant = granted
    return cid


def may_touch_shared_view(c: AppContext, request: Request) -> bool:
    """The 3-D scene and the shared stream are the operator's: only the holder (or anyone,
    while nobody holds control) may change what they show."""
    return c.lease.is_holder(lease_of(request.headers))
