"""`vertip` command line. Each command lives in its own module under vertip.server.commands.

A command module exposes ``register(subparsers)`` which adds its parser and sets
``func(args) -> int``. Modules are imported lazily so `vertip kin` never imports viser.
Benchmarks are `vertip bench NAME`, one module ``vertip.server.commands.bench_NAME`` each,
exposing ``add_arguments(parser)`` and ``run(args) -> dict`` (printed as JSON).
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

COMMANDS = ("kin", "serve", "run", "replay", "report", "export", "sweep", "doctor", "calibrate")
BENCHES = ("ik", "tracking", "drivers", "loop", "suction", "rigid", "http")


def _bench(args: argparse.Namespace) -> int:
    mod = importlib.import_module(f"vertip.server.commands.bench_{args.bench_name}")
    result = mod.run(args)
    json.dump(result, sys.stdout, indent=2, default=float)
    sys.stdout.write("\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``vertip`` argparse parser with every available command and ``bench`` sub-command registered."""
    parser = argparse.ArgumentParser(prog="vertip", description="Vertip soft-robot suction console")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        try:
            mod = importlib.import_module(f"vertip.server.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"vertip.server.commands.{name}":
                raise
            continue  # command not built yet
        mod.register(sub)
    bench = sub.add_parser("bench", help="benchmarks; each prints JSON")
    bsub = bench.add_subparsers(dest="bench_name", required=True)
    for name in BENCHES:
        try:
            mod = importlib.import_module(f"vertip.server.commands.bench_{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"vertip.server.commands.bench_{name}":
                raise
            continue
        p = bsub.add_parser(name, help=(mod.__doc__ or "").strip().splitlines()[0] if mod.__doc__ else None)
        p.add_argument("--json", action="store_true", help="print JSON (the only output format)")
        mod.add_arguments(p)
        p.set_defaults(func=_bench)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the ``vertip`` CLI; returns the exit code (2 with the message on stderr for a VertipError)."""
    from vertip.core.errors import VertipError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except VertipError as exc:
        print(f"vertip: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
