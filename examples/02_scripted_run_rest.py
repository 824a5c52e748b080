"""A scripted run over the REST API of a running console, with ``vertip.server.client``.

Start a console first (it prints the URL with its token), then run a trajectory through it:

    vertip serve --port 8000 --token my-secret-token
    python examples/02_scripted_run_rest.py --url http://127.0.0.1:8000 --token my-secret-token

``scripted_run`` takes the control lease, keeps it alive with a heartbeat thread, enables,
homes, starts the run, polls it and releases the lease; this prints the RMSE row of Table I.
If a browser holds control the script says who and exits with 4; ``--take-control`` waits for
the holder to release it (or for its lease to lapse).
"""

from __future__ import annotations

import argparse
import sys

import httpx

from vertip.server.client import ConsoleError, ControlHeld, scripted_run


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="one scripted run over REST")
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", required=True)
    ap.add_argument("--name", default="oval", help="a trajectory name (GET /api/trajectories)")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per trial")
    ap.add_argument("--take-control", action="store_true", help="wait for whoever holds control to release it")
    args = ap.parse_args(argv)

    with httpx.Client(base_url=args.url, headers={"Authorization": f"Bearer {args.token}"}, timeout=30) as http:
        try:
            info = scripted_run(http, args.name, duration_s=args.duration, trials=1, take_control=args.take_control)
        except ControlHeld as exc:  # held by someone else: says who and what to do
            print(f"02_scripted_run_rest.py: {exc}", file=sys.stderr)
            return 4
        except (ConsoleError, httpx.HTTPError) as exc:
            print(f"02_scripted_run_rest.py: {exc}", file=sys.stderr)
            return 1
    print(f"run {info['run_id']}: {info['state']}, recording {info['recording_id']}")
    table = (info.get("result") or {}).get("table")
    if table:
        print("RMSE " + "  ".join(f"{k} {table[k]:.3f}" for k in ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg")))
    return 0 if info["state"] == "done" else 1


if __name__ == "__main__":
    raise SystemExit(main())
