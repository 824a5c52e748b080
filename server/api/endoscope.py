"""Live endoscope view: MJPEG stream (read-only: any token holder may watch), one frame, stats.

    GET /api/endoscope/stream.mjpg?token=...[&frames=N]   multipart/x-mixed-replace JPEGs
    GET /api/endoscope/frame.jpg                          the newest overlaid frame
    GET /api/endoscope/status                             fps, latency, the blood measurement

Each part carries ``X-Capture-S`` (the frame's capture time on the server's monotonic clock)
and ``X-Sent-S`` so a client on the same clock can measure glass-to-glass latency.
"""

from __future__ import annotations

import asyncio
import time

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response, StreamingResponse

from vertip.core.errors import StaleDataError
from vertip.server.auth import token_from, token_ok
from vertip.server.deps import AppContext, ctx, require_token
from vertip.server.endoscope_stream import hub_of
from vertip.server.errors import NotFound, Unauthorized

router = APIRouter(prefix="/api/endoscope", tags=["endoscope"])


async def stream_token(request: Request) -> None:
    """An <img> cannot send an Authorization header: the MJPEG stream also takes ?token= (read-only)."""
    c: AppContext = request.app.state.ctx
    if not token_ok(c.config.token, token_from(request.headers, request.query_params, allow_query=True)):
        raise Unauthorized(
            "missing or wrong operator token: the stream needs ?token=<token> or 'Authorization: Bearer <token>'"
        )


BOUNDARY = "vertipframe"


def _has_endoscope(c: AppContext) -> None:
    rig = getattr(c.loop, "rig", None)
    has = getattr(rig, "has_endoscope", None) if rig is not None else None
    if rig is not None and not (has if has is not None else getattr(rig, "endoscope", None) is not None):
        raise NotFound("this rig has no endoscope camera (configure one in the hardware file, or upload an image)")


FIRST_FRAME_S = 3.0  # a stream whose camera delivers nothing is refused (503), not left hanging


@router.get("/stream.mjpg", dependencies=[Depends(stream_token)])
async def stream(frames: int | None = Query(None, ge=1, le=100000), c: AppContext = Depends(ctx)):
    """MJPEG stream of the endoscope view (``frames`` parts, endless when omitted); takes ``?token=`` for an <img>. 404
    without an endoscope, 503 when no frame arrives in the first seconds."""
    _has_endoscope(c)
    hub = hub_of(c)
    # the first frame before the answer: with no frame the client gets a 503 it can retry (an
    # <img> fires onerror and the page's poll reconnects), not an open response that never sends
    seq, first, meta = await asyncio.to_thread(hub.wait_frame, 0, FIRST_FRAME_S)
    if first is None:
        raise StaleDataError(
            f"the endoscope has delivered no frame in {FIRST_FRAME_S:.0f} s "
            f"({hub.error or 'starting'}); retry in a second"
        )
    jpeg: bytes = first

    async def parts():
        nonlocal seq, jpeg, meta
        n = 0
        while frames is None or n < frames:
            # after a first frame jpeg is never None again: a stalled camera re-sends its last frame
            # each second, so a viewer who left is noticed at the next send
            now = time.monotonic()
            hub.sent_times.append(now)
            head = (
                f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n"
                f"X-Capture-S: {meta.get('t_capture_s', 0.0):.6f}\r\nX-Sent-S: {now:.6f}\r\n\r\n"
            )
            yield head.encode() + jpeg + b"\r\n"
            n += 1
            if frames is None or n < frames:
                seq, newer, meta = await asyncio.to_thread(hub.wait_frame, seq, 1.0)
                jpeg = jpeg if newer is None else newer

    return StreamingResponse(
        parts(), media_type=f"multipart/x-mixed-replace; boundary={BOUNDARY}", headers={"Cache-Control": "no-store"}
    )


@router.get("/frame.jpg", dependencies=[Depends(require_token)])
async def frame(c: AppContext = Depends(ctx)):
    """The latest endoscope frame as JPEG (``X-Capture-S``: capture time, s). 404 without an endoscope or before the
    first frame."""
    _has_endoscope(c)
    hub = hub_of(c)
    seq, jpeg, meta = await asyncio.to_thread(hub.wait_frame, 0, 2.0)
    if jpeg is None:
        raise NotFound(f"the endoscope has not delivered a frame yet ({hub.error or 'starting'}); retry in a second")
    return Response(
        jpeg,
        media_type="image/jpeg",
        headers={"Cache-Control": "no-store", "X-Capture-S": f"{meta.get('t_capture_s', 0.0):.6f}"},
    )


@router.get("/status", dependencies=[Depends(require_token)])
async def status(c: AppContext = Depends(ctx)):
    """Endoscope stream statistics: sequence, target and sent frame rates (fps), encode latency; the continuous and
    the live suction sessions (``live``: its decisions, cleared, why it ended; null if none started). 404 without an
    endoscope."""
    _has_endoscope(c)
    from vertip.server.suction_continuous import continuous_status
    from vertip.server.suction_live import live_status

    return {**hub_of(c).stats(), "continuous": continuous_status(c), "live": live_status(c)}
