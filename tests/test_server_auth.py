"""Token and control-lease rules."""

import asyncio

import httpx
from fakes import TOKEN, running_app, wait_state


def run(coro):
    return asyncio.run(coro)


def test_token_required_everywhere_but_health_and_shell(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            anon = httpx.AsyncClient(transport=httpx.ASGITransport(app=c.app), base_url="http://test")
            assert (await anon.get("/api/health")).status_code == 200
            assert (await anon.get("/")).status_code == 200
            for method, path in (
                ("GET", "/api/status"),
                ("POST", "/api/enable"),
                ("POST", "/api/abort"),
                ("GET", "/api/recordings"),
                ("GET", "/api/trajectories"),
                ("POST", "/api/runs"),
                ("GET", "/api/runs/r1"),
                ("POST", "/api/suction/capture"),
                ("POST", "/api/replays"),
                ("GET", "/api/openapi.json"),
            ):
                r = await anon.request(method, path)
                assert r.status_code == 401, path
                assert r.json()["error"] == "unauthorized"
            bad = {"Authorization": "Bearer wrong-token-xyz"}
            assert (await anon.get("/api/status", headers=bad)).status_code == 401
            r = await anon.get(f"/api/status?token={TOKEN}")  # a URL token is for the page load and the WebSocket only
            assert r.status_code == 401 and "Authorization" in r.json()["detail"]
            assert (await anon.get("/api/status", headers={"Authorization": f"Bearer {TOKEN}"})).status_code == 200
            assert (await c.get("/api/status")).json()["state"] == "DISABLED"  # 401s changed nothing
            for open_doc in ("/docs", "/openapi.json", "/redoc"):
                assert (await anon.get(open_doc)).status_code == 404
            schema = (await c.get("/api/openapi.json")).json()
            assert "/api/runs" in schema["paths"] and "/api/jog" in schema["paths"]

    run(main())


def test_lease_one_operator_at_a_time(tmp_path):
    async def main():
        async with running_app(tmp_path, lease_s=0.4) as c:
            r = await c.post("/api/control/acquire", json={"client_id": "alice", "name": "Dr A"})
            assert r.status_code == 200
            a = {"X-Lease": r.json()["lease"]}
            alice = r.json()["holder"]
            assert alice["name"] == f"Dr A ({alice['client_id']})" and alice["client_id"].startswith("alice-")
            r = await c.post("/api/control/acquire", json={"client_id": "bob"})
            assert r.status_code == 409 and r.json()["holder"]["name"] == alice["name"] and "Dr A" in r.json()["detail"]
            assert "lease" not in r.json()
            r = await c.post("/api/enable")  # no lease secret
            assert r.status_code == 409 and (await c.get("/api/status")).json()["state"] == "DISABLED"
            assert (await c.post("/api/enable", headers=a)).status_code == 200
            r = await c.post("/api/abort")  # abort never needs the lease
            assert r.status_code == 200
            assert (await c.post("/api/control/release")).status_code == 409
            assert (await c.post("/api/control/release", headers=a)).status_code == 200
            r = await c.post("/api/control/acquire", json={"client_id": "bob"})
            assert r.status_code == 200
            b = {"X-Lease": r.json()["lease"]}
            # lapse: bob goes silent, alice can take over after lease_s
            assert (await c.post("/api/control/acquire", json={"client_id": "alice"})).status_code == 409
            await asyncio.sleep(0.5)
            r = await c.post("/api/control/acquire", json={"client_id": "alice"})
            assert r.status_code == 200
            a = {"X-Lease": r.json()["lease"]}
            assert (await c.post("/api/control/heartbeat", headers=a)).json()["renewed"] is True
            assert (await c.post("/api/control/heartbeat", headers=b)).json()["renewed"] is False  # bob's old secret
            r = await c.post("/api/control/acquire", json={"client_id": "bad id!"})
            assert r.status_code == 422

    run(main())


def test_browser_run_pauses_when_operator_silent(tmp_path):
    async def main():
        async with running_app(tmp_path, lease_s=5.0, deadman_s=1.0) as c:
            got = (await c.post("/api/control/acquire", json={"client_id": "page"})).json()
            h = {"X-Lease": got["lease"]}
            assert (await c.post("/api/enable", headers=h)).status_code == 200
            assert (await c.post("/api/home", headers=h)).status_code == 200
            await wait_state(c, "READY")
            r = await c.post("/api/runs", headers=h, json={"name": "oval", "duration_s": 6.0, "origin": "browser"})
            assert r.status_code == 201
            for _ in range(8):  # heartbeats keep it running
                await asyncio.sleep(0.05)
                await c.post("/api/control/heartbeat", headers=h)
            assert (await c.get("/api/status")).json()["state"] == "RUNNING"
            s = await wait_state(c, "PAUSED", timeout_s=4.0)  # no X-Lease on status polls: silence
            assert any("silent" in e["message"] for e in s["events"])
            assert c.world.pump is False

    run(main())


def test_binding_beyond_localhost_needs_token():
    import pytest

    from vertip.core.errors import ConfigError
    from vertip.server.config import ServerConfig

    with pytest.raises(ConfigError):
        ServerConfig(host="0.0.0.0")
    assert ServerConfig(host="0.0.0.0", token="a-long-token").token == "a-long-token"
    assert ServerConfig().with_token().token  # localhost: a random token is generated
