"""Continuous suction (issue 14) on the real simulator: runs chained by the server until clear or
the bound, each re-plan a recorded event; an abort, a pause or a lapsed heartbeat ends it for good,
also while a re-plan is being computed (a gated planner holds it there)."""

import asyncio
import concurrent.futures
import threading

import numpy as np
from fakes import read_closed_recording, running_sim_app, wait_state

from vertip.server.auth import ANON

HALF = 0.5  # stop_when_cleared: each run ends with about half its blood left, so a re-plan is due


class GatedPlanner(concurrent.futures.Executor):
    """The planning executor with a gate: a plan waits in its worker until ``release`` is set."""

    def __init__(self, inner):
        self.inner = inner
        self.entered, self.release, self.done = threading.Event(), threading.Event(), threading.Event()

    def submit(self, fn, /, *args, **kwargs):
        def gated():
            self.entered.set()
            self.release.wait(60)
            try:
                return fn(*args, **kwargs)
            finally:
                self.done.set()

        return self.inner.submit(gated)


async def until(pred, timeout_s, what):
    """Poll ``pred`` (sync or async) every 50 ms until true; fail naming ``what`` at the deadline."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while asyncio.get_running_loop().time() < deadline:
        v = pred()
        if asyncio.iscoroutine(v):
            v = await v
        if v:
            return v
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def runs_of(c):
    return [i["run_id"] for i in c.app.state.ctx.loop.run_infos.values()]


async def ticks_pass(c, n):
    """Wait until the control loop has ticked ``n`` more times (the server's clock, not ours)."""
    loop = c.app.state.ctx.loop
    t0 = loop.snapshot["tick"]
    await until(lambda: loop.snapshot["tick"] >= t0 + n, 30, f"{n} ticks")


async def beating(c, stop: asyncio.Event):
    """The lease holder's heartbeat (the anonymous script lease) until ``stop`` is set."""
    while not stop.is_set():
        await c.post("/api/control/heartbeat", json={"client_id": ANON})
        await asyncio.sleep(0.2)


async def start_suction(c, scene="pool", **start):
    """Ready, refill the field with ``scene``, capture, plan at the pool's centre and start suction."""
    st = (await c.get("/api/status")).json()["state"]
    if st == "DISABLED":
        assert (await c.post("/api/enable")).status_code == 200
    if st != "READY":
        assert (await c.post("/api/home")).status_code == 200
    await wait_state(c, "READY", timeout_s=30)
    assert (await c.post("/api/suction/field/reset", json={"scene": scene})).status_code == 200
    r = await c.post("/api/suction/capture")
    assert r.status_code == 201 and r.json()["calibrated"] is True
    iid = r.json()["image_id"]
    ((u, v),) = c.app.state.ctx.suction.images[iid]["calibration"].to_image(np.array([[22.0, 12.0]]))
    r = await c.post("/api/suction/plan", json={"image_id": iid, "seed_px": [float(u), float(v)]})
    assert r.status_code == 200, r.text
    r = await c.post("/api/suction/start", json={"plan_id": r.json()["plan_id"], "speed_mm_s": 30, **start})
    assert r.status_code == 201, r.text
    return r.json()["run_id"]


def session(c):
    return c.app.state.ctx.continuous


def test_continuous_chains_runs_until_clear_or_the_bound_each_replan_recorded(tmp_path):
    async def main():
        async with running_sim_app(tmp_path, camera_stale_s=3.0) as c:
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF, max_replans=2)
            # no client request from here on but reads: the server chains the runs itself
            await until(lambda: not session(c).status()["active"], 240, "the continuous session to end")
            s = session(c).status()
            assert s["runs"][0] == first and len(s["runs"]) >= 2 and s["replans"] == len(s["runs"]) - 1, s
            assert "clear" in s["ended"] or "bound of 2" in s["ended"], s
            st = (await c.get("/api/status")).json()
            assert st["suction_continuous"]["active"] is False and st["suction_continuous"]["replans"] == s["replans"]
            assert (await c.get("/api/endoscope/status")).json()["continuous"]["runs"] == s["runs"]
            await wait_state(c, "READY", timeout_s=10)
            await ticks_pass(c, 40)  # 2 s of the loop's ticks: nothing more starts
            assert runs_of(c) == s["runs"]
            loop = c.app.state.ctx.loop
            for k, rid in enumerate(s["runs"]):
                info = loop.run_info(rid)
                assert info["state"] == "done" and info["origin"] == "api", info
                rec = read_closed_recording(tmp_path / info["recording_id"], timeout_s=5)
                replans = [e for e in rec.events if e["kind"] == "replan"]
                if k == 0:
                    assert replans == []
                else:  # the re-plan that started this run is in its own recording (and its header)
                    assert len(replans) == 1 and f"after run {s['runs'][k - 1]}" in replans[0]["message"], replans
                    assert rec.header["run"]["replan"]["after_run"] == s["runs"][k - 1]
                    assert rec.header["run"]["stop_when_cleared"] == HALF  # the first start's settings
            assert any(e["kind"] == "continuous" for e in st["events"])

    asyncio.run(main())


