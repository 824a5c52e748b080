"""Suction endpoints: image upload/capture, image->surface calibration, planning, start.

Planning and decoding run in the planning executor, never on the event loop. The core
algorithms live in vertip.core.suction; this router only adapts them.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import re
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import Response

from vertip.server.api import suction_field, suction_summary
from vertip.server.deps import AppContext, ctx, lease_header, may_touch_shared_view, require_token, take_control
from vertip.server.errors import NotFound, PayloadTooLarge, UnsupportedMedia, field_error
from vertip.server.models import CalibrationRequest, PlanRequest, SuctionStartRequest

router = APIRouter(prefix="/api/suction", tags=["suction"], dependencies=[Depends(require_token)])
router.include_router(suction_field.router)  # /api/suction/field (the simulated surgical field)
router.include_router(suction_summary.router)  # /api/suction/summary/{run_id}
_ids = itertools.count(1)
MAX_IMAGES = 16
SHARE_BYTES = 4_000_000  # images this big go to the planner through shared memory, not a pickle


class SharedImage:
    """An RGB image in shared memory: the planner process maps it by name instead of receiving
    a pickled copy (25 MB for 4K: ~35 ms of GIL held in this process, stalling telemetry)."""

    def __init__(self, rgb: np.ndarray):
        from multiprocessing import shared_memory

        self.shm = shared_memory.SharedMemory(create=True, size=max(1, rgb.nbytes))
        self.array = np.ndarray(rgb.shape, rgb.dtype, buffer=self.shm.buf)
        np.copyto(self.array, rgb)

    def spec(self) -> tuple[str, tuple[int, ...], str]:
        """What the planner process needs to map the image: shared-memory name, shape, dtype string."""
        return self.shm.name, tuple(self.array.shape), self.array.dtype.str

    def release(self) -> None:
        """Unlink now (mappings stay valid); unmap once no view of it is left."""
        try:
            self.shm.unlink()
        except FileNotFoundError:
            pass
        try:
            self.shm.close()
        except BufferError:  # a request still holds a view: the mapping goes with the last one
            pass


def share_if_large(rgb: np.ndarray) -> SharedImage | None:
    """The image in shared memory when it is big enough to go to the planner that way (else None).
    Callers on the event loop do this in a worker thread: creating and filling 25 MB of shared
    memory for a 4K image (page faults + copy) stalled viewers' telemetry by ~30 ms."""
    return SharedImage(rgb) if rgb.nbytes >= SHARE_BYTES else None


def plan_from_shared(geometry, spec: tuple, calibration: Any, body: Any) -> dict[str, Any]:
    """Planner process: map the API's shared image, copy it out, plan."""
    from multiprocessing import resource_tracker, shared_memory

    from vertip.server.suction_adapter import make_plan

    name, shape, dtype = spec
    shm = shared_memory.SharedMemory(name=name)
    try:  # owned (and unlinked) by the API process, not by this worker
        resource_tracker.unregister(shm._name, "shared_memory")  # type: ignore[attr-defined]
    except Exception:
        pass
    try:
        rgb = np.array(np.ndarray(shape, np.dtype(dtype), buffer=shm.buf))
    finally:
        shm.close()
    return make_plan(geometry, {"rgb": rgb, "calibration": calibration}, body)


async def plan_image(c: AppContext, im: dict[str, Any], body: Any) -> dict[str, Any]:
    """Plan suction on a stored image (``im``) with the request ``body``, on the planner pool; image passed through
    shared memory when large."""
    import concurrent.futures

    from vertip.server.suction_adapter import make_plan

    if im.get("shared") is not None and isinstance(planner(c), concurrent.futures.ProcessPoolExecutor):
        return await run_planner(c, plan_from_shared, c.config.geometry, im["shared"].spec(), im["calibration"], body)
    return await run_planner(
        c, make_plan, c.config.geometry, {"rgb": im["rgb"], "calibration": im["calibration"]}, body
    )


