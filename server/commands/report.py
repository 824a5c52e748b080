"""`vertip report FILE`: recompute the Table I result of a recording."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="recompute the RMSE table of a recording")
    p.add_argument("file", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from vertip.core.errors import InvalidInputError
    from vertip.server.recording import report

    if not args.file.is_file():
        raise InvalidInputError(f"{args.file} does not exist")
    rep = report(args.file)
    if args.json:
        json.dump(rep, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
        return 0
    from vertip.core.metrics import format_table

    print(f"{rep['id']}: {rep['n_ticks']} ticks, {rep['n_events']} events, {rep['duration_s']:.2f} s"
          f"{', TRUNCATED (crash?)' if rep['truncated'] else ''}{'' if rep['complete'] else ', no end line'}")
    res = rep["result"]
    if res:
        print(format_table({rep["run"]["name"] or "run": res["table"]}, title=f"RMSE N={res['n_trials']}"))
    else:
        print("no tracking samples in this recording")
    return 0
