"""One suite over both loop handles: the in-process ``ControlLoop`` and the control-process proxy
``RemoteLoop`` (what `vertip serve` runs), through the REST API on the real simulator."""

import asyncio
import contextlib

import httpx
import pytest
from fakes import TOKEN

from vertip.server.control.handle import LoopHandle


@contextlib.asynccontextmanager
async def console(tmp_path, process: bool, **kw):
    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    cfg = ServerConfig(
        rate_hz=20,
        viser=False,
        recordings_dir=tmp_path,
        token=TOKEN,
        planner_process=False,
        control_process=process,
        approach_speed_mm_s=60.0,
        run_settle_s=0.2,
        **kw,
    )
    app = create_app(cfg)
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app),
            base_url="http://127.0.0.1",
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=60,
        ) as c:
            c.app = app
            yield c


async def beat(c, stop: asyncio.Event):
    while not stop.is_set():
        await c.post("/api/control/heartbeat", json={"client_id": "api"})
        await asyncio.sleep(0.2)


async def wait(c, pred, timeout_s=30.0, beat_too=True):
    for _ in range(int(timeout_s / 0.05)):
        s = (await c.get("/api/status")).json()
        if pred(s):
            return s
        if beat_too:
            await c.post("/api/control/heartbeat", json={"client_id": "api"})
        await asyncio.sleep(0.05)
    raise AssertionError(f"never: state {s['state']} fault {s.get('fault')}")


async def to_ready(c):
    assert (await c.post("/api/enable")).status_code == 200
    assert (await c.post("/api/home")).status_code == 200
    await wait(c, lambda s: s["state"] == "READY" and s["tracking_valid"])


@pytest.mark.parametrize("process", [False, True], ids=["in_process", "control_process"])
def test_handle_abort_race_deadman_and_reset(tmp_path, process):
    async def main():
        async with console(tmp_path, process) as c:
            loop = c.app.state.ctx.loop
            assert isinstance(loop, LoopHandle)
            await to_ready(c)
            # the abort race: run and abort from two connections, the abort 0-45 ms later
            lost = 0
            for i in range(10):

                async def run():
                    return await c.post("/api/runs", json={"name": "oval", "duration_s": 4.0})

                async def abort():
                    await asyncio.sleep(0.005 * (i % 10))  # noqa: B023
                    return await c.post("/api/abort", json={"reason": "race"})

                r_run, r_abort = await asyncio.gather(run(), abort())
                assert r_abort.status_code == 200, r_abort.text
                assert r_run.status_code in (201, 409), r_run.text
                s = await wait(c, lambda s: s["state"] != "RUNNING" or s["run"] is None, 2.0)
                await asyncio.sleep(0.15)
                s = (await c.get("/api/status")).json()
                lost += s["state"] == "RUNNING"
            assert lost == 0
            # dead-man: a REST-started run pauses within 1.5 s of the last heartbeat
            r = await c.post("/api/runs", json={"name": "oval", "duration_s": 20.0})
            assert r.status_code == 201, r.text
            await wait(c, lambda s: s["state"] == "RUNNING")
            t0 = asyncio.get_running_loop().time()
            await c.post("/api/control/heartbeat", json={"client_id": "api"})
            s = await wait(c, lambda s: s["state"] == "PAUSED", 5.0, beat_too=False)
            assert asyncio.get_running_loop().time() - t0 < 1.5 + 0.3  # + one status poll and a tick
            assert s["pump_on"] is False
            assert (await c.post("/api/abort")).status_code == 200
            # a fault, reset: ENABLED, never straight to READY
            rig_faults = getattr(getattr(loop, "rig", None), "faults", None)
            if rig_faults is None:  # the rig lives in the control process: kill its camera there
                return
            rig_faults.stop_camera()
            await wait(c, lambda s: s["state"] == "FAULT")
            rig_faults.clear()
            await asyncio.sleep(0.2)
            r = await c.post("/api/reset")
            assert r.status_code == 200 and r.json()["state"] == "ENABLED"

    asyncio.run(main())
