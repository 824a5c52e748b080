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
    p.add_argument("--host", default="127.0.0.1", help="bind address (beyond localhost needs --token)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (0 = any free port)")
    p.add_argument("--token", default=None, help="operator token (default: a random one, printed in the URL)")
    p.add_argument("--rate-hz", type=float, default=20.0, help="control loop rate (default 20, the camera's)")
    p.add_argument("--recordings", default="recordings", help="folder for session recordings")
    p.add_argument("--scenario", default="paper", help="simulator scenario")
    p.add_argument("--seed", type=int, default=0, help="simulator seed")
    p.add_argument("--hardware", default=None, metavar="FILE", help="run the real rig described by this TOML")
    p.add_argument("--camera-calibration", default=None, metavar="FILE",
                   help="hardware: JSON {\"camera_to_rcm\": 4x4} camera pose in the RCM frame")
    p.add_argument("--cable-calibration", default=None, metavar="FILE",
                   help="hardware: pretension zero calibration to apply at start (see `vertip calibrate`)")
    p.add_argument("--no-viser", action="store_true", help="do not start the 3-D scene server")
    p.add_argument("--viser-port", type=int, default=0, help="viser port (0 = any free port)")
    p.add_argument("--in-process", action="store_true",
                   help="run the control loop as a thread of the server process instead of its own process "
                        "(debugging; its timing then shares the GIL with the API)")


def config_from_args(args: argparse.Namespace) -> ServerConfig:
    return ServerConfig(host=args.host, port=args.port, token=args.token, rate_hz=args.rate_hz,
                        recordings_dir=Path(args.recordings), scenario=args.scenario, seed=args.seed,
                        hardware=args.hardware, camera_calibration=args.camera_calibration,
                        cable_calibration=args.cable_calibration, viser=not args.no_viser, viser_port=args.viser_port,
                        control_process=not getattr(args, "in_process", False)).with_token()


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="start the operator console (simulated robot unless --hardware)",
                              description="Start the Vertip console and print the URL to open.")
    add_server_arguments(p)
    p.set_defaults(func=main)


async def serve(config: ServerConfig, *, ready=None) -> None:
    import uvicorn

    from vertip.server.app import create_app

    app = create_app(config)
    family = socket.AF_INET6 if ":" in config.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((config.host, config.port))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, ws="websockets-sansio", lifespan="on",
                                        ws_per_message_deflate=False,  # 20 clients x every tick: not worth the CPU
                                        timeout_keep_alive=30))
    task = asyncio.create_task(server.serve(sockets=[sock]))
    while not server.started and not task.done():
        await asyncio.sleep(0.05)
    if server.started:
        host = "127.0.0.1" if config.host in ("0.0.0.0", "::") else config.host
        url = f"http://{host}:{port}/?token={config.token}"
        viser = app.state.ctx.viser_url
        mode = f"hardware ({config.hardware})" if config.hardware else "simulated robot and camera"
        print(f"Vertip console ({mode}) - open: {url}", flush=True)
        print(f"  3-D scene (viser): {viser or 'off'}   API schema: http://{host}:{port}/api/openapi.json (token)   Ctrl-C to stop",
              flush=True)
        if ready is not None:
            ready(url, port, viser)
    await task


def main(args: argparse.Namespace) -> int:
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
