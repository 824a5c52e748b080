"""`vertip serve`: the console on the simulated robot (default) or the real rig (--hardware)."""

from __future__ import annotations

import argparse
import asyncio
import socket
import sys
from pathlib import Path

from vertip.core.errors import VertipError
from vertip.server.config import ServerConfig


def add_server_arguments(p: argparse.ArgumentParser) -> None:
    """Add the console's options (bind, token, rate, camera, rig, calibrations...) to ``p``."""
    p.add_argument("--host", default="127.0.0.1", help="bind address (beyond localhost needs --token)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (0 = any free port)")
    p.add_argument(
        "--token",
        default=None,
        help="operator token (visible to every local user in `ps`: prefer --token-file or VERTIP_TOKEN; "
        "default: a random one, printed in the URL)",
    )
    p.add_argument(
        "--token-file",
        default=None,
        metavar="PATH",
        help="read the operator token from this file (first line; keep it chmod 600)",
    )
    p.add_argument(
        "--allowed-host",
        action="append",
        default=[],
        metavar="NAME",
        help="a Host name the console answers to besides 127.0.0.1, localhost and [::1] (repeatable)",
    )
    p.add_argument("--rate-hz", type=float, default=20.0, help="control loop rate (default 20, the camera's)")
    p.add_argument(
        "--camera",
        default="640x480@20",
        metavar="WxH@FPS",
        help="simulated RGB-D camera stream: 640x480@20 (the paper's) or 848x480@60 (the D435 at "
        "60 fps; use with --rate-hz 100)",
    )
    p.add_argument(
        "--telemetry-rate-hz",
        type=float,
        default=30.0,
        help="default telemetry rate per viewer (newest wins; a viewer may ask ?rate_hz=N)",
    )
    p.add_argument("--recordings", default="recordings", help="folder for session recordings")
    p.add_argument("--scenario", default="paper", help="simulator scenario")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--hardware", default=None, metavar="FILE", help="run the real rig described by this TOML")
    p.add_argument(
        "--camera-calibration",
        default=None,
        metavar="FILE",
        help='hardware: JSON {"camera_to_rcm": 4x4} camera pose in the RCM frame',
    )
    p.add_argument(
        "--cable-calibration",
        default=None,
        metavar="FILE",
        help="hardware: pretension zero calibration to apply at start (see `vertip calibrate`)",
    )
    p.add_argument(
        "--dynamics-calibration",
        default=None,
        metavar="DYN.json",
        help="identified dynamics for the default control law (`vertip calibrate dynamics`); the "
        "simulator uses the file shipped for its scenario when there is one",
    )
    p.add_argument(
        "--device-budget-ms",
        type=float,
        default=None,
        metavar="MS",
        help="hardware: longest a control tick waits for one device call (default 25 ms; a device late "
        "on two ticks in a row is a FAULT)",
    )
    p.add_argument("--no-viser", action="store_true", help="do not start the 3-D scene server")
    p.add_argument("--viser-port", type=int, default=0, help="viser port (0 = any free port)")
    p.add_argument(
        "--in-process",
        action="store_true",
        help="run the control loop as a thread of the server process instead of its own process "
        "(debugging; its timing then shares the GIL with the API)",
    )


