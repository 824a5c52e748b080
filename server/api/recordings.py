"""Recordings (list, download, report) and replays."""
from __future__ import annotations

import asyncio

from fastapi import APIRouter, Depends
from fastapi.responses import FileResponse

from vertip.server.deps import AppContext, ctx, require_token
from vertip.server.errors import NotFound
from vertip.server.models import ReplayControl, ReplayRequest
from vertip.server.recording import list_recordings, read_recording, recording_path, report
from vertip.server.replay import Replayer

router = APIRouter(prefix="/api", tags=["recordings"], dependencies=[Depends(require_token)])


def _path(c: AppContext, rec_id: str):
    p = recording_path(c.config.recordings_dir, rec_id)
    if not p.is_file():
        raise NotFound(f"no recording {rec_id!r}; GET /api/recordings lists them")
    return p


@router.get("/recordings")
async def recordings(c: AppContext = Depends(ctx)):
    return {"recordings": list_recordings(c.config.recordings_dir)}


@router.get("/recordings/{rec_id}")
async def download(rec_id: str, c: AppContext = Depends(ctx)):
    return FileResponse(_path(c, rec_id), media_type="application/x-ndjson", filename=rec_id)


@router.get("/recordings/{rec_id}/report")
async def recording_report(rec_id: str, c: AppContext = Depends(ctx)):
    p = _path(c, rec_id)
    return await asyncio.get_running_loop().run_in_executor(c.executor, report, p)


@router.post("/replays", status_code=201)
async def start_replay(body: ReplayRequest, c: AppContext = Depends(ctx)):
    p = _path(c, body.recording_id)
    rec = await asyncio.get_running_loop().run_in_executor(c.executor, read_recording, p)
    for old in list(c.replays.values()):  # one replay at a time drives the scene
        old.control("stop")
    c.replays.clear()
    rp = Replayer(rec, body.recording_id, speed=body.speed, publish=c.hub.publish, scene=c.scene).start()
    c.replays[rp.id] = rp
    return rp.info()


def _replay(c: AppContext, rid: str) -> Replayer:
    rp = c.replays.get(rid)
    if rp is None:
        raise NotFound(f"no replay {rid!r}; start one with POST /api/replays")
    return rp


@router.get("/replays/{rid}")
async def replay_info(rid: str, c: AppContext = Depends(ctx)):
    return _replay(c, rid).info()


@router.post("/replays/{rid}/control")
async def replay_control(rid: str, body: ReplayControl, c: AppContext = Depends(ctx)):
    rp = _replay(c, rid)
    rp.control(body.action, body.t_s, body.speed)
    info = rp.info()
    if body.action == "stop":
        c.replays.pop(rid, None)
    return info
