"""Fault injection from the simulator during runs: each ends in FAULT with the recording intact."""

import asyncio

from fakes import read_closed_recording, running_sim_app, wait_state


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
        async with running_sim_app(tmp_path, approach_speed_mm_s=60) as c:
            f = c.app.state.ctx.loop.rig.faults
            injections = [
                ("servo lost", lambda: f.lose_servo(2), {"device"}),
                ("serial timeout", lambda: f.serial_timeout(1), {"device"}),
                ("camera stopped", f.stop_camera, {"camera"}),
                ("marker occluded", lambda: f.occlude("seg2_tip", 10.0), {"tracking"}),  # > loss + back-off bound
            ]
            for name, inject, kinds in injections:
                await _to_ready(c)
                r = await c.post("/api/runs", json={"name": "oval", "duration_s": 20})
                assert r.status_code == 201, (name, r.text)
                rec_id = r.json()["recording_id"]
                await asyncio.sleep(0.5)
                inject()
                # a lost marker first backs off for up to 2.5 s (server/control/recovery.py), then faults
                s = await wait_state(c, "FAULT", timeout_s=8)
                assert s["fault"]["kind"] in kinds, (name, s["fault"])
                assert s["pump_on"] is False
                rec = read_closed_recording(tmp_path / rec_id)
                assert rec.complete and rec.end["status"] == "fault" and not rec.truncated, name
                ticks = [t["tick"] for t in rec.ticks]
                assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), name
                assert any(e["kind"].startswith("fault.") for e in rec.events), name
                f.clear()
                await asyncio.sleep(0.3)
                r = await c.post("/api/reset")
                assert r.status_code == 200, (name, r.text)

    asyncio.run(main())


def test_relative_jog_moves_the_measured_tip_by_the_step_on_the_biased_plant(tmp_path):
    """On the `paper` plant the model is off by mm: a +x step must still move the real tip +x."""

    async def main():
        async with running_sim_app(tmp_path) as c:
            app = c.app
            await _to_ready(c)

            async def settle():
                for _ in range(200):
                    s = (await c.get("/api/status")).json()
                    if not s["jogging"] and s["tracking_valid"]:
                        return s
                    await asyncio.sleep(0.05)
                raise AssertionError(f"jog never settled: {s}")

            x0 = (await settle())["tip_mm"][0]
            truth0 = app.state.ctx.loop.rig.ground_truth()["tip_mm"][0]
            for _ in range(2):
                r = await c.post("/api/jog", json={"delta_mm": [5, 0, 0], "speed_mm_s": 20})
                assert r.status_code == 200, r.text
                await settle()
            await asyncio.sleep(0.5)
            x1 = (await settle())["tip_mm"][0]
            truth1 = app.state.ctx.loop.rig.ground_truth()["tip_mm"][0]
            assert abs((x1 - x0) - 10.0) < 2.0, (x0, x1)
            assert abs((truth1 - truth0) - 10.0) < 2.0, (truth0, truth1)

    asyncio.run(main())