def test_an_abort_ends_continuous_suction_during_a_replan_and_during_a_run(tmp_path):
    async def main():
        async with running_sim_app(tmp_path, camera_stale_s=3.0) as c:
            ctx = c.app.state.ctx
            # 1. abort while the re-plan is being computed: the plan finishes, nothing starts
            gate = GatedPlanner(ctx.executor)
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF)
            ctx.planner = gate  # after the first plan: only the session's re-plan waits at the gate
            await until(gate.entered.is_set, 120, "the re-plan to be computing")
            assert session(c).status()["phase"] == "planning" and runs_of(c) == [first]
            r = await c.post("/api/abort", json={"reason": "test: abort mid re-plan"})
            assert r.status_code == 200 and r.json()["suction_continuous"]["active"] is False
            gate.release.set()
            await until(gate.done.is_set, 60, "the gated plan to finish")
            await until(session(c).task.done, 30, "the session's task to finish")
            await ticks_pass(c, 60)  # 3 s of the loop's ticks after the plan came back
            assert runs_of(c) == [first], runs_of(c)
            assert (await c.get("/api/status")).json()["state"] == "READY"
            assert "abort" in session(c).status()["ended"]
            # 2. abort during a chained run: it is aborted and nothing follows it
            ctx.planner = ctx.executor
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF)
            await until(lambda: len(session(c).status()["runs"]) >= 2, 120, "a chained run")
            second = session(c).status()["runs"][1]
            await until(lambda: ctx.loop.run_info(second)["state"] == "running", 30, "the chained run to run")
            assert (await c.post("/api/abort")).status_code == 200
            await until(session(c).task.done, 30, "the session's task to finish")
            await ticks_pass(c, 60)
            assert runs_of(c)[-2:] == [first, second] and ctx.loop.run_info(second)["state"] == "aborted"
            assert session(c).status()["active"] is False

    asyncio.run(main())


def test_without_continuous_a_run_with_blood_left_only_proposes(tmp_path):
    async def main():
        async with running_sim_app(tmp_path, camera_stale_s=3.0) as c:
            rid = await start_suction(c, stop_when_cleared=HALF)
            loop = c.app.state.ctx.loop
            await until(lambda: loop.run_info(rid)["state"] == "done", 120, "the run to finish")

            async def proposed():  # as a viewer of the live view (the hub measures while someone watches)
                assert (await c.get("/api/endoscope/frame.jpg")).status_code == 200
                return (await c.get("/api/endoscope/status")).json()["replan"]

            p = await until(proposed, 30, "a re-plan proposal")  # the field still has blood: proposed only
            assert p["run_id"] == rid
            await ticks_pass(c, 80)  # 4 s: a continuous session would have re-planned and started by now
            assert runs_of(c) == [rid] and (await c.get("/api/status")).json()["suction_continuous"] is None
            # strict: a JSON boolean only; continuous needs the live measurement (a captured endoscope frame)
            r = await c.post("/api/suction/start", json={"plan_id": "s1", "continuous": 1})
            assert r.status_code == 422 and "continuous" in r.text
            cap = (await c.post("/api/suction/capture")).json()["image_id"]
            png = (await c.get(f"/api/suction/image/{cap}")).content  # the same field, uploaded: no live measurement
            r = await c.post("/api/suction/image", files={"file": ("x.png", png, "image/png")})
            ((u, v),) = c.app.state.ctx.pool.hom.to_image(np.array([[22.0, 12.0]]))
            r = await c.post(
                "/api/suction/plan", json={"image_id": r.json()["image_id"], "seed_px": [float(u), float(v)]}
            )
            assert r.status_code == 200, r.text
            r = await c.post("/api/suction/start", json={"plan_id": r.json()["plan_id"], "continuous": True})
            assert r.status_code == 422 and "continuous" in r.text and runs_of(c) == [rid]

    asyncio.run(main())


