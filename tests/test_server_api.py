"""Console API on a lifespan-run app with the in-process stand-in rig: states, runs, abort, jog, faults."""

import asyncio
import json

import httpx
import numpy as np
from fakes import TOKEN, read_closed_recording, ready, running_app, wait_run, wait_state


def run(coro):
    return asyncio.run(coro)


def test_full_sequence_run_pause_resume_and_table(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            assert (await c.get("/api/status")).json()["state"] == "DISABLED"
            s = await ready(c)
            assert s["homed"] is True
            r = await c.post("/api/runs", json={"name": "oval", "duration_s": 1.0, "trials": 2})
            assert r.status_code == 201, r.text
            rid = r.json()["run_id"]
            await wait_state(c, "RUNNING")
            assert (await c.post("/api/pause")).json()["state"] == "PAUSED"
            resets = c.pipe.controllers[-1].resets
            info = (await c.get(f"/api/runs/{rid}")).json()
            t_paused = info["t_s"]
            await asyncio.sleep(0.1)
            assert (await c.get(f"/api/runs/{rid}")).json()["t_s"] == t_paused  # time stops while paused
            assert (await c.post("/api/resume")).json()["state"] == "RUNNING"
            assert c.pipe.controllers[-1].resets == resets + 1  # re-seeded from measured state
            info = await wait_run(c, rid)
            assert info["state"] == "done" and info["trial"] == 2
            table = info["result"]["table"]
            assert set(table) >= {"x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg"}
            assert table["norm_mm"] < 10.0
            assert (await c.get("/api/status")).json()["state"] == "READY"
            rec = read_closed_recording(tmp_path / "rec" / info["recording_id"])
            assert rec.complete and not rec.truncated
            assert rec.header["schema"] == 1 and rec.header["config"]["token"] == "***"
            ticks = [t["tick"] for t in rec.ticks]
            assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))  # no tick lost
            assert {e["kind"] for e in rec.events} >= {"pause", "resume", "run_end"}

    run(main())