@dataclass
class Store:
    """Uploaded/captured images (at most ``MAX_IMAGES``, oldest dropped) and the plans made on them, by id."""

    images: dict[str, dict[str, Any]] = field(default_factory=dict)
    plans: dict[str, dict[str, Any]] = field(default_factory=dict)

    def add_image(
        self, rgb: np.ndarray, source: str, calibration: Any = None, *, shared: SharedImage | None = None
    ) -> str:
        """Store an RGB image (H, W, 3 uint8) and return its new id; large images go to shared memory
        (``shared``: already there, see ``share_if_large``)."""
        iid = f"i{next(_ids)}"
        if shared is None:
            shared = share_if_large(rgb)
        self.images[iid] = {
            "rgb": rgb if shared is None else shared.array,
            "source": source,
            "calibration": calibration,
            "shared": shared,
        }
        while len(self.images) > MAX_IMAGES:
            old = self.images.pop(next(iter(self.images)))
            if old["shared"] is not None:
                old["shared"].release()
        return iid

    def close(self) -> None:
        """Release every image's shared memory and forget the images."""
        for im in self.images.values():
            if im["shared"] is not None:
                im["shared"].release()
        self.images.clear()

    def image(self, iid: str) -> dict[str, Any]:
        """The stored image ``iid``; raises NotFound (404) for an unknown id."""
        im = self.images.get(iid)
        if im is None:
            raise NotFound(
                f"no image {iid!r}; upload one (POST /api/suction/image) or capture (POST /api/suction/capture)"
            )
        return im

    def plan(self, pid: str) -> dict[str, Any]:
        """The stored plan ``pid``; raises NotFound (404) for an unknown id."""
        p = self.plans.get(pid)
        if p is None:
            raise NotFound(f"no plan {pid!r}; make one with POST /api/suction/plan")
        return p


def store(c: AppContext) -> Store:
    """The app's suction store, created on first use."""
    if c.suction is None:
        c.suction = Store()
    return c.suction


def _background_priority() -> None:
    """Planner process: background priority, so planning never competes with the loop; and it
    exits when the console does (pool workers do not notice a parent that died or was killed)."""
    import os
    import threading
    import time

    try:
        os.nice(10)
    except OSError:
        pass
    parent = os.getppid()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
    import vertip.server.suction_adapter  # noqa: F401  (warm: the first plan should not pay the imports)


def planner(c: AppContext):
    """The planning executor, created on first use: a process (its Python never competes with
    the console for the GIL), or the thread executor if configured so or a process cannot start."""
    if c.planner is None and not c.config.planner_process:
        c.planner = c.executor
    if c.planner is None:
        import concurrent.futures
        import multiprocessing

        try:
            c.planner = concurrent.futures.ProcessPoolExecutor(
                1, mp_context=multiprocessing.get_context("spawn"), initializer=_background_priority
            )
        except Exception:
            c.planner = c.executor
    return c.planner


async def run_planner(c: AppContext, fn, *args):
    """Heavy planning on the planner (see ``planner``)."""
    return await asyncio.get_running_loop().run_in_executor(planner(c), fn, *args)


async def _in_executor(c: AppContext, fn, *args):
    return await asyncio.get_running_loop().run_in_executor(c.executor, fn, *args)


def _decode(data: bytes, max_bytes: int) -> np.ndarray:
    from vertip.core.suction.image import ImageTooLarge, UnsupportedImage, decode_image

    try:
        return decode_image(data, max_bytes=max_bytes)
    except ImageTooLarge as exc:
        raise field_error(str(exc), "file", PayloadTooLarge) from None
    except UnsupportedImage as exc:
        raise field_error(f"upload is not a readable image: {exc}", "file", UnsupportedMedia) from None


def _multipart_file(body: bytes, content_type: str) -> bytes:
    """The first file part of a multipart/form-data body, found with bytes.find (C speed: a
    pure-Python multipart parser would hold the GIL for seconds on a 4K PNG and stall the loop)."""
    m = re.search(r'boundary="?([^";]+)"?', content_type)
    if not m:
        raise field_error("multipart body without a boundary", "file")
    b = b"--" + m.group(1).encode()
    start = body.find(b)
    while start >= 0:
        head_end = body.find(b"\r\n\r\n", start)
        if head_end < 0:
            break
        head = body[start:head_end].lower()
        nxt = body.find(b"\r\n" + b, head_end + 4)
        if nxt < 0:
            break
        if b"filename=" in head or b'name="file"' in head:
            return body[head_end + 4 : nxt]
        start = nxt + 2
    raise field_error("multipart body has no 'file' part: send the image as form field 'file'", "file")


