"""WS /api/telemetry: one JSON message per tick; accepts heartbeat and abort from the client."""
from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from vertip.server.auth import CLIENT_ID_RE, token_from, token_ok
from vertip.server.recording import dumps
from vertip.server.states import Request as Req

router = APIRouter(tags=["telemetry"])


@router.websocket("/api/telemetry")
async def telemetry(ws: WebSocket):
    c = ws.app.state.ctx
    if not token_ok(c.config.token, token_from(ws.headers, ws.query_params)):
        await ws.close(code=4401, reason="missing or wrong operator token (?token=...)")
        return
    await ws.accept()
    q = c.hub.subscribe()
    loop = c.loop
    await ws.send_text(dumps({"type": "hello", "state": loop.state.value, "rate_hz": c.config.rate_hz,
                              "mode": loop.rig.mode, "viser_url": c.viser_url,
                              "control": {"holder": c.lease.holder()}}))

    async def pump_out():
        while True:
            text, wall_s = await q.get()
            await ws.send_text(text)
            c.hub.delivered(wall_s)

    async def pump_in():
        while True:
            raw = await ws.receive_text()
            try:
                msg = json.loads(raw)
            except json.JSONDecodeError:
                await ws.send_text(dumps({"type": "error", "detail": "message is not JSON"}))
                continue
            kind = msg.get("type") if isinstance(msg, dict) else None
            if kind == "heartbeat":
                cid = msg.get("client_id")
                if isinstance(cid, str) and CLIENT_ID_RE.match(cid):
                    c.lease.heartbeat(cid)
            elif kind == "abort":
                loop.submit(Req.ABORT, {"reason": "operator (websocket)"})
            else:
                await ws.send_text(dumps({"type": "error", "detail": f"unknown message type {kind!r}; "
                                          "send 'heartbeat' or 'abort'"}))

    tasks = [asyncio.create_task(pump_out()), asyncio.create_task(pump_in())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        for t in tasks:
            t.cancel()
        c.hub.unsubscribe(q)
