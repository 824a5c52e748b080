"""The control loop in its own process (the default of `vertip serve`): the API works through
the proxy, a dead control process is a FAULT the operator sees, and a dead API process makes
the control process stop into its safe state and close the recording."""

import os
import re
import signal
import subprocess
import sys
import time

import httpx
import pytest
from fakes import TOKEN

from vertip.server.auth import Lease
from vertip.server.config import ServerConfig
from vertip.server.control_process import LeaseMirror, RemoteLoop, pack_exception, unpack_exception
from vertip.server.errors import StateConflict
from vertip.server.recording import read_recording


def _serve(rec_dir, *extra):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vertip.server.cli",
            "serve",
            "--port",
            "0",
            "--no-viser",
            "--rate-hz",
            "50",
            "--recordings",
            str(rec_dir),
            "--token",
            TOKEN,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    line = proc.stdout.readline()
    m = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=", line)
    if not m:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError(f"console did not start: {line!r}")
    return proc, m.group(1)


def _wait(c, pred, timeout_s=20.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        st = c.get("/api/status").json()
        if pred(st):
            return st
        time.sleep(0.05)
    raise AssertionError(f"condition not met; last status state={st['state']} fault={st.get('fault')}")


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie child of a dead parent is reaped by init; treat "Z" as gone
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except OSError:
        return False


def _heartbeat(base, stop):
    """Like the project's own clients: renew the lease while connected (the dead-man watches it)."""
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=5) as hb:
        while not stop.wait(0.2):
            try:
                hb.post("/api/control/heartbeat", json={"client_id": "api"})
            except httpx.HTTPError:
                pass


@pytest.fixture
def console(tmp_path):
    import threading

    proc, base = _serve(tmp_path)
    c = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10)
    stop = threading.Event()
    beat = threading.Thread(target=_heartbeat, args=(base, stop), daemon=True)
    beat.start()
    try:
        yield proc, c, tmp_path
    finally:
        stop.set()
        beat.join(2)
        c.close()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)


def _ready(c):
    assert c.post("/api/enable").status_code == 200
    assert c.post("/api/home").status_code == 200
    return _wait(c, lambda s: s["state"] == "READY")


def test_api_through_the_control_process(console):
    proc, c, _ = console
    st = c.get("/api/status").json()
    pid = st["loop"]["control_pid"]
    assert pid and pid != proc.pid and _alive(pid)
    assert c.post("/api/resume").status_code == 409  # state rules answered from the mirrored state
    st = _ready(c)
    assert st["loop"]["ticks"] > 0 and st["loop"]["missed_ticks"] is not None
    # a relative jog starts at the reported reference tip and reaches the target
    ref = st["reference_tip_mm"]
    r = c.post("/api/jog", json={"delta_mm": [2.0, 0.0, 0.0], "speed_mm_s": 10})
    assert r.status_code == 200, r.text
    assert abs(r.json()["target_mm"][0] - (ref[0] + 2.0)) < 1.0
    _wait(c, lambda s: not s["jogging"])
    # a short run completes and reports its RMSE table; a second one is aborted by the next tick
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 1.0})
    assert r.status_code == 201, r.text
    rid = r.json()["run_id"]
    assert c.get(f"/api/runs/{rid}").json()["run_id"] == rid  # known right after the POST
    t0 = time.monotonic()
    while c.get(f"/api/runs/{rid}").json()["state"] != "done":
        assert time.monotonic() - t0 < 30
        time.sleep(0.1)
    info = c.get(f"/api/runs/{rid}").json()
    assert info["result"]["n_trials"] == 1 and info["result"]["n_samples"] >= 40
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 20.0})
    assert r.status_code == 201
    rid2, rec_id = r.json()["run_id"], r.json()["recording_id"]
    time.sleep(0.5)
    r = c.post("/api/abort", json={"reason": "test"})
    assert r.status_code == 200 and r.json()["state"] == "READY" and not r.json()["pump_on"]
    assert c.get(f"/api/runs/{rid2}").json()["state"] == "aborted"  # consistent right after the POST
    st = _wait(c, lambda s: s["loop"]["abort_ticks_max"] is not None, 2.0)  # loop stats refresh at 5 Hz
    assert st["loop"]["abort_ticks_max"] <= 1
    r = c.post("/api/suction/capture")
    assert r.status_code == 201 and r.json()["calibrated"] is True
    assert c.get(f"/api/recordings/{rec_id}/report").status_code == 200


