"""`vertip run NAME`: run a trajectory through the console's REST API and print Table I."""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import threading

from vertip.core.trajectories import TRAJECTORY_NAMES


def register(subparsers) -> None:
    p = subparsers.add_parser("run", help="run a trajectory via the console API and print the RMSE table")
    p.add_argument("name", choices=list(TRAJECTORY_NAMES), help="trajectory")
    p.add_argument("--duration", type=float, default=None, help="seconds per trial (default: the paper's)")
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--open-loop", action="store_true", help="feed-forward only (no visual feedback)")
    p.add_argument("--url", default=None, help="console base URL (default: an in-process simulated console)")
    p.add_argument("--token", default=None, help="operator token of the console at --url")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--rate-hz", type=float, default=20.0, help="in-process console loop rate")
    p.add_argument("--scenario", default="paper", help="in-process simulator scenario")
    p.add_argument("--recordings", default="recordings", help="in-process console recordings folder")
    p.set_defaults(func=main)


def _print(info: dict, as_json: bool) -> None:
    if as_json:
        json.dump(info, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
        return
    from vertip.core.metrics import format_table

    res = info.get("result") or {}
    print(f"run {info['run_id']} {info['name']}: {info['state']}, {info['trials']} trial(s), {info['loop']} loop, "
          f"recording {info['recording_id']}")
    if res.get("table"):
        print(format_table({info["name"]: res["table"]}, title=f"RMSE N={res['n_trials']}"))


def _remote(args) -> dict:
    import httpx

    from vertip.server.client import scripted_run

    if not args.token:
        raise SystemExit("vertip run: --url needs --token (the token= in the URL printed by `vertip serve`)")
    with httpx.Client(base_url=args.url.rstrip("/"), headers={"Authorization": f"Bearer {args.token}"},
                      timeout=30.0) as http:
        return scripted_run(http, args.name, duration_s=args.duration, trials=args.trials,
                            loop="open" if args.open_loop else "closed")


def _in_process(args) -> dict:
    """Start a simulated console on a free loopback port in this process and drive it over HTTP."""
    import uvicorn
    import httpx

    from vertip.server.app import create_app
    from vertip.server.client import scripted_run
    from vertip.server.config import ServerConfig

    cfg = ServerConfig(port=0, rate_hz=args.rate_hz, scenario=args.scenario, viser=False,
                       recordings_dir=args.recordings).with_token()
    app = create_app(cfg)
    import socket

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    th = threading.Thread(target=lambda: asyncio.run(server.serve(sockets=[sock])), daemon=True)
    th.start()
    try:
        import time
        while not server.started:
            time.sleep(0.02)
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {cfg.token}"},
                          timeout=30.0) as http:
            return scripted_run(http, args.name, duration_s=args.duration, trials=args.trials,
                                loop="open" if args.open_loop else "closed")
    finally:
        server.should_exit = True
        th.join(10)


def main(args: argparse.Namespace) -> int:
    info = _remote(args) if args.url else _in_process(args)
    _print(info, args.json)
    return 0 if info["state"] == "done" else 1
