"""Fault injection from the simulator during runs: each ends in FAULT with the recording intact."""
import asyncio

import httpx

from fakes import TOKEN, wait_state
from vertip.server.app import create_app
from vertip.server.config import ServerConfig
from vertip.server.recording import read_recording


async def _to_ready(c):
    s = (await c.get("/api/status")).json()
    if s["state"] == "DISABLED":
        assert (await c.post("/api/enable")).status_code == 200
        s = (await c.get("/api/status")).json()
    if s["state"] == "ENABLED":
        r = await c.post("/api/home")
        assert r.status_code == 200, r.text
    await wait_state(c, "READY", timeout_s=20)


def test_sim_faults_end_in_fault_and_recordings_keep_every_tick(tmp_path):
    async def main():
        app = create_app(ServerConfig(rate_hz=20, viser=False, recordings_dir=tmp_path, token=TOKEN,
                                      approach_speed_mm_s=60, planner_process=False))
        rig = app.state.ctx.loop.rig
        f = rig.faults
        injections = [
            ("servo lost", lambda: f.lose_servo(2), {"device"}),
            ("serial timeout", lambda: f.serial_timeout(1), {"device"}),
            ("camera stopped", f.stop_camera, {"camera"}),
            ("marker occluded", lambda: f.occlude("seg2_tip", 5.0), {"tracking"}),
        ]
        async with app.router.lifespan_context(app):
            async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t",
                                         headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
                for name, inject, kinds in injections:
                    await _to_ready(c)
                    r = await c.post("/api/runs", json={"name": "oval", "duration_s": 20})
                    assert r.status_code == 201, (name, r.text)
                    rec_id = r.json()["recording_id"]
                    await asyncio.sleep(0.5)
                    inject()
                    s = await wait_state(c, "FAULT", timeout_s=5)
                    assert s["fault"]["kind"] in kinds, (name, s["fault"])
                    assert s["pump_on"] is False
                    rec = read_recording(tmp_path / rec_id)
                    assert rec.complete and rec.end["status"] == "fault" and not rec.truncated, name
                    ticks = [t["tick"] for t in rec.ticks]
                    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), name
                    assert any(e["kind"].startswith("fault.") for e in rec.events), name
                    f.clear()
                    await asyncio.sleep(0.3)
                    r = await c.post("/api/reset")
                    assert r.status_code == 200, (name, r.text)
    asyncio.run(main())
