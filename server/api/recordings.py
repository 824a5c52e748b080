"""Recordings (list, download, report) and replays."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends, Request
from fastapi.responses import FileResponse

from vertip.core.errors import VertipError
from vertip.server.deps import AppContext, ctx, lease_header, may_touch_shared_view, require_token, take_control
from vertip.server.errors import NotFound, field_error
from vertip.server.models import ReplayControl, ReplayRequest
from vertip.server.recording import list_recordings, read_recording, recording_path, report
from vertip.server.replay import Replayer

router = APIRouter(prefix="/api", tags=["recordings"], dependencies=[Depends(require_token)])


MAX_REPLAYS = 8  # per-stream replays at once (each holds its recording in memory)


def _path(c: AppContext, rec_id: str, field: str = "rec_id"):
    try:
        p = recording_path(c.config.recordings_dir, rec_id)
    except VertipError as exc:
        exc.field = field
        raise
    if not p.is_file():
        raise NotFound(f"no recording {rec_id!r}; GET /api/recordings lists them")
    return p


@router.get("/recordings")
async def recordings(c: AppContext = Depends(ctx)):
    """Recording files, newest first: id, size (bytes), modification time (UTC), run name."""
    return {"recordings": list_recordings(c.config.recordings_dir)}


@router.get("/recordings/{rec_id}")
async def download(rec_id: str, c: AppContext = Depends(ctx)):
    """Download one recording as JSON lines. 404 for an unknown id, 422 for a malformed one."""
    return FileResponse(_path(c, rec_id), media_type="application/x-ndjson", filename=rec_id)


@router.get("/recordings/{rec_id}/report")
async def recording_report(rec_id: str, c: AppContext = Depends(ctx)):
    """Summary of one recording: ticks, events, duration (s), Table I RMSE (mm, deg) and problems found. 404 for an
    unknown id, 422 for a damaged file."""
    p = _path(c, rec_id)
    try:
        return await asyncio.get_running_loop().run_in_executor(c.executor, report, p)
    except VertipError as exc:  # a damaged file: say what is wrong with it, naming the id
        exc.field = "rec_id"
        raise


@router.post("/replays", status_code=201)
async def start_replay(request: Request, body: ReplayRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Replay a recording into your own telemetry stream (``stream_id`` from the socket's hello):
    no other stream sees it (the 3-D scene follows it only when you hold the lease). Without
    ``stream_id`` it plays into the shared view (every stream and the 3-D scene), which needs the
    control lease (X-Lease)."""
    if body.stream_id is None:
        take_control(c, request)
    elif not c.hub.has_stream(body.stream_id):
        raise field_error(
            "no open telemetry stream with this stream_id (it is in the socket's hello message)", "stream_id"
        )
    p = _path(c, body.recording_id, "recording_id")
    try:
        rec = await asyncio.get_running_loop().run_in_executor(c.executor, read_recording, p)
    except VertipError as exc:
        exc.field = "recording_id"
        raise
    for rid, old in list(c.replays.items()):  # one replay per target: the shared view, or this stream
        if old.stream_id == body.stream_id or old._stop:
            old.control("stop")
            c.replays.pop(rid, None)
    if sum(1 for r in c.replays.values() if r.stream_id is not None) >= MAX_REPLAYS:
        raise field_error(f"{MAX_REPLAYS} replays are already playing; stop one first", "stream_id")
    if body.stream_id is None:
        rp = Replayer(rec, body.recording_id, speed=body.speed, publish=c.hub.publish, scene=c.scene)
    else:
        sid = body.stream_id
        scene = c.scene if may_touch_shared_view(c, request) else None  # the 3-D view is the operator's
        rp = Replayer(
            rec,
            body.recording_id,
            speed=body.speed,
            publish=lambda text: c.hub.publish_to(sid, text),
            stream_id=sid,
            scene=scene,
        )
    c.replays[rp.id] = rp.start()
    return rp.info()


def _replay(c: AppContext, rid: str) -> Replayer:
    rp = c.replays.get(rid)
    if rp is None:
        raise NotFound(f"no replay {rid!r}; start one with POST /api/replays")
    return rp


@router.get("/replays/{rid}")
async def replay_info(rid: str, c: AppContext = Depends(ctx)):
    """A replay's position and duration (s), speed and paused/done flags. 404 for an unknown replay id."""
    return _replay(c, rid).info()


@router.post("/replays/{rid}/control")
async def replay_control(
    request: Request, rid: str, body: ReplayControl, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Steer a replay: your own stream's (its id is the key), or the shared one with the lease."""
    rp = _replay(c, rid)
    if rp.stream_id is None:
        take_control(c, request)
    rp.control(body.action, body.t_s, body.speed)
    info = rp.info()
    if body.action == "stop":
        c.replays.pop(rid, None)
    return info