@router.post(
    "/image",
    status_code=201,
    openapi_extra={
        "requestBody": {
            "content": {
                "multipart/form-data": {
                    "schema": {"type": "object", "properties": {"file": {"type": "string", "format": "binary"}}}
                },
                "image/png": {"schema": {"type": "string", "format": "binary"}},
                "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            }
        }
    },
)
async def upload(request: Request, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Upload an endoscope image: multipart field ``file``, or the raw bytes as the body (PNG, JPEG,
    WebP, BMP, TIFF, GIF or PNM; its pixel size is checked from the header before decoding)."""
    take_control(c, request)
    cap = c.config.max_image_bytes
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
        if len(buf) > cap + 65536:
            raise PayloadTooLarge(f"image is over the {cap}-byte limit; send a smaller PNG/JPEG")
    ctype = request.headers.get("content-type", "")

    def prepare() -> tuple[np.ndarray, SharedImage | None]:  # ~14 MB copied and parsed: off the event loop
        data = _multipart_file(bytes(buf), ctype) if ctype.startswith("multipart/") else bytes(buf)
        if len(data) > cap:
            raise PayloadTooLarge(f"image is {len(data)} bytes, over the {cap}-byte limit; send a smaller PNG/JPEG")
        rgb = _decode(data, cap)
        return rgb, share_if_large(rgb)

    rgb, shared = await _in_executor(c, prepare)
    iid = store(c).add_image(rgb, "upload", shared=shared)
    return {"image_id": iid, "width": int(rgb.shape[1]), "height": int(rgb.shape[0]), "calibrated": False}


@router.post("/capture", status_code=201)
async def capture(request: Request, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Capture an endoscope frame into the store (201: image id, size in px, whether calibrated). 409 when another
    client holds control or the state does not allow it."""
    take_control(c, request)
    rgb, calib = await _in_executor(c, c.loop.capture_endoscope)  # never on the control thread
    iid = store(c).add_image(rgb, "endoscope", calib)
    return {"image_id": iid, "width": int(rgb.shape[1]), "height": int(rgb.shape[0]), "calibrated": calib is not None}


@router.get("/image/{iid}")
async def get_image(iid: str, overlay: bool = Query(False), c: AppContext = Depends(ctx)):
    """A stored image as PNG, optionally with the latest plan's mask and path (image px) drawn on it. 404 for an unknown
    id."""
    im = store(c).image(iid)

    def render() -> bytes:
        rgb = im["rgb"].copy()
        if overlay:
            plan = next((p for p in reversed(list(store(c).plans.values())) if p["image_id"] == iid), None)
            if plan is not None:
                if plan.get("mask") is not None:
                    m = plan["mask"].astype(bool)
                    rgb[m] = (0.5 * rgb[m] + 0.5 * np.array([0, 255, 255])).astype(np.uint8)
                pts = np.asarray(plan.get("path_px") or [], np.int32).reshape(-1, 1, 2)
                if len(pts) > 1:
                    cv2.polylines(rgb, [pts], False, (255, 255, 0), 2)
        ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        return png.tobytes()

    return Response(await _in_executor(c, render), media_type="image/png")


@router.post("/calibration")
async def calibration(
    request: Request, body: CalibrationRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)
):
    """Fit the image-px -> RCM-frame (mm, x/y) homography from point pairs and attach it to the image(s). 422 when the
    lists differ in length or the fit is degenerate, 404 for an unknown image; 409 when another client holds control or
    the state does not allow it."""
    take_control(c, request)
    if len(body.pixels) != len(body.rcm_mm):
        raise field_error(f"pixels ({len(body.pixels)}) and rcm_mm ({len(body.rcm_mm)}) need the same length", "rcm_mm")
    s = store(c)
    ids = [body.image_id] if body.image_id else list(s.images)
    for iid in ids:
        s.image(iid)  # 404 before the fit
    px = np.asarray(body.pixels, float)
    mm = np.asarray([p[:2] for p in body.rcm_mm], float)
    from vertip.core.suction import fit_homography

    def fit():
        try:
            with np.errstate(all="ignore"):
                r = fit_homography(px, mm)
        except (np.linalg.LinAlgError, ValueError, ZeroDivisionError, FloatingPointError) as exc:
            raise field_error(
                f"no homography fits these points ({type(exc).__name__}: {exc}); give 4 or more "
                "distinct pixels, no 3 of them on one line",
                "pixels",
            ) from None
        if not np.all(np.isfinite(np.asarray(r.H, float))) or not np.isfinite(r.rms_px):
            raise field_error("the points are degenerate (collinear or repeated): the fit is not finite", "pixels")
        return r

    result = await _in_executor(c, fit)
    for iid in ids:
        s.image(iid)["calibration"] = result
    return {
        "reprojection_error_px": float(result.rms_px),
        "reprojection_max_px": float(result.max_px),
        "transfer_error_mm": float(result.rms_mm),
        "homography": np.asarray(result.H).tolist(),
        "applied_to": ids,
    }


@router.post("/plan")
async def plan(request: Request, body: PlanRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Plan on an image (no motion); drawn in the shared 3-D scene only for the lease holder."""
    s = store(c)
    im = s.image(body.image_id)
    plan_d = await plan_image(c, im, body)
    keep_plan(c, plan_d, body.image_id)
    if c.scene is not None and plan_d.get("path_rcm_mm") and may_touch_shared_view(c, request):
        c.scene.set_suction(np.asarray(plan_d["path_rcm_mm"]), plan_d.get("region_rcm_mm"))
    if (
        getattr(c, "endoscope_hub", None) is not None
        and s.image(body.image_id)["source"] == "endoscope"
        and may_touch_shared_view(c, request)
    ):
        c.endoscope_hub.show_plan(plan_d)  # viewers see the plan on the live view
    reply = {k: v for k, v in plan_d.items() if k not in ("mask", "region_rcm_mm", "_plan")}
    # a path of thousands of points as JSON is tens of ms of pure Python: encoded in a worker thread
    return Response(await _in_executor(c, _json_bytes, reply), media_type="application/json")


def _json_bytes(o: Any) -> bytes:
    """``o`` as JSON bytes, as FastAPI would encode the reply (numpy values converted, non-finite
    floats as null, models through ``jsonable_encoder``)."""
    from fastapi.encoders import jsonable_encoder

    return json.dumps(
        jsonable_encoder(_jsonable(o)), ensure_ascii=False, allow_nan=False, separators=(",", ":")
    ).encode("utf-8")


def keep_plan(c: AppContext, plan_d: dict[str, Any], image_id: str) -> str:
    """Store a new plan made on image ``image_id`` (at most ``MAX_IMAGES``, oldest dropped); returns its id."""
    s = store(c)
    pid = f"s{next(_ids)}"
    plan_d["plan_id"], plan_d["image_id"] = pid, image_id
    s.plans[pid] = plan_d
    while len(s.plans) > MAX_IMAGES:
        s.plans.pop(next(iter(s.plans)))
    return pid


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, (np.floating, float)):
        return float(o) if np.isfinite(o) else None
    if isinstance(o, (np.integer, np.bool_)):
        return o.item()
    return o


@router.post("/start", status_code=201)
async def start(request: Request, body: SuctionStartRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Start a suction run on a plan (201), replanning first if flow, depth or speed changed; with ``continuous``,
    re-plan and go on until the field is measured clear (server/suction_continuous.py). 404 for an unknown plan; 409
    when another client holds control or the state does not allow it; 422 for continuous without the live endoscope
    measurement."""
    client_id = take_control(c, request)
    from vertip.server.states import Request as Req
    from vertip.server.suction_adapter import make_suction_spec, needs_replan
    from vertip.server.suction_continuous import end_continuous, start_continuous

    rig = getattr(c.loop, "rig", None)
    has_endoscope = rig is not None and (
        getattr(rig, "has_endoscope", None) or getattr(rig, "endoscope", None) is not None
    )
    strategy = body.strategy or ("path" if body.plan_id is not None else "live")
    if strategy == "live":
        from vertip.server.api.suction_live import start_live

        return await start_live(c, body, client_id, has_endoscope=bool(has_endoscope))
    if body.plan_id is None:
        raise field_error(
            "strategy 'path' follows a plan: give plan_id (POST /api/suction/plan), or use strategy 'live'", "plan_id"
        )
    s = store(c)
    plan_d = s.plan(body.plan_id)
    watched = s.image(plan_d["image_id"])["source"] == "endoscope" and has_endoscope
    if body.continuous and not watched:
        raise field_error(
            "continuous suction re-plans on the live endoscope measurement: plan on a captured endoscope frame "
            "(POST /api/suction/capture) of a rig with an endoscope",
            "continuous",
        )
    end_continuous(c, "a new suction run was requested")  # one motion at a time
    changes = needs_replan(plan_d, body)
    if changes:  # level following depends on flow, depth and speed: redo the plan with them
        req = plan_d["_request"].model_copy(update=changes)
        im = s.image(plan_d["image_id"])
        new = await plan_image(c, im, req)
        new["plan_id"], new["image_id"] = plan_d["plan_id"], plan_d["image_id"]
        s.plans[plan_d["plan_id"]] = plan_d = new
    tissue = await _in_executor(c, suction_field.tissue_map_of, c)  # blocking (a pipe call on `serve`)
    spec = make_suction_spec(c.config.geometry, plan_d, body, client_id, tissue_map=tissue)
    snap = await c.loop.request(Req.RUN, spec)
    rid = snap["run"]["run_id"]
    if watched:
        from vertip.server.endoscope_stream import hub_of

        hub_of(c).watch_run(rid, plan_d)  # measured remaining blood -> stop when cleared
    if body.continuous:  # runs in this request's context: its arrival number (an abort after it ends its runs)
        start_continuous(c, client_id=client_id, body=body, plan_d=plan_d, run_id=rid)
    return {"run_id": rid, "recording_id": snap["run"]["recording_id"], "run": snap["run"]}
