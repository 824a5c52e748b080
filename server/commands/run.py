"""`vertip run NAME | --csv FILE`: run a trajectory through the console's REST API and print Table I.

Exit codes: 0 done; 2 the run ended in FAULT; 3 aborted or paused out (by the operator, the
dead-man or a lease change); 4 the control lease is held by someone else. With ``--json`` the
printed run info carries ``fault`` and ``reason`` whenever the run did not complete.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import threading
from pathlib import Path

from vertip.core.trajectories import TRAJECTORY_NAMES

EXIT_DONE, EXIT_FAULT, EXIT_ABORTED, EXIT_LEASE = 0, 2, 3, 4
MAX_CSV_POINTS = 5000  # the API's limit on points_mm


def register(subparsers) -> None:
    """Add ``vertip run`` to the CLI."""
    p = subparsers.add_parser("run", help="run a trajectory via the console API and print the RMSE table")
    p.add_argument("name", nargs="?", choices=list(TRAJECTORY_NAMES), help="trajectory (or --csv FILE)")
    p.add_argument(
        "--csv",
        type=Path,
        default=None,
        metavar="FILE",
        help="custom path: lines x,y[,z] in mm in the RCM frame (header optional; z defaults to the "
        "work plane), run as 'custom' like the page's Custom CSV",
    )
    p.add_argument(
        "--duration", type=float, default=None, help="seconds per trial (default: the paper's; 20 for --csv)"
    )
    p.add_argument("--trials", type=int, default=1)
    p.add_argument("--open-loop", action="store_true", help="feed-forward only (no visual feedback)")
    p.add_argument("--url", default=None, help="console base URL (default: an in-process simulated console)")
    p.add_argument("--token", default=None, help="operator token of the console at --url")
    p.add_argument(
        "--take-control",
        action="store_true",
        help="if someone else holds control, wait (up to 60 s) for them to release it instead of stopping",
    )
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--rate-hz", type=float, default=20.0, help="in-process console loop rate")
    p.add_argument("--scenario", default="paper", help="in-process simulator scenario")
    p.add_argument("--recordings", default="recordings", help="in-process console recordings folder")
    p.set_defaults(func=main)


def read_csv_points(text: str, z_mm: float) -> list[list[float]]:
    """Lines ``x,y[,z]`` in mm (',', ';', tab or space separated; '#' comments and a header allowed),
    as the page reads them. Without z a point lies on the work plane ``z_mm``."""
    import re

    from vertip.core.errors import InvalidInputError

    pts: list[list[float]] = []
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c for c in re.split(r"[,;\t ]+", s) if c]
        try:
            nums = [float(c) for c in cells]
        except ValueError:
            if not pts:
                continue  # header line
            raise InvalidInputError(f"CSV line {n}: {s!r} is not numbers; expected x,y[,z] in mm") from None
        if len(nums) not in (2, 3):
            raise InvalidInputError(f"CSV line {n}: {s!r} has {len(nums)} values; expected x,y or x,y,z (mm)")
        pts.append([nums[0], nums[1], nums[2] if len(nums) == 3 else float(z_mm)])
    if len(pts) < 2:
        raise InvalidInputError("the CSV needs at least 2 points (one x,y[,z] line in mm each)")
    if len(pts) > MAX_CSV_POINTS:
        raise InvalidInputError(
            f"the CSV has {len(pts)} points; the console takes at most {MAX_CSV_POINTS}: "
            "thin it out (the path is resampled to the loop rate anyway)"
        )
    return pts


def _print(info: dict, as_json: bool) -> None:
    if as_json:
        json.dump(info, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
        return
    from vertip.core.metrics import format_table

    res = info.get("result") or {}
    print(
        f"run {info['run_id']} {info['name']}: {info['state']}, {info['trials']} trial(s), {info['loop']} loop, "
        f"recording {info['recording_id']}"
    )
    if info.get("reason"):
        print(f"reason: {info['reason']}")
    if res.get("table"):
        print(format_table({info["name"]: res["table"]}, title=f"RMSE N={res['n_trials']}"))


def _drive(http, args) -> dict:
    from vertip.server.client import scripted_run

    name, points = args.name, None
    if args.csv is not None:
        z = http.get("/api/trajectories").json()["work_plane_z_mm"]
        points = read_csv_points(args.csv.read_text(), z)
        name = "custom"
    return scripted_run(
        http,
        name,
        duration_s=args.duration,
        trials=args.trials,
        points_mm=points,
        loop="open" if args.open_loop else "closed",
        take_control=args.take_control,
    )


def _remote(args) -> dict:
    import httpx

    if not args.token:
        raise SystemExit("vertip run: --url needs --token (the token= in the URL printed by `vertip serve`)")
    with httpx.Client(
        base_url=args.url.rstrip("/"), headers={"Authorization": f"Bearer {args.token}"}, timeout=30.0
    ) as http:
        return _drive(http, args)


def sim_rig_on_loop_clock(cfg):
    """The in-process simulator's rig with a camera that renders on the control loop's own tick.

    The console's default sim camera renders in its own grabber thread (like a real camera
    driver); on a loaded machine that thread can be starved while the loop still ticks, and
    the loop then faults on a stale camera ("no new frame for 0.66 s") although nothing is
    wrong with the robot. Here each tick's ``camera.latest()`` renders the newest frame due on
    the loop's clock, so the simulated world and its camera advance exactly with the run."""
    from vertip.drivers.sim import make_sim_rig

    return make_sim_rig(
        cfg.geometry, scenario=cfg.scenario, seed=cfg.seed, camera_fps=cfg.camera_fps, threaded_camera=False
    )