def test_dead_control_process_is_a_fault_and_nothing_moves(console):
    proc, c, _ = console
    _ready(c)
    pid = c.get("/api/status").json()["loop"]["control_pid"]
    os.kill(pid, signal.SIGKILL)
    st = _wait(c, lambda s: s["state"] == "FAULT", 10)
    assert st["fault"]["kind"] == "control_process" and "died" in st["fault"]["detail"]
    assert any(e["kind"] == "fault.control_process" for e in st["events"])
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 5.0})
    assert r.status_code == 409 and "FAULT" in r.text
    assert c.post("/api/enable").status_code == 409  # nothing but reset leaves FAULT
    assert c.get("/api/health").json()["state"] == "FAULT"


def test_dead_api_process_stops_the_loop_and_closes_the_recording(console):
    proc, c, rec_dir = console
    _ready(c)
    pid = c.get("/api/status").json()["loop"]["control_pid"]
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 20.0})
    assert r.status_code == 201
    rec_id = r.json()["recording_id"]
    time.sleep(1.0)
    os.kill(proc.pid, signal.SIGKILL)  # the API process only
    proc.wait(5)
    t0 = time.monotonic()
    while _alive(pid):
        assert time.monotonic() - t0 < 10, "control process outlived its API process"
        time.sleep(0.05)
    rec = read_recording(rec_dir / rec_id)
    assert rec.complete and rec.end["status"] == "aborted" and "shutdown" in rec.end["reason"]
    assert len(rec.ticks) > 20 and not rec.truncated
    assert rec.ticks[-1]["pump_on"] is False


def test_lease_mirror_ages_reports():
    t = [100.0]
    m = LeaseMirror(clock=lambda: t[0])
    assert m.silent_s("op") == float("inf")  # nobody holds control yet
    m.update("op", 0.2)
    t[0] += 0.5  # no report for 0.5 s (API stalled): the operator counts as silent that much longer
    assert m.silent_s("op") == pytest.approx(0.7)
    assert m.silent_s("other") == float("inf")
    m.update(None, float("inf"))
    assert m.silent_s("op") == float("inf")


def test_errors_cross_the_pipe_with_their_fields():
    e = unpack_exception(pack_exception(StateConflict("busy", state="RUNNING", needed=("READY",))))
    assert isinstance(e, StateConflict) and e.state == "RUNNING" and tuple(e.needed) == ("READY",)
    e = unpack_exception(pack_exception(ValueError("bad")))
    assert isinstance(e, ValueError) and str(e) == "bad"

    class Odd(Exception):
        def __init__(self, a, *, b):
            super().__init__(a)

    e = unpack_exception(pack_exception(Odd("x", b=1)))
    assert "Odd" in str(e) and "x" in str(e)


def test_remote_loop_fault_on_death_fails_pending_requests():
    rl = RemoteLoop(ServerConfig(token=TOKEN, viser=False), Lease(3.0))
    rl.snapshot = {"state": "RUNNING", "tick": 7, "t_s": 1.0, "pump_on": True, "run": {"run_id": "r1"}}
    fut = __import__("concurrent.futures").futures.Future()
    rl._pending[1] = fut
    rl._die("the control process died (exit code -9)")
    assert rl.state.value == "FAULT" and rl.snapshot["pump_on"] is False and rl.snapshot["run"] is None
    with pytest.raises(Exception, match="press Reset to restart it"):
        fut.result(0)
    with pytest.raises(Exception, match="not running"):
        rl.submit("abort").result(0)


