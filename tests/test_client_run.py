"""`vertip run` and the scripted client against a real in-process console (uvicorn on loopback,
simulated rig whose camera renders on the loop's tick): custom CSV paths, a held lease, the
lease kept alive by the client's heartbeat thread, and a fault's reason in the JSON and exit code."""

from __future__ import annotations

import json
import threading
import time

import httpx
import pytest

from vertip.server.client import HEARTBEAT_HZ, ControlHeld, Heartbeat, acquire, scripted_run
from vertip.server.commands.run import (
    EXIT_FAULT,
    EXIT_LEASE,
    in_process_console,
    read_csv_points,
    sim_rig_on_loop_clock,
)
from vertip.server.config import ServerConfig

TOKEN = "client-test-token-0123"
LEASE_S = 1.5  # short: a client that stops beating loses control within a few polls


@pytest.fixture(scope="module")
def console(tmp_path_factory):
    cfg = ServerConfig(
        port=0,
        viser=False,
        token=TOKEN,
        lease_s=LEASE_S,
        approach_speed_mm_s=60.0,
        recordings_dir=tmp_path_factory.mktemp("rec"),
        planner_process=False,
    )
    rig = sim_rig_on_loop_clock(cfg)
    with in_process_console(cfg, rig=rig) as (base, app):
        yield base, rig


def client(base: str) -> httpx.Client:
    return httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10.0)


def test_read_csv_points_like_the_page():
    pts = read_csv_points("x_mm,y_mm\n# a comment\n1, 2\n3;4;150\n5\t6\n", z_mm=170.0)
    assert pts == [[1.0, 2.0, 170.0], [3.0, 4.0, 150.0], [5.0, 6.0, 170.0]]
    from vertip.core.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="at least 2 points"):
        read_csv_points("1,2\n", z_mm=170.0)
    with pytest.raises(InvalidInputError, match="line 3"):
        read_csv_points("1,2\n3,4\nfoo,5\n", z_mm=170.0)


def test_heartbeat_thread_beats_at_least_4_hz_and_stops():
    posts: list[float] = []

    class Fake:
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def post(self, path, json=None, headers=None):
            posts.append(time.monotonic())
            assert path == "/api/control/heartbeat" and headers == {"X-Lease": "me"}  # the lease secret
            return httpx.Response(200, json={"renewed": True})

    with Heartbeat(lambda: Fake(), "me"):
        time.sleep(1.0)
    n = len(posts)
    time.sleep(0.3)
    assert len(posts) == n, "beats must stop with the context"
    assert n >= 4, f"{n} heartbeats in 1 s"
    gaps = [b - a for a, b in zip(posts, posts[1:], strict=False)]
    assert max(gaps) < 0.3  # never a silence the dead-man could take for a vanished client
    assert HEARTBEAT_HZ >= 4
    with pytest.raises(ValueError):
        Heartbeat(lambda: Fake(), "me", rate_hz=2.0)


def test_held_lease_is_a_clear_refusal_with_exit_code_and_take_control_waits(console, capsys):
    base, _ = console
    from vertip.server.cli import main

    with client(base) as other:
        r = other.post("/api/control/acquire", json={"client_id": "web-abc", "name": "browser on Linux"})
        r.raise_for_status()
        web_lease = {"X-Lease": r.json()["lease"]}
        stop = threading.Event()

        def beat():  # the browser keeps its lease alive
            while not stop.wait(0.1):
                other.post("/api/control/heartbeat", headers=web_lease)

        keep = threading.Thread(target=beat)
        keep.start()
        try:
            rc = main(["run", "oval", "--duration", "1", "--url", base, "--token", TOKEN])
            err = capsys.readouterr().err
            assert rc == EXIT_LEASE
            assert "browser on Linux" in err and "Release control" in err and "--take-control" in err
            # --take-control: waits until the browser lets go, then takes it
            with client(base) as http:
                t = threading.Timer(
                    1.0, lambda: (stop.set(), keep.join(), other.post("/api/control/release", headers=web_lease))
                )
                t.start()
                t0 = time.monotonic()
                got = acquire(http, "cli-test", "test", take_control=True, wait_s=10.0)
                assert got["holder"]["client_id"].startswith("cli-test") and time.monotonic() - t0 >= 0.9
                http.post("/api/control/release", headers={"X-Lease": got["lease"]})
                t.join()
        finally:
            stop.set()
            keep.join()
    with client(base) as http:  # still held after the wait: a refusal that says so
        r = http.post("/api/control/acquire", json={"client_id": "x1", "name": "x1"})
        r.raise_for_status()
        with pytest.raises(ControlHeld, match="still held by 'x1"):
            acquire(http, "x2", "x2", take_control=True, wait_s=0.6)
        http.post("/api/control/release", headers={"X-Lease": r.json()["lease"]})


