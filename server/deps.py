"""Shared FastAPI dependencies: the app context, the token check, the control lease."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from fastapi import Request

from vertip.server.auth import Lease, check_token, client_id_of
from vertip.server.config import ServerConfig
from vertip.server.telemetry import Hub


@dataclass
class AppContext:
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
    planner: Any = None  # process pool for suction planning (created on first plan)
    # GET /api/status body for (snapshot object, lease holder); the snapshot is kept, not its id()
    status_cache: tuple | None = None


# Dependencies are async on purpose: FastAPI runs sync ones in its threadpool, one thread hop
# per dependency per request (100 status polls a second made that a visible cost).
async def ctx(request: Request) -> AppContext:
    return request.app.state.ctx


async def require_token(request: Request) -> None:
    c: AppContext = request.app.state.ctx
    check_token(c.config.token, request.headers, request.query_params)
    cid = request.headers.get("x-client-id")
    if cid:
        c.lease.heartbeat(cid)


async def require_control(request: Request) -> str:
    """The caller must hold (or be implicitly granted) the control lease; returns its client id."""
    c: AppContext = request.app.state.ctx
    cid = client_id_of(request)
    c.lease.require(cid)
    return cid