@contextlib.contextmanager
def in_process_console(cfg, *, rig=None):
    """A console app on a free loopback port in a thread of this process; yields (base_url, app)."""
    import socket
    import time

    import uvicorn

    from vertip.server.app import create_app

    app = create_app(cfg, rig=rig)
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", ws="websockets-sansio"))
    th = threading.Thread(target=lambda: asyncio.run(server.serve(sockets=[sock])), daemon=True)
    th.start()
    try:
        while not server.started:
            if not th.is_alive():
                raise RuntimeError("the in-process console did not start")
            time.sleep(0.02)
        yield f"http://127.0.0.1:{port}", app
    finally:
        server.should_exit = True
        th.join(10)


def _in_process(args) -> dict:
    """Start a simulated console on a free loopback port in this process and drive it over HTTP."""
    import httpx

    from vertip.server.config import ServerConfig

    cfg = ServerConfig(
        port=0, rate_hz=args.rate_hz, scenario=args.scenario, viser=False, recordings_dir=args.recordings
    ).with_token()
    with in_process_console(cfg, rig=sim_rig_on_loop_clock(cfg)) as (base, _app):
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {cfg.token}"}, timeout=30.0) as http:
            return _drive(http, args)


def exit_code(info: dict) -> int:
    """Exit code for a finished run's info: done, fault, or aborted."""
    return {"done": EXIT_DONE, "fault": EXIT_FAULT}.get(info["state"], EXIT_ABORTED)


def main(args: argparse.Namespace) -> int:
    """Run a trajectory (named or ``--csv`` in the RCM frame, mm) on a console at ``--url`` or an in-process simulator
    and print the result; the exit code says how it ended (``EXIT_LEASE`` when control is held)."""
    from vertip.server.client import ControlHeld

    if (args.name is None) == (args.csv is None):
        raise SystemExit("vertip run: give a trajectory NAME or --csv FILE (one of them)")
    try:
        info = _remote(args) if args.url else _in_process(args)
    except ControlHeld as exc:
        if args.json:
            _print({"state": "refused", "reason": str(exc), "holder": exc.holder}, True)
        else:
            print(f"vertip run: {exc}", file=sys.stderr)
        return EXIT_LEASE
    _print(info, args.json)
    return exit_code(info)