def token_from_args(args: argparse.Namespace, environ=None) -> str | None:
    """--token, else --token-file, else $VERTIP_TOKEN, else None (a random one is generated)."""
    import os

    from vertip.core.errors import ConfigError

    environ = os.environ if environ is None else environ
    given = [
        n
        for n, v in (("--token", getattr(args, "token", None)), ("--token-file", getattr(args, "token_file", None)))
        if v
    ]
    if len(given) > 1:
        raise ConfigError("give the token once: --token or --token-file, not both")
    if getattr(args, "token", None):
        return args.token
    if getattr(args, "token_file", None):
        path = Path(args.token_file)
        try:
            text = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"--token-file {path}: cannot read it ({exc})") from None
        token = text.strip().splitlines()[0].strip() if text.strip() else ""
        if not token:
            raise ConfigError(f"--token-file {path} is empty")
        return token
    return environ.get("VERTIP_TOKEN") or None


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    """ServerConfig from parsed ``serve`` options. Raises InvalidInputError for bad values."""
    from vertip.server.config import parse_camera_profile

    size, fps = parse_camera_profile(getattr(args, "camera", "640x480@20"))
    budget_ms = getattr(args, "device_budget_ms", None)
    return ServerConfig(
        host=args.host,
        port=args.port,
        token=token_from_args(args),
        rate_hz=args.rate_hz,
        allowed_hosts=tuple(getattr(args, "allowed_host", ()) or ()),
        camera_size_px=size,
        camera_fps=fps,
        telemetry_rate_hz=getattr(args, "telemetry_rate_hz", 30.0),
        recordings_dir=Path(args.recordings),
        scenario=args.scenario,
        seed=args.seed,
        hardware=args.hardware,
        camera_calibration=args.camera_calibration,
        cable_calibration=args.cable_calibration,
        dynamics_calibration=getattr(args, "dynamics_calibration", None),
        device_budget_s=ServerConfig.device_budget_s if budget_ms is None else float(budget_ms) / 1e3,
        viser=not args.no_viser,
        viser_port=args.viser_port,
        control_process=not getattr(args, "in_process", False),
    ).with_token()


def register(subparsers) -> None:
    """Add ``vertip serve`` to the CLI."""
    p = subparsers.add_parser(
        "serve",
        help="start the operator console (simulated robot unless --hardware)",
        description="Start the Vertip console and print the URL to open.",
    )
    add_server_arguments(p)
    p.set_defaults(func=main)


def listen_socket(host: str, port: int) -> socket.socket:
    """The console's listening socket. Created with IPPROTO_TCP (not 0), so asyncio sets
    TCP_NODELAY on every accepted connection; set on the listener too (Linux inherits it).
    Without it each small response waits for the client's delayed ACK (~40 ms)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    sock.bind((host, port))
    return sock


async def serve(config: ServerConfig, *, ready=None) -> None:
    """Run the console app with uvicorn until cancelled; ``ready(url, port, viser)`` is called once listening."""
    import uvicorn

    from vertip.server.app import create_app

    app = create_app(config)
    sock = listen_socket(config.host, config.port)
    port = sock.getsockname()[1]
    server = uvicorn.Server(
        uvicorn.Config(
            app,
            log_level="warning",
            access_log=False,
            ws="websockets-sansio",
            lifespan="on",
            ws_per_message_deflate=False,  # 20 clients x every tick: not worth the CPU
            ws_max_size=65536,  # the client sends heartbeats and aborts, nothing big
            timeout_keep_alive=30,
        )
    )
    task = asyncio.create_task(server.serve(sockets=[sock]))
    while not server.started and not task.done():
        await asyncio.sleep(0.05)
    if server.started:
        host = "127.0.0.1" if config.host in ("0.0.0.0", "::") else config.host
        url = f"http://{host}:{port}/?token={config.token}"
        viser = app.state.ctx.viser_url
        mode = f"hardware ({config.hardware})" if config.hardware else "simulated robot and camera"
        print(f"Vertip console ({mode}) - open: {url}", flush=True)
        print(
            f"  3-D scene (viser): {viser or 'off'}   API schema: http://{host}:{port}/api/openapi.json (token)   Ctrl-C to stop",  # noqa: E501
            flush=True,
        )
        if ready is not None:
            ready(url, port, viser)
    await task


def main(args: argparse.Namespace) -> int:
    """``vertip serve``: run the console until Ctrl-C; exit code 0, or 1 when the port cannot be bound."""
    config = config_from_args(args)
    # The control tick shares the GIL with request handlers and viser: hand it over sooner
    # than the default 5 ms so a waiting tick is not delayed by a busy handler.
    sys.setswitchinterval(0.001)
    try:
        try:
            import uvloop  # optional (uvicorn[standard]): a faster event loop for HTTP/WebSocket work

            runner = uvloop.run
        except ImportError:
            runner = asyncio.run
        runner(serve(config))
    except KeyboardInterrupt:
        pass
    except OSError as exc:
        if isinstance(exc, VertipError):
            raise
        print(f"vertip serve: {exc} (is port {config.port} in use? try --port 0)", file=sys.stderr)
        return 1
    return 0
