"""WS /api/telemetry: one JSON message per tick at the client's rate (``?rate_hz=30``, default the
server's ``telemetry_rate_hz``; ``{"type": "rate", "rate_hz": N}`` changes it; newest wins); accepts
heartbeat and abort from the client.

The token may come as ``?token=`` here (a browser cannot set headers on a WebSocket upgrade);
the Origin/Host checks run in the app's middleware before this. A heartbeat renews the lease
only with the lease secret: ``{"type": "heartbeat", "lease": "<X-Lease>"}``. The hello message
carries this socket's private ``stream_id`` (for replays into this stream only)."""

from __future__ import annotations

import asyncio
import json

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from vertip.server.auth import LEASE_RE, token_from, token_ok
from vertip.server.recording import dumps
from vertip.server.states import Request as Req
from vertip.server.suction_continuous import end_continuous
from vertip.server.telemetry_rate import RateError, parse_rate_hz

router = APIRouter(tags=["telemetry"])


@router.websocket("/api/telemetry")
async def telemetry(ws: WebSocket):
    """WebSocket: a hello (stream_id, rates), then ticks at ``rate_hz`` (Hz); takes heartbeat, rate and abort
    messages. Closes with 4401 for a bad token, 4400 for a bad rate, 1013 when full."""
    c = ws.app.state.ctx
    if not token_ok(c.config.token, token_from(ws.headers, ws.query_params)):
        await ws.close(code=4401, reason="missing or wrong operator token (?token=...)")
        return
    try:
        rate_hz = parse_rate_hz(ws.query_params.get("rate_hz"), c.hub.default_rate_hz)
    except RateError as exc:
        await ws.close(code=4400, reason=str(exc)[:120])
        return
    if c.hub.full():
        await ws.close(code=1013, reason=f"too many telemetry clients ({c.hub.max_clients}); try again later")
        return
    await ws.accept()
    q = c.hub.subscribe(rate_hz)
    loop = c.loop
    await ws.send_text(
        dumps(
            {
                "type": "hello",
                "stream_id": q.stream_id,
                "state": loop.state.value,
                "rate_hz": c.config.rate_hz,
                "mode": loop.rig.mode,
                "viser_url": c.viser_url,
                "telemetry_rate_hz": q.rate_hz,
                "control": {"holder": c.lease.holder()},
            }
        )
    )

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
                secret = msg.get("lease")
                ok = (
                    c.lease.heartbeat(secret)
                    if isinstance(secret, str) and LEASE_RE.match(secret)
                    else (secret is None and c.lease.heartbeat(None))
                )  # no secret: the anonymous script lease only
                if not ok:
                    await ws.send_text(
                        dumps(
                            {
                                "type": "error",
                                "detail": "heartbeat not counted: it needs the holder's "
                                "lease secret as 'lease' (from POST /api/control/acquire)",
                            }
                        )
                    )
            elif kind == "rate":
                try:
                    hz = q.set_rate(msg.get("rate_hz"))
                    await ws.send_text(dumps({"type": "rate", "rate_hz": hz}))
                except RateError as exc:
                    await ws.send_text(dumps({"type": "error", "detail": str(exc)}))
            elif kind == "abort":
                end_continuous(c, "abort requested (websocket)")
                loop.submit(Req.ABORT, {"reason": "operator (websocket)"})
            else:
                await ws.send_text(
                    dumps(
                        {
                            "type": "error",
                            "detail": f"unknown message type {kind!r}; send 'heartbeat', 'rate' or 'abort'",
                        }
                    )
                )

    tasks = [asyncio.create_task(pump_out()), asyncio.create_task(pump_in())]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        for t in tasks:
            t.cancel()
        c.hub.unsubscribe(q)
        for rid, rp in list(c.replays.items()):  # this viewer's replay ends with its stream
            if rp.stream_id == q.stream_id:
                rp.control("stop")
                c.replays.pop(rid, None)
