"""Run one of the paper's trajectories through a running Vertip console and print Table I.

Start a console first (it prints the URL with the token):

    vertip serve                      # simulated robot, http://127.0.0.1:8000/?token=...
    python examples/scripted_run.py --url http://127.0.0.1:8000 --token <token> --name oval --trials 2

Everything goes through the public REST API with httpx: take the control lease, enable, home,
start the run, poll it, print the RMSE table, release the lease.
"""
from __future__ import annotations

import argparse
import time

import httpx


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", required=True)
    ap.add_argument("--name", default="oval")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--open-loop", action="store_true")
    args = ap.parse_args()

    me = {"X-Client-Id": "example-script"}
    with httpx.Client(base_url=args.url, headers={"Authorization": f"Bearer {args.token}", **me}, timeout=30) as http:
        http.post("/api/control/acquire", json={"client_id": "example-script", "name": "scripted_run.py"}).raise_for_status()
        try:
            state = http.get("/api/status").json()["state"]
            if state == "DISABLED":
                state = http.post("/api/enable").json()["state"]
            if state == "ENABLED":
                state = http.post("/api/home").json()["state"]
            while state != "READY":
                if state == "FAULT":
                    raise SystemExit(f"console in FAULT: {http.get('/api/status').json()['fault']}")
                time.sleep(0.2)
                state = http.get("/api/status").json()["state"]
            r = http.post("/api/runs", json={"name": args.name, "duration_s": args.duration, "trials": args.trials,
                                             "loop": "open" if args.open_loop else "closed"})
            if r.status_code != 201:
                raise SystemExit(f"run refused: {r.status_code} {r.json()['detail']}")
            run_id = r.json()["run_id"]
            while (info := http.get(f"/api/runs/{run_id}").json())["state"] in ("running", "paused"):
                print(f"\r{info['name']} trial {info['trial']}/{info['trials']} {100 * info['progress']:5.1f} %", end="")
                time.sleep(0.5)
            print()
        finally:
            http.post("/api/control/release", json={"client_id": "example-script"})
    t = (info.get("result") or {}).get("table")
    print(f"run {run_id}: {info['state']}, recording {info['recording_id']}")
    if t:
        print(f"{'':10}{'X (mm)':>9}{'Y (mm)':>9}{'Z (mm)':>9}{'|p| (mm)':>10}{'Θ (°)':>8}")
        print(f"{info['name']:10}{t['x_mm']:9.3f}{t['y_mm']:9.3f}{t['z_mm']:9.3f}{t['norm_mm']:10.3f}{t['theta_deg']:8.3f}")
    return 0 if info["state"] == "done" else 1


if __name__ == "__main__":
    raise SystemExit(main())