def test_illegal_requests_get_409_with_state_and_needed(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            for ep in ("home", "resume", "pause", "reset"):
                r = await c.post(f"/api/{ep}")
                assert r.status_code == 409, ep
                body = r.json()
                assert body["state"] == "DISABLED" and body["needed"] and "DISABLED" not in body["needed"]
            r = await c.post("/api/runs", json={"name": "oval", "duration_s": 1})
            assert r.status_code == 409 and r.json()["needed"] == ["READY"]
            r = await c.post("/api/jog", json={"delta_mm": [1, 0, 0]})
            assert r.status_code == 409
            assert (await c.post("/api/enable")).status_code == 200
            assert (await c.post("/api/enable")).status_code == 409
            assert (await c.post("/api/disable")).json()["state"] == "DISABLED"
            assert c.world.torque is False

    run(main())


def test_abort_during_run_stops_next_tick_pump_off_pose_held(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            rid = (await c.post("/api/runs", json={"name": "eight", "duration_s": 2.0})).json()["run_id"]
            await asyncio.sleep(0.3)
            r = await c.post("/api/abort", json={"reason": "test"})
            assert r.status_code == 200 and r.json()["state"] == "READY"
            info = (await c.get(f"/api/runs/{rid}")).json()
            assert info["state"] == "aborted"
            q = c.world.q.copy()
            await asyncio.sleep(0.1)
            assert np.allclose(c.world.q, q)  # pose held
            assert c.world.pump is False
            assert list(c.app.state.ctx.loop.abort_ticks) in ([0], [1])  # applied by the next tick at the latest
            rec = read_closed_recording(tmp_path / "rec" / info["recording_id"])
            assert rec.complete and rec.end["status"] == "aborted"

    run(main())


def test_jog_moves_tip_vertically_and_is_refused_during_run(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            s = await ready(c)
            z0 = s["tip_mm"][2]
            r = await c.post("/api/jog", json={"delta_mm": [0, 0, 5], "speed_mm_s": 20})
            assert r.status_code == 200 and r.json()["reachable"]
            for _ in range(100):
                s = (await c.get("/api/status")).json()
                if not s["jogging"]:
                    break
                await asyncio.sleep(0.02)
            assert abs(s["tip_mm"][2] - (z0 + 5)) < 0.5
            r = await c.post("/api/jog", json={"target_mm": [10, 0, 170]})
            assert r.status_code == 200
            for bad in (
                {"delta_mm": [30, 0, 0]},
                {"delta_mm": [1, 0, 0], "target_mm": [0, 0, 170]},
                {},
                {"delta_mm": [1, 0, 0], "speed_mm_s": 100},
                {"delta_mm": [1, 0]},
            ):
                assert (await c.post("/api/jog", json=bad)).status_code == 422, bad
            await c.post("/api/runs", json={"name": "oval", "duration_s": 1.0})
            await wait_state(c, "RUNNING")
            r = await c.post("/api/jog", json={"delta_mm": [1, 0, 0]})
            assert r.status_code == 409 and r.json()["state"] == "RUNNING"

    run(main())


def test_bad_input_is_refused_and_nothing_moves_or_is_recorded(tmp_path):
    async def main():
        async with running_app(tmp_path, max_body_bytes=10_000) as c:
            await ready(c)
            q0 = c.world.q.copy()
            recs = set((tmp_path / "rec").glob("*")) if (tmp_path / "rec").exists() else set()
            h = {"content-type": "application/json"}
            r = await c.post("/api/runs", content=b"{not json", headers=h)
            assert r.status_code == 400 and r.json()["error"] == "malformed_json"
            r = await c.post("/api/runs", content=b'{"name": "oval", "duration_s": NaN}', headers=h)
            assert r.status_code == 422 and r.json()["field"] == "duration_s"
            r = await c.post("/api/runs", json={"name": "nope"})
            assert r.status_code == 422 and r.json()["field"] == "name" and "oval" in r.json()["detail"]
            for body, field in (
                ({"name": "oval", "trials": 0}, "trials"),
                ({"name": "oval", "duration_s": -1}, "duration_s"),
                ({"name": "oval", "loop": "sideways"}, "loop"),
                ({"name": "oval", "bogus": 1}, "bogus"),
                ({"name": "custom"}, "points_mm"),
                ({"name": "custom", "points_mm": [[0, 0, 170], [500, 0, 170]]}, "points_mm"),
            ):
                r = await c.post("/api/runs", json=body)
                assert r.status_code == 422, (body, r.text)
                assert r.json()["field"] == field, (body, r.json())
            big = json.dumps({"name": "custom", "points_mm": [[0, 0, 170]] * 2000}).encode()
            r = await c.post("/api/runs", content=big, headers=h)
            assert r.status_code == 413
            assert (await c.get("/api/status")).json()["state"] == "READY"
            assert np.allclose(c.world.q, q0)
            now = set((tmp_path / "rec").glob("*")) if (tmp_path / "rec").exists() else set()
            assert now == recs
            for bad_id in ("..%2F..%2Fetc%2Fpasswd", "..", "a/b.jsonl", "x.txt", "%2Fetc%2Fpasswd.jsonl"):
                r = await c.get(f"/api/recordings/{bad_id}")
                assert r.status_code in (404, 422), bad_id
                assert "root:" not in r.text

    run(main())


def test_custom_trajectory_preview_and_run(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            r = await c.get("/api/trajectories")
            assert "oval" in r.json()["names"]
            pts = [[0, 0, 170], [20, 0, 170], [20, 20, 170]]
            r = await c.post("/api/trajectories/preview", json={"name": "custom", "points_mm": pts, "duration_s": 1})
            assert r.status_code == 200 and r.json()["reachable"] and r.json()["n_points"] > 2
            r = await c.post(
                "/api/trajectories/preview", json={"name": "custom", "points_mm": [[0, 0, 170], [300, 0, 170]]}
            )
            assert r.status_code == 200 and r.json()["reachable"] is False
            await ready(c)
            r = await c.post("/api/runs", json={"name": "custom", "points_mm": pts, "duration_s": 0.5, "loop": "open"})
            info = await wait_run(c, r.json()["run_id"])
            assert info["state"] == "done" and info["loop"] == "open"

    run(main())


def test_faults_go_to_fault_hold_safe_state_and_need_reset(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            rid = (await c.post("/api/runs", json={"name": "oval", "duration_s": 2.0})).json()["run_id"]
            await asyncio.sleep(0.3)
            c.world.pump = True
            c.world.faults.servo_lost = True
            s = await wait_state(c, "FAULT")
            assert s["fault"]["kind"] == "device"
            assert ("feed_hold",) in c.world.log and c.world.pump is False
            assert c.world.torque is True  # torque kept: no servo reported a hardware error
            info = (await c.get(f"/api/runs/{rid}")).json()
            assert info["state"] == "fault"
            r = await c.post("/api/reset")
            assert r.status_code == 409 and "still present" in r.json()["detail"]
            c.world.faults.clear()
            await asyncio.sleep(0.05)
            r = await c.post("/api/reset")
            assert r.status_code == 200 and r.json()["state"] == "ENABLED"  # reset never skips the re-home
            rec = read_closed_recording(tmp_path / "rec" / info["recording_id"])
            assert rec.complete and rec.end["status"] == "fault"
            assert any(e["kind"] == "fault.device" for e in rec.events)
            ticks = [t["tick"] for t in rec.ticks]
            assert ticks == list(range(ticks[0], ticks[0] + len(ticks)))
            # servo hardware error: torque goes off
            await ready(c)
            c.world.faults.hw_error = True
            s = await wait_state(c, "FAULT")
            assert s["fault"]["kind"] == "servo" and c.world.torque is False

    run(main())


def test_camera_stop_occlusion_and_nan_command_fault(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            c.world.faults.camera_stopped = True
            s = await wait_state(c, "FAULT")
            assert s["fault"]["kind"] == "camera"
            c.world.faults.clear()
            await asyncio.sleep(0.05)
            r = await c.post("/api/reset")
            assert r.status_code == 200 and r.json()["state"] == "ENABLED"
            await ready(c)
            await c.post("/api/runs", json={"name": "oval", "duration_s": 3.0})
            await asyncio.sleep(0.2)
            c.world.faults.occluded.add("seg2_tip")
            s = await wait_state(c, "FAULT")
            assert s["fault"]["kind"] == "tracking"
            c.world.faults.clear()
            await asyncio.sleep(0.05)
            r = await c.post("/api/reset")
            assert r.status_code == 200 and r.json()["state"] == "ENABLED"
            await ready(c)
            await c.post("/api/runs", json={"name": "oval", "duration_s": 3.0})
            await asyncio.sleep(0.2)
            c.pipe.controllers[-1].nan_next = True  # FakeActuators raises if NaN ever reaches it
            s = await wait_state(c, "FAULT")
            assert s["fault"]["kind"] == "limits"

    run(main())


def test_suction_pump_schedule_is_off_on_transit_hops():
    from vertip.server.runs import RunSpec

    t = np.array([0.0, 1.0, 2.0, 3.0])
    pts = np.array([[0, 0, 170.0], [5, 0, 170.0], [10, 0, 169.0], [15, 0, 170.0]])
    spec = RunSpec(
        kind="suction",
        name="s",
        t_s=t,
        points_mm=pts,
        duration_s=3.0,
        pump=True,
        pump_schedule=np.array([True, True, False, True]),
    )
    assert spec.pump_at(0.5) and not spec.pump_at(1.5) and spec.pump_at(2.5)
    assert RunSpec(kind="trajectory", name="t", t_s=t, points_mm=pts, duration_s=3.0).pump_at(1.5) is False


def test_json_answers_survive_nan_and_internal_errors_are_json(tmp_path):
    from vertip.server.errors import SafeJSONResponse

    body = json.loads(SafeJSONResponse({"theta_deg": float("nan"), "v": [1.0, float("inf")], "ok": 2.5}).body)
    assert body == {"theta_deg": None, "v": [1.0, None], "ok": 2.5}

    async def main(tmp_path):
        async with running_app(tmp_path) as c:

            def boom():
                raise RuntimeError("simulated bug")

            c.app.add_api_route("/api/_boom", lambda: boom(), methods=["GET"])
            anon = httpx.AsyncClient(
                transport=httpx.ASGITransport(app=c.app, raise_app_exceptions=False),
                base_url="http://test",
                headers={"Authorization": f"Bearer {TOKEN}"},
            )
            r = await anon.get("/api/_boom")
            assert r.status_code == 500 and r.json() == {
                "error": "internal",
                "detail": "RuntimeError: simulated bug",
                "field": None,
            }

    run(main(tmp_path))


def test_status_is_complete_before_the_first_tick(tmp_path, monkeypatch):
    import threading

    import fakes

    gate = threading.Event()
    real_latest = fakes.FakeCamera.latest

    def slow_latest(self):  # the first tick stalls in the frame grab, as a slow device would
        gate.wait(5.0)
        return real_latest(self)

    monkeypatch.setattr(fakes.FakeCamera, "latest", slow_latest)

    async def main():
        async with running_app(tmp_path) as c:
            s = (await c.get("/api/status")).json()
            gate.set()
            for key in ("state", "mode", "fault", "tip_mm", "pump_on", "homed", "run", "loop"):
                assert key in s, key
            assert s["mode"] == "sim" and s["state"] == "DISABLED"

    run(main())