def test_silent_browser_pauses_its_run_across_the_process_boundary(console):
    """The lease lives in the API process, the pause decision in the control process."""
    proc, c, _ = console
    got = c.post("/api/control/acquire", json={"client_id": "browser"})
    assert got.status_code == 200, got.text
    browser = {"X-Lease": got.json()["lease"]}
    assert c.post("/api/enable", headers=browser).status_code == 200
    assert c.post("/api/home", headers=browser).status_code == 200
    _wait(c, lambda s: s["state"] == "READY")
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 20.0, "origin": "browser"}, headers=browser)
    assert r.status_code == 201, r.text
    t0 = time.monotonic()
    for _ in range(5):  # heartbeats keep it running
        time.sleep(0.3)
        c.post("/api/control/heartbeat", headers=browser)
    assert c.get("/api/status").json()["state"] == "RUNNING"
    t1 = time.monotonic()  # now silent: paused after ~1 s (deadman_s), long before the lease lapses
    st = _wait(c, lambda s: s["state"] == "PAUSED", 5.0)
    assert 0.8 < time.monotonic() - t1 < 2.5 and time.monotonic() - t0 > 1.5
    assert not st["pump_on"] and any("silent" in e["message"] for e in st["events"])


def test_a_control_process_that_stops_ticking_is_killed_and_shown(console):
    proc, c, _ = console
    _ready(c)
    pid = c.get("/api/status").json()["loop"]["control_pid"]
    os.kill(pid, signal.SIGSTOP)  # alive but silent (a hang)
    try:
        st = _wait(c, lambda s: s["state"] == "FAULT", 10)
        assert "stopped ticking" in st["fault"]["detail"]
        t0 = time.monotonic()
        while _alive(pid):
            assert time.monotonic() - t0 < 5, "a hung control process must be killed"
            time.sleep(0.05)
    finally:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    assert c.post("/api/enable").status_code in (409, 503)


def test_a_killed_control_process_recovers_with_reset_and_home(console):
    """Same API process, same token: Reset starts a fresh control process (ENABLED), Home -> READY;
    the killed run's recording ends with a line saying what happened."""
    proc, c, rec_dir = console
    _ready(c)
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 20.0})
    assert r.status_code == 201, r.text
    rec_id = r.json()["recording_id"]
    time.sleep(0.5)
    pid = c.get("/api/status").json()["loop"]["control_pid"]
    os.kill(pid, signal.SIGKILL)
    st = _wait(c, lambda s: s["state"] == "FAULT", 10)
    assert st["fault"]["kind"] == "control_process"
    rec = read_recording(rec_dir / rec_id)
    assert rec.complete and rec.end["status"] == "fault" and "control process" in rec.end["reason"]
    r = c.post("/api/reset", timeout=90)  # spawns a fresh control process (imports, rig)
    assert r.status_code == 200, r.text
    assert r.json()["state"] == "ENABLED"
    new_pid = c.get("/api/status").json()["loop"]["control_pid"]
    assert new_pid != pid and _alive(new_pid)
    assert c.post("/api/runs", json={"name": "oval", "duration_s": 2.0}).status_code == 409  # re-home first
    r = c.post("/api/home")
    assert r.status_code == 200, (r.text, c.get("/api/status").json().get("fault"))
    _wait(c, lambda s: s["state"] == "READY")
    r = c.post("/api/runs", json={"name": "oval", "duration_s": 2.0})
    assert r.status_code == 201, r.text
    _wait(c, lambda s: s["state"] == "READY" and s["run"] is None, 30)


def test_a_starved_api_process_does_not_kill_a_ticking_control_process():
    """The watchdog judges the child by its own tick stamp: when this (API) process is the one
    that stalls, the ticks queue unread in the pipe, and the child must not be killed for it."""
    import asyncio
    import threading

    async def scenario():
        rl = RemoteLoop(ServerConfig(token=TOKEN, viser=False, rate_hz=20.0), Lease(3.0))
        await rl.start()
        try:
            assert rl.stall_limit_s() == 1.0
            stalled = threading.Event()

            def stall_once(_tick):  # runs on the receive thread: nothing is read for 2.5 s
                if not stalled.is_set():
                    stalled.set()
                    time.sleep(2.5)

            rl.tick_listeners.append(stall_once)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 4.0:
                await asyncio.sleep(0.1)
            assert stalled.is_set()
            assert rl._dead is None, rl._dead
            assert rl._proc.is_alive() and rl.state.value != "FAULT"
        finally:
            await rl.stop()

    asyncio.run(scenario())
