"""App factory: ``create_app(config, *, rig=None)`` -> FastAPI with the control loop in its lifespan."""

from __future__ import annotations

import asyncio
import concurrent.futures
import contextlib
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import FastAPI
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from vertip.server.auth import Lease, RefusedRequestsGrantNothing
from vertip.server.config import ServerConfig
from vertip.server.control.arrival import ArrivalMiddleware
from vertip.server.deps import AppContext
from vertip.server.errors import SafeJSONResponse, install_handlers
from vertip.server.hosts import LOOPBACK_NAMES, host_name
from vertip.server.loop import ControlLoop
from vertip.server.loop_lag import InFlightMiddleware, LoopLag
from vertip.server.pipeline import Pipeline, default_pipeline
from vertip.server.recording import software_version
from vertip.server.telemetry import Hub

if TYPE_CHECKING:
    from vertip.server.control_process import RemoteLoop
    from vertip.server.scene import Scene
    from vertip.server.scene_process import SceneProcess

WEB_DIR = Path(__file__).resolve().parent.parent / "web"
UPLOAD_PATHS = ("/api/suction/image",)


class BodyLimit:
    """Pure ASGI middleware: refuse bodies over the cap with 413 before the route reads them."""

    def __init__(self, app, max_bytes: int, upload_max_bytes: int):
        self.app, self.max_bytes, self.upload_max = app, max_bytes, upload_max_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        cap = self.upload_max if scope["path"] in UPLOAD_PATHS else self.max_bytes
        headers = dict(scope.get("headers") or [])
        cl = headers.get(b"content-length")

        def too_big(*a):  # built only when needed (this runs on every request)
            return JSONResponse(
                {
                    "error": "too_large",
                    "field": None,
                    "detail": f"request body is over the {cap}-byte limit for {scope['path']}",
                },
                status_code=413,
            )(*a)

        if cl is not None:
            try:
                if int(cl) > cap:
                    return await too_big(scope, receive, send)
            except ValueError:
                pass
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > cap:
                    raise _TooLarge()
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLarge:
            await too_big(scope, receive, send)


class _TooLarge(Exception):
    pass


_SAFE_METHODS = (b"GET", b"HEAD", b"OPTIONS")
_SECURITY_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
    (b"content-security-policy", b"frame-ancestors 'none'"),
]


class SameOrigin:
    """Pure ASGI middleware against DNS rebinding and cross-site requests:

    - the Host header must be a loopback name, a configured name, or the literal address the
      connection arrived at (a rebinding attacker's name is none of these) -> else 403;
    - a state-changing request (not GET/HEAD/OPTIONS) or a WebSocket upgrade that carries an
      Origin must come from this very origin (scheme://host:port as in Host) -> else 403;
    - every HTTP answer gets nosniff / no-referrer / no-framing headers.
    """

    def __init__(self, app, allowed_hosts: tuple[str, ...]):
        self.app = app
        self.allowed = frozenset(host_name(h) for h in allowed_hosts)

    async def __call__(self, scope, receive, send):
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        why = self._refusal(scope, headers, kind)
        if why is not None:
            if kind == "websocket":
                await receive()  # websocket.connect
                return await send({"type": "websocket.close", "code": 1008, "reason": why[:120]})
            resp = JSONResponse({"error": "forbidden", "field": why.split(" ", 1)[0], "detail": why}, status_code=403)
            return await resp(scope, receive, send)
        if kind == "websocket":
            return await self.app(scope, receive, send)

        async def send_with_headers(msg):
            if msg["type"] == "http.response.start":
                msg["headers"] = [*msg.get("headers", ()), *_SECURITY_HEADERS]
                if scope["path"].startswith("/api/"):
                    msg["headers"].append((b"cache-control", b"no-store"))
            await send(msg)

        return await self.app(scope, receive, send_with_headers)

    def _refusal(self, scope, headers: dict, kind: str) -> str | None:
        raw_host = headers.get(b"host", b"").decode("latin-1")
        name = host_name(raw_host)
        server = scope.get("server") or ("", None)
        if not name or (name not in self.allowed and name != host_name(str(server[0] or ""))):
            return (
                f"Host {raw_host!r} is not a name this console answers to (allowed: {', '.join(sorted(self.allowed))}; "
                "add yours with --allowed-host)"
            )
        if kind == "http" and scope.get("method", "GET").encode() in _SAFE_METHODS:
            return None
        origin = headers.get(b"origin")
        if origin is None:
            if headers.get(b"sec-fetch-site", b"") == b"cross-site":
                return "Origin missing on a cross-site request: refused"
            return None
        o = origin.decode("latin-1").strip().lower()
        scheme = "wss" if kind == "websocket" and scope.get("scheme") == "wss" else scope.get("scheme", "http")
        web_scheme = {"ws": "http", "wss": "https"}.get(scheme, scheme)
        if o != f"{web_scheme}://{raw_host.strip().lower()}" and not _same_default_port(o, web_scheme, raw_host):
            return f"Origin {o!r} is not this console's origin: cross-site requests that change state are refused"
        return None