def test_a_lapsed_heartbeat_ends_continuous_suction_and_nothing_restarts(tmp_path):
    async def main():
        async with running_sim_app(tmp_path, heartbeat=False, camera_stale_s=3.0) as c:
            ctx = c.app.state.ctx
            bound_s = ctx.config.deadman_s
            # 1. the heartbeat stops while the re-plan is computing: the plan comes back, no run starts
            stop = asyncio.Event()
            beat = asyncio.ensure_future(beating(c, stop))
            gate = GatedPlanner(ctx.executor)
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF)
            ctx.planner = gate
            await until(gate.entered.is_set, 120, "the re-plan to be computing")
            stop.set()
            await beat
            await until(lambda: ctx.lease.silent_s(ANON) > bound_s + 0.3, 10, "the heartbeat to lapse")
            gate.release.set()
            await until(session(c).task.done, 60, "the session's task to finish")
            await ticks_pass(c, 60)
            assert runs_of(c) == [first], runs_of(c)
            assert "heartbeat" in session(c).status()["ended"] or "lease" in session(c).status()["ended"]
            # 2. the heartbeat stops during a run: the dead-man pauses it, and continuous mode ends with it
            ctx.planner = ctx.executor
            stop = asyncio.Event()
            beat = asyncio.ensure_future(beating(c, stop))
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF)
            await until(lambda: ctx.loop.run_info(first)["state"] == "running", 30, "the run to run")
            stop.set()
            await beat
            await wait_state(c, "PAUSED", timeout_s=10)
            await until(session(c).task.done, 30, "the session's task to finish")
            await ticks_pass(c, 60)
            assert runs_of(c)[-1] == first and ctx.loop.run_info(first)["state"] == "paused"
            assert session(c).status()["active"] is False and "paused" in session(c).status()["ended"]
            assert (await c.get("/api/status")).json()["state"] == "PAUSED"

    asyncio.run(main())


def test_continuous_through_the_control_process_records_the_replan_there(tmp_path):
    """`vertip serve`'s layout: the loop and its recorder in the control process, the session in this one."""

    async def main():
        async with running_sim_app(tmp_path, control_process=True, camera_stale_s=3.0) as c:
            first = await start_suction(c, continuous=True, stop_when_cleared=HALF, max_replans=1)
            await until(lambda: not session(c).status()["active"], 240, "the continuous session to end")
            s = session(c).status()
            assert s["runs"][0] == first and len(s["runs"]) == 2 and s["replans"] == 1, s
            assert "clear" in s["ended"] or "bound of 1" in s["ended"], s
            await until(lambda: c.app.state.ctx.loop.run_info(s["runs"][1])["state"] == "done", 60, "run 2 to end")
            rec_id = c.app.state.ctx.loop.run_info(s["runs"][1])["recording_id"]
            rec = read_closed_recording(tmp_path / rec_id, timeout_s=10)
            assert [e["kind"] for e in rec.events].count("replan") == 1 and rec.header["run"]["replan"]["n"] == 1

    asyncio.run(main())
