"""`vertip export FILE --mcap OUT [--parquet OUT]`: a recording for Foxglove (MCAP) and for analysis (Parquet)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    """Add ``vertip export`` to the CLI."""
    p = subparsers.add_parser("export", help="convert a recording to MCAP (Foxglove) and/or Parquet")
    p.add_argument("file", type=Path, help="recording (.jsonl)")
    p.add_argument("--mcap", type=Path, default=None, metavar="OUT", help="write an MCAP file (JSON + JSON Schema)")
    p.add_argument(
        "--parquet",
        type=Path,
        default=None,
        metavar="OUT",
        help="write the ticks as Parquet (events beside it as OUT-stem.events.parquet)",
    )
    p.add_argument(
        "--camera-hz",
        type=float,
        default=2.0,
        help="simulated recordings: camera frames re-rendered from the recorded configuration at this rate (0: none)",
    )
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=main)


def geometry_of(header: dict):
    """The robot geometry a recording header was made with (the default geometry if none is recorded)."""
    from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry

    g = (header.get("config") or {}).get("geometry")
    return RobotGeometry.from_dict(g) if g else DEFAULT_GEOMETRY


def main(args: argparse.Namespace) -> int:
    """Convert a recording to MCAP and/or Parquet; exit code 0. Raises InvalidInputError for a missing file, no output,
    or ``--camera-hz`` < 0."""
    from vertip.core.errors import InvalidInputError
    from vertip.server.export import export_mcap, export_parquet
    from vertip.server.recording import read_recording

    if not args.file.is_file():
        raise InvalidInputError(f"{args.file} does not exist")
    if args.mcap is None and args.parquet is None:
        raise InvalidInputError("nothing to do: give --mcap OUT and/or --parquet OUT")
    if args.camera_hz < 0:
        raise InvalidInputError(f"--camera-hz must be >= 0, got {args.camera_hz}")
    rec = read_recording(args.file)
    out: dict = {"recording": args.file.name, "ticks": len(rec.ticks), "events": len(rec.events)}
    if args.mcap is not None:
        geometry = geometry_of(rec.header)
        render = None
        if args.camera_hz > 0 and (rec.header.get("mode") or "sim") == "sim":
            from vertip.server.export.camera import sim_camera_renderer

            render = sim_camera_renderer(geometry)
        out["mcap"] = {
            "path": str(args.mcap),
            "messages": export_mcap(rec, args.mcap, geometry, camera_hz=args.camera_hz, render=render),
        }
    if args.parquet is not None:
        out["parquet"] = [str(p) for p in export_parquet(rec, args.parquet)]
    if args.json:
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        if "mcap" in out:
            n = sum(out["mcap"]["messages"].values())
            print(f"wrote {args.mcap}: {len(out['mcap']['messages'])} channels, {n} messages")
        for p in out.get("parquet", []):
            print(f"wrote {p}")
    return 0