def _same_default_port(origin: str, scheme: str, host: str) -> bool:
    """'http://localhost' matches Host 'localhost:80' (the browser leaves the default port out)."""
    default = {"http": "80", "https": "443"}.get(scheme)
    h = host.strip().lower()
    return default is not None and (
        origin == f"{scheme}://{h}:{default}"
        or (h.endswith(f":{default}") and origin == f"{scheme}://{h[: -len(default) - 1]}")
    )


def _load_camera_to_rcm(path: str):
    import json

    import numpy as np

    from vertip.core.errors import ConfigError

    try:
        data = json.loads(Path(path).read_text())
        h = np.asarray(data["camera_to_rcm"] if isinstance(data, dict) else data, float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f'camera calibration {path}: {exc}; expected JSON {{"camera_to_rcm": 4x4}}') from None
    if h.shape != (4, 4) or not np.all(np.isfinite(h)):
        raise ConfigError(f"camera calibration {path}: camera_to_rcm must be a finite 4x4 matrix")
    return h


def check_rig_config(config: ServerConfig):
    """Parse and check the rig's files (hardware TOML, calibrations) without opening anything,
    so a bad file stops `vertip serve` with its message before any process starts."""
    if not config.hardware:
        return None
    from vertip.core.errors import ConfigError
    from vertip.drivers.hwconfig import load_hardware_config

    if not config.camera_calibration:
        raise ConfigError(
            '--hardware needs --camera-calibration FILE (JSON {"camera_to_rcm": 4x4}, '
            "p_rcm = H @ p_cam) so the tracker can map markers into the RCM frame"
        )
    hw = load_hardware_config(config.hardware, config.geometry)
    cam = _load_camera_to_rcm(config.camera_calibration)
    cal = None
    if config.cable_calibration:
        from vertip.drivers.zeroing import load_calibration

        cal = load_calibration(config.cable_calibration)
    return hw, cam, cal


def make_rig(config: ServerConfig):
    """The rig ``config`` names: the hardware rig from its TOML (camera-to-RCM transform and explicit cable zero
    applied), else the simulator. Raises InvalidInputError for a bad hardware config."""
    if config.hardware:
        from vertip.drivers.hardware import make_hardware_rig  # lazy: SDKs load only for the real rig

        hw, cam, cal = check_rig_config(config)
        rig = make_hardware_rig(hw, config.geometry)
        rig.camera_to_rcm = cam
        if cal is not None:  # explicit only: a calibration is never restored silently
            from vertip.drivers.zeroing import apply_calibration

            rig.after_open = lambda: apply_calibration(rig.actuators, cal)
        return rig
    from vertip.core.types import D435_PROFILES
    from vertip.drivers.sim import make_sim_rig

    # real time: frames render on the camera's own thread, never inside a control tick
    return make_sim_rig(
        config.geometry,
        scenario=config.scenario,
        seed=config.seed,
        camera_fps=config.camera_fps,
        threaded_camera=True,
        intrinsics=D435_PROFILES[config.camera_size_px],
    )


def _warm_imports(geometry: Any) -> None:
    import vertip.core.suction
    import vertip.core.suction.image
    import vertip.server.suction_adapter  # noqa: F401
    from vertip.core.ik import ik_vertical

    # the verticalised IK's first call imports numpy.polynomial and fits its seed (~0.2 s holding
    # the GIL): inside the first run request it stalled every viewer's telemetry by ~90 ms
    ik_vertical(geometry, np.array([[0.0, 0.0, geometry.work_plane_z_mm]]), project=True)


def _background_thread() -> None:
    """Executor threads (image decode, plan bookkeeping, endoscope capture): below the event
    loop that serves telemetry (best effort; Linux nice is per thread)."""
    import threading

    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 5)
    except (OSError, AttributeError):
        pass


