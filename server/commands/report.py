"""`vertip report FILE...`: recompute the Table I result of recordings; with --html/--png/--svg,
write a shareable report (figures, Table I/II beside the paper's hardware values, side by side)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    """Add ``vertip report`` to the CLI."""
    p = subparsers.add_parser("report", help="RMSE table of recordings; --html writes a self-contained report page")
    p.add_argument("files", type=Path, nargs="+", metavar="FILE", help="recording(s) (.jsonl)")
    p.add_argument("--json", action="store_true", help="print JSON (one object, or a list for several files)")
    p.add_argument("--html", type=Path, default=None, metavar="OUT", help="write one self-contained HTML report")
    p.add_argument("--png", type=Path, default=None, metavar="DIR", help="write the figures as PNG into DIR")
    p.add_argument("--svg", type=Path, default=None, metavar="DIR", help="write the figures as SVG into DIR")
    p.add_argument("--title", default="Vertip report")
    p.add_argument(
        "--rigid-max-tilt-deg",
        type=float,
        default=None,
        help="pivot cone of the rigid tool shown beside the soft robot (default: core.rigid's)",
    )
    p.set_defaults(func=main)


def _print_text(rep: dict) -> None:
    from vertip.core.metrics import format_table

    print(
        f"{rep['id']}: {rep['n_ticks']} ticks, {rep['n_events']} events, {rep['duration_s']:.2f} s"
        f"{', TRUNCATED (crash?)' if rep['truncated'] else ''}{'' if rep['complete'] else ', no end line'}"
    )
    for problem in rep.get("problems", ()):
        print(f"  note: {problem}")
    res = rep["result"]
    if res:
        print(format_table({rep["run"]["name"] or "run": res["table"]}, title=f"RMSE N={res['n_trials']}"))
    else:
        print("no tracking samples in this recording")


def main(args: argparse.Namespace) -> int:
    """Print the RMSE table (mm, deg) of each recording, and write the HTML/PNG/SVG report when asked. Raises
    InvalidInputError for a missing file."""
    from vertip.core.errors import InvalidInputError
    from vertip.server.recording import report

    for f in args.files:
        if not f.is_file():
            raise InvalidInputError(f"{f} does not exist")
    reps = [report(f) for f in args.files]
    if args.html or args.png or args.svg:
        from vertip.core.rigid import DEFAULT_MAX_TILT_DEG
        from vertip.server.reports import build_report

        out = build_report(
            args.files,
            title=args.title,
            html_out=args.html,
            png_dir=args.png,
            svg_dir=args.svg,
            max_tilt_deg=DEFAULT_MAX_TILT_DEG if args.rigid_max_tilt_deg is None else args.rigid_max_tilt_deg,
        )
        if not args.json:
            for p in out.written:
                print(f"wrote {p}")
    if args.json:
        json.dump(reps[0] if len(reps) == 1 else reps, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
        return 0
    for rep in reps:
        _print_text(rep)
    return 0
