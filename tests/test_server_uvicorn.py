"""A real uvicorn: WebSocket telemetry, abort over the socket, and kill -9 during a run."""

import asyncio
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time

import httpx
import uvicorn
from fakes import TOKEN, make_fake
from websockets.asyncio.client import connect

from vertip.server.app import create_app
from vertip.server.config import ServerConfig
from vertip.server.recording import read_recording


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def test_websocket_telemetry_auth_and_abort(tmp_path):
    async def main():
        rig, pipe, world = make_fake()
        app = create_app(
            ServerConfig(rate_hz=50, viser=False, recordings_dir=tmp_path, token=TOKEN, approach_speed_mm_s=200),
            rig=rig,
            pipeline=pipe,
        )
        port = _free_port()
        server = uvicorn.Server(
            uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio")
        )
        task = asyncio.create_task(server.serve())
        while not server.started:
            await asyncio.sleep(0.02)
        base = f"http://127.0.0.1:{port}"
        try:
            try:
                async with connect(f"ws://127.0.0.1:{port}/api/telemetry?token=wrong") as ws:
                    await ws.recv()
                raise AssertionError("a WebSocket without the token must be closed")
            except Exception as exc:
                assert "4401" in str(exc) or "403" in str(exc), exc
            async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}) as c:
                async with connect(f"ws://127.0.0.1:{port}/api/telemetry?token={TOKEN}") as ws:
                    hello = json.loads(await ws.recv())
                    assert hello["type"] == "hello" and hello["rate_hz"] == 50
                    ticks = [json.loads(await ws.recv()) for _ in range(10)]
                    nums = [t["tick"] for t in ticks]
                    assert all(t["type"] == "tick" for t in ticks) and nums == sorted(nums)
                    for key in (
                        "t_s",
                        "state",
                        "desired_tip_mm",
                        "tip_mm",
                        "error_mm",
                        "theta_deg",
                        "psi_rad",
                        "cables_mm",
                        "h_mm",
                        "pump_on",
                        "events",
                        "loop",
                    ):
                        assert key in ticks[-1], key
                    await c.post("/api/enable")
                    await c.post("/api/home")
                    for _ in range(200):
                        if (await c.get("/api/status")).json()["state"] == "READY":
                            break
                        await asyncio.sleep(0.02)
                    await c.post("/api/runs", json={"name": "oval", "duration_s": 3})
                    seen_running = False
                    for _ in range(200):
                        t = json.loads(await ws.recv())
                        if t["state"] == "RUNNING":
                            seen_running = True
                            await ws.send(json.dumps({"type": "abort"}))
                            break
                    assert seen_running
                    states = [json.loads(await ws.recv())["state"] for _ in range(12)]
                    assert "READY" in states  # (the socket may be a few ticks behind under load)
                    assert list(app.state.ctx.loop.abort_ticks) in ([0], [1])  # applied by the next tick at the latest
                    await ws.send(json.dumps({"type": "bogus"}))
                    got = [json.loads(await ws.recv()) for _ in range(4)]
                    assert any(m["type"] == "error" for m in got)
        finally:
            server.should_exit = True
            await task

    asyncio.run(main())


def test_kill_9_during_run_leaves_readable_recording(tmp_path):
    """Both processes (API and control) killed at once, as in a power cut of the PC."""
    rec_dir = tmp_path / "rec"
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
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=", line)
        assert m, line
        base = m.group(1)
        with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=10) as c:
            assert c.post("/api/enable").status_code == 200
            assert c.post("/api/home").status_code == 200
            for _ in range(300):
                if c.get("/api/status").json()["state"] == "READY":
                    break
                time.sleep(0.05)
            r = c.post("/api/runs", json={"name": "oval", "duration_s": 20})
            assert r.status_code == 201, r.text
            rec_id = r.json()["recording_id"]
            time.sleep(1.5)
        os.killpg(proc.pid, signal.SIGKILL)  # the whole group: the control process too
        proc.wait(5)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    rec = read_recording(rec_dir / rec_id)
    assert rec.header["run"]["name"] == "oval"
    assert len(rec.ticks) > 20 and not rec.complete
    nums = [t["tick"] for t in rec.ticks]
    assert nums == list(range(nums[0], nums[0] + len(nums)))
    import pandas as pd

    df = pd.read_json(rec_dir / rec_id, lines=True) if not rec.truncated else None
    if df is not None:
        assert {"t_s", "tip_x_mm", "des_x_mm", "state"} <= set(df.columns)
