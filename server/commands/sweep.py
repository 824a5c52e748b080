"""`vertip sweep SPEC.toml`: a grid or random sample of simulated trials -> results table + report.

Runs on the local cores by default (a process pool), on Ray with ``--ray local|auto|ADDRESS``
(optional extra: pip install 'vertip[ray]'). ``--serial-baseline`` also runs the same tasks one
after another in this process and reports the speed-up and that the results agree.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any


def register(subparsers) -> None:
    """Add ``vertip sweep`` to the CLI."""
    p = subparsers.add_parser("sweep", help="run an evaluation sweep (TOML spec) locally or on Ray")
    p.add_argument("spec", type=Path, help="sweep spec (.toml); see vertip.server.sweep.spec")
    p.add_argument("--out", type=Path, default=Path("sweeps"), help="output folder")
    p.add_argument("--workers", type=int, default=None, help="local processes (default: the CPU count)")
    p.add_argument("--ray", default=None, metavar="local|auto|ADDRESS", help="run the tasks on Ray instead")
    p.add_argument(
        "--serial-baseline", action="store_true", help="also run the tasks one after another and report the speed-up"
    )
    p.add_argument("--limit", type=int, default=None, help="only the first N tasks (a dry run of a big spec)")
    p.add_argument("--json", action="store_true", help="print the timing summary as JSON")
    p.set_defaults(func=main)


def compare_rows(a: list[dict], b: list[dict]) -> list[str]:
    """Differences between two runs' rows, ignoring timing columns (empty list: identical)."""
    from vertip.server.sweep import TIMING_COLUMNS

    diffs = []
    if len(a) != len(b):
        return [f"{len(a)} rows vs {len(b)}"]
    for ra, rb in zip(a, b, strict=False):
        for k in sorted(set(ra) | set(rb)):
            if k not in TIMING_COLUMNS and ra.get(k) != rb.get(k):
                diffs.append(f"task {ra.get('index')}: {k} {ra.get(k)!r} != {rb.get(k)!r}")
    return diffs


def main(args: argparse.Namespace) -> int:
    """Run a sweep spec locally or on Ray and write its outputs and timing. Raises ConfigError for a spec with no
    tasks."""
    from vertip.core.errors import ConfigError
    from vertip.server.sweep import load_spec, run_local, run_ray, run_serial
    from vertip.server.sweep.report import write_outputs

    spec = load_spec(args.spec)
    tasks = spec.tasks()[: args.limit] if args.limit else spec.tasks()
    if not tasks:
        raise ConfigError(f"{args.spec}: the spec gives no tasks")
    workers = args.workers or os.cpu_count() or 1
    res = run_ray(tasks, args.ray, num_cpus=workers) if args.ray else run_local(tasks, workers)
    timing: dict[str, Any] = {
        "spec": str(args.spec),
        "tasks": len(tasks),
        "engine": res.engine,
        "workers": res.workers,
        "wall_s": res.wall_s,
        "startup_s": res.startup_s,
        "task_wall_s_sum": sum(r["task_wall_s"] for r in res.rows),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
    }
    if args.serial_baseline:
        base = run_serial(tasks)
        timing["serial_wall_s"] = base.wall_s
        timing["speedup_over_serial"] = base.wall_s / res.wall_s
        diffs = compare_rows(base.rows, res.rows)
        timing["results_agree_with_serial"] = not diffs
        timing["differences"] = diffs[:20]
    timing["outputs"] = write_outputs(res.rows, args.out, name=spec.name, timing=timing)
    if args.json:
        json.dump(timing, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(
            f"{len(tasks)} tasks on {res.engine}: {res.wall_s:.1f} s"
            + (
                f" (serial {timing['serial_wall_s']:.1f} s, x{timing['speedup_over_serial']:.2f})"
                if args.serial_baseline
                else ""
            )
        )
        for _k, v in timing["outputs"].items():
            print(f"wrote {v}")
    return 0 if timing.get("results_agree_with_serial", True) else 1
