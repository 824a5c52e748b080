"""`vertip replay FILE [--speed X]`: play a recording into a viser scene (and print its address)."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(subparsers) -> None:
    """Add ``vertip replay`` to the CLI."""
    p = subparsers.add_parser("replay", help="play a recording back in the 3-D scene")
    p.add_argument("file", type=Path)
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--viser-port", type=int, default=0)
    p.add_argument("--loop", action="store_true", help="start again at the end")
    p.add_argument("--no-viser", action="store_true", help="no scene: just play through (for checks)")
    p.add_argument(
        "--exit-at-end",
        action="store_true",
        help="close the 3-D view when the recording ends (default: keep showing its last frame until Ctrl-C)",
    )
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    """Play a recording back in the 3-D scene at ``--speed``; exit code 0. Raises InvalidInputError for a missing file
    or a speed outside (0, 100]."""
    from vertip.core.config import RobotGeometry
    from vertip.core.errors import InvalidInputError
    from vertip.server.recording import read_recording
    from vertip.server.replay import Replayer

    if not args.file.is_file():
        raise InvalidInputError(f"{args.file} does not exist")
    if not (0 < args.speed <= 100):
        raise InvalidInputError("--speed must be in (0, 100]")
    rec = read_recording(args.file)
    scene = None
    if not args.no_viser:
        from vertip.server.scene import Scene

        geo = rec.header.get("config", {}).get("geometry")
        scene = Scene(RobotGeometry.from_dict(geo) if geo else RobotGeometry(), port=args.viser_port)
        pts = (rec.header.get("run") or {}).get("points_mm")
        if pts:
            scene.set_planned_path(pts)
        print(
            f"replaying {args.file.name} ({rec.duration_s:.1f} s{', truncated' if rec.truncated else ''}) "
            f"at {args.speed}x - 3-D scene: {scene.url}   Ctrl-C to stop",
            flush=True,
        )
    rp = Replayer(rec, args.file.name, speed=args.speed, scene=scene)
    try:
        t_last = time.monotonic()
        while True:
            time.sleep(0.02)
            now = time.monotonic()
            rp.step_to(rp.t_s + (now - t_last) * args.speed)
            t_last = now
            if rp.done:
                if not args.loop:
                    break
                rp.seek(0.0)
        if scene is not None and not args.exit_at_end:
            # A browser on the scene would fall to "Connecting..." if the server went away: keep the
            # last frame on screen and say so.
            print(
                f"replay finished ({rp.emitted} ticks, {rec.duration_s:.1f} s); the 3-D view keeps the last frame "
                f"at {scene.url}   Ctrl-C to close it",
                flush=True,
            )
            while True:
                time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        if scene is not None:
            scene.close()
    print(f"played {rp.emitted} ticks", flush=True)
    return 0