def create_app(config: ServerConfig, *, rig: Any = None, pipeline: Pipeline | None = None) -> FastAPI:
    """The console FastAPI app: control loop (in this process, or the control process when configured), lease, telemetry
    hub, routes and static web UI. ``rig``/``pipeline`` override the configured ones (tests)."""
    config = config.with_token()
    lease = Lease(config.lease_s)
    remote = config.control_process and rig is None and pipeline is None
    loop: ControlLoop | RemoteLoop
    if remote:  # the rig lives in the control process; this process serves the API
        from vertip.server.control_process import RemoteLoop

        check_rig_config(config)
        loop = RemoteLoop(config, lease)
    else:
        rig = rig if rig is not None else make_rig(config)
        if pipeline is None:
            from vertip.server.dynamics import resolve_dynamics

            dyn = resolve_dynamics(
                config.dynamics_calibration, hardware=bool(config.hardware), scenario=config.scenario
            )
            pipeline = default_pipeline(config.geometry, rig, dyn.calibration)
        loop = ControlLoop(config, rig, pipeline, lease=lease)
    hub = Hub(config.telemetry_queue, default_rate_hz=config.telemetry_rate_hz)
    loop.publishers.append(hub.publish)
    context = AppContext(
        config=config,
        loop=loop,
        lease=lease,
        hub=hub,
        executor=concurrent.futures.ThreadPoolExecutor(
            2, thread_name_prefix="vertip-plan", initializer=_background_thread
        ),
        loop_lag=LoopLag(),
    )

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        if config.viser:
            try:
                scene_cls: type[Scene] | type[SceneProcess]
                if remote:  # viser's threads would share this process's GIL with the telemetry fan-out
                    from vertip.server.scene_process import SceneProcess as scene_cls
                else:
                    from vertip.server.scene import Scene as scene_cls
                context.scene = await asyncio.get_running_loop().run_in_executor(
                    None, lambda: scene_cls(config.geometry, port=config.viser_port, host="127.0.0.1")
                )
                context.viser_url = context.scene.url
                loop.tick_listeners.append(context.scene.push_tick)
            except Exception as exc:  # the console works without the 3-D view; say why
                loop.events.append({"t_s": 0.0, "level": "warning", "kind": "viser", "message": f"viser off: {exc}"})
        if not remote:
            from vertip.server.sim_pool import attach_sim_pool

            context.pool = attach_sim_pool(loop)
            from vertip.server.endoscope_record import attach_endoscope_recorder

            context.endoscope_frames = attach_endoscope_recorder(loop)  # the control process does its own
        if config.control_nice is not None:  # the event loop serves telemetry: just below the control thread
            try:
                import os
                import threading

                os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), int(config.control_nice) // 2)
            except (OSError, AttributeError):
                pass
        # The suction stack (scipy...) takes ~1.5 s of GIL-heavy imports: pay it before serving,
        # not inside the first upload while telemetry is streaming.
        await asyncio.get_running_loop().run_in_executor(None, _warm_imports, config.geometry)
        await loop.start()
        # the collector's pauses, measured: a stall record says how much of it was theirs
        from vertip.server.gc_pauses import GcPauses

        context.loop_lag.gc = GcPauses().install()
        context.loop_lag.start()
        try:
            yield
        finally:
            context.loop_lag.stop()
            context.loop_lag.gc.uninstall()
            if context.continuous is not None:
                context.continuous.end("the console is stopping")
            if context.live_suction is not None:
                context.live_suction.end("the console is stopping")
            for rp in list(context.replays.values()):
                rp.control("stop")
            await loop.stop()
            for part in (context.endoscope_frames, context.endoscope_hub):
                if part is not None:
                    part.close()
            if context.suction is not None and hasattr(context.suction, "close"):
                context.suction.close()
            if context.scene is not None:
                context.scene.close()
            context.executor.shutdown(wait=False, cancel_futures=True)
            if context.planner is not None and context.planner is not context.executor:
                context.planner.shutdown(wait=False, cancel_futures=True)

    # The schema is served under /api (token required like every other endpoint); no open /docs page.
    app = FastAPI(
        title="Vertip console",
        version=software_version(),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        default_response_class=SafeJSONResponse,
        description="Control console of the verticalised-tip soft suction robot. "
        "Auth: 'Authorization: Bearer <token>' on every /api route except /api/health; "
        "moving requests also need 'X-Lease: <secret>' from POST /api/control/acquire.",
    )
    app.state.ctx = context
    install_handlers(app)
    from vertip.server.api import endoscope, recordings, runs, suction, system, telemetry

    app.include_router(system.public)
    app.include_router(system.router)
    app.include_router(runs.router)
    app.include_router(recordings.router)
    app.include_router(suction.router)
    app.include_router(endoscope.router)
    app.include_router(telemetry.router)
    _mount_web(app)
    _mount_schema(app)
    app.add_middleware(RefusedRequestsGrantNothing)
    app.add_middleware(InFlightMiddleware, lag=context.loop_lag)
    app.add_middleware(BodyLimit, max_bytes=config.max_body_bytes, upload_max_bytes=config.max_image_bytes + 65536)
    bind = () if config.host in ("0.0.0.0", "::", "") else (config.host,)
    app.add_middleware(SameOrigin, allowed_hosts=LOOPBACK_NAMES + bind + tuple(getattr(config, "allowed_hosts", ())))
    app.add_middleware(ArrivalMiddleware)  # outermost: stamps arrival order before anything awaits
    return app


def _mount_schema(app: FastAPI) -> None:
    from fastapi import Depends
    from fastapi.openapi.utils import get_openapi

    from vertip.server.deps import require_token

    @app.get("/api/openapi.json", include_in_schema=False, dependencies=[Depends(require_token)])
    async def openapi_schema():
        if app.openapi_schema is None:
            app.openapi_schema = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
        return app.openapi_schema


def _mount_web(app: FastAPI) -> None:
    index = WEB_DIR / "index.html"

    @app.get("/", include_in_schema=False)
    async def shell():
        if index.is_file():
            return FileResponse(index, media_type="text/html")
        return HTMLResponse(
            "<!doctype html><title>Vertip</title><h1>Vertip console</h1>"
            "<p>The web page is not built yet. The API is live: its schema is at /api/openapi.json (token required).</p>"  # noqa: E501
        )

    # /static/<path> serves web/<path> (no auth: the page shell holds no robot data)
    app.mount("/static", StaticFiles(directory=WEB_DIR, check_dir=False), name="static")