def test_csv_run_keeps_its_lease_alive_with_heartbeats(console, tmp_path):
    """The run outlasts the lease (1.5 s); while the script's main thread is busy for 2 s (no
    requests of its own, which would also renew the lease) only the heartbeat thread keeps it."""
    base, _ = console
    seen: list[dict] = []
    busy = []
    with client(base) as http, client(base) as probe:

        def progress(info):
            if info["state"] == "running" and not busy:
                busy.append(time.monotonic())
                time.sleep(2.0)  # e.g. the script plots something: it sends nothing meanwhile
            seen.append(probe.get("/api/control").json()["holder"] or {})

        pts = read_csv_points(
            "\n".join(f"{x},{y}" for x, y in ((-10, 0), (0, 10), (10, 0), (0, -10), (-10, 0))),
            z_mm=http.get("/api/trajectories").json()["work_plane_z_mm"],
        )
        t0 = time.monotonic()
        info = scripted_run(http, "custom", points_mm=pts, duration_s=2.0, trials=2, progress=progress)
        elapsed = time.monotonic() - t0
    assert info["state"] == "done", info.get("reason")
    assert info["result"]["n_trials"] == 2 and info["name"] == "custom"
    assert len(seen) >= 5 and all("vertip run" in (h.get("name") or "") for h in seen), seen[:3]
    assert max(h["last_seen_s_ago"] for h in seen) < 1.0  # renewed at >= 4 Hz, never near the 1.5 s lapse
    assert busy and info["heartbeats"] >= 4 * (elapsed - 1.0), (info["heartbeats"], elapsed)


def test_fault_reason_is_in_the_json_and_the_exit_code(console, tmp_path, capsys):
    base, rig = console
    from vertip.server.commands import run as run_cmd

    def stop_camera_once_running(info):
        if info["state"] == "running" and rig.faults.camera_stopped_at is None:
            rig.faults.stop_camera()

    orig = run_cmd._drive

    def drive(http, args):  # the camera dies mid-run
        from vertip.server.client import scripted_run as sr

        return sr(http, args.name, duration_s=args.duration, trials=args.trials, progress=stop_camera_once_running)

    run_cmd._drive = drive
    try:
        from vertip.server.cli import main

        rc = main(["run", "oval", "--duration", "3", "--url", base, "--token", TOKEN, "--json"])
    finally:
        run_cmd._drive = orig
        rig.faults.clear()
    out = json.loads(capsys.readouterr().out)
    assert rc == EXIT_FAULT
    assert out["state"] == "fault"
    assert out["fault"]["kind"] == "camera" and "camera" in out["reason"]
    with client(base) as http:  # leave the console usable
        got = http.post("/api/control/acquire", json={"client_id": "t", "name": "t"}).json()
        http.post("/api/reset", headers={"X-Lease": got["lease"]})
        http.post("/api/control/release", headers={"X-Lease": got["lease"]})
        http.post("/api/control/release", json={"client_id": "t"})


def test_in_process_run_completes_under_a_cpu_hog(tmp_path):
    """A small version of the manual check (4 trials of `heart` under two busy processes, 4 of 4
    tries): the in-process simulator's camera renders on the loop's tick, so a loaded machine
    slows the run down but cannot starve the camera into a FAULT."""
    import subprocess
    import sys

    from vertip.server.cli import main

    csv = tmp_path / "square.csv"
    csv.write_text("x_mm,y_mm\n-15,-15\n15,-15\n15,15\n-15,15\n-15,-15\n")
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        rc = main(["run", "--csv", str(csv), "--duration", "2", "--trials", "2", "--recordings", str(tmp_path / "rec")])
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert rc == 0
