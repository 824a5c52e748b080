"""Security at the edges (issue 12): the lease is an authorisation, no foreign page reaches the
robot, no input makes a 500 or eats the memory. Each test replays one attack from the issue."""

import asyncio
import contextlib
import json
import shutil

import numpy as np
import pytest
from fakes import TOKEN, make_fake, ready, running_app
from security_fixtures import DEMO
from starlette.testclient import TestClient

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def run(coro):
    return asyncio.run(coro)


def moved(world, q0, h0) -> float:
    return float(max(np.max(np.abs(world.q - q0)), abs(world.h - h0)))


async def operator(c) -> dict:
    """Take the lease as the operator, drive to READY; returns the X-Lease header."""
    r = await c.post("/api/control/acquire", json={"client_id": "browser", "name": "Dr A"})
    assert r.status_code == 200, r.text
    lease = {"X-Lease": r.json()["lease"]}
    c.headers.update(lease)
    await ready(c)
    del c.headers["X-Lease"]
    return lease


# ------------------------------------------------------------------ lease = authorisation
def test_a_copied_holder_id_moves_nothing_and_abort_stays_open(tmp_path):
    async def main():
        async with running_app(tmp_path, lease_s=5.0) as c:
            lease = await operator(c)
            status = (await c.get("/api/status")).text
            assert lease["X-Lease"] not in status  # the secret is never shown
            pub = json.loads(status)["control"]["holder"]
            assert pub["name"] == f"Dr A ({pub['client_id']})"
            q0, h0 = c.world.q.copy(), c.world.h
            jog = {"delta_mm": [1.0, 0.0, 0.0]}
            for spoof in ({"X-Client-Id": pub["client_id"]}, {"X-Lease": pub["client_id"] + "-padding-x"}, {}):
                r = await c.post("/api/jog", json=jog, headers=spoof)
                assert r.status_code == 409 and r.json()["holder"]["client_id"] == pub["client_id"], r.text
                for path in ("/api/home", "/api/disable", "/api/control/release"):
                    assert (await c.post(path, headers=spoof)).status_code == 409, path
                r = await c.post("/api/runs", json={"name": "oval", "duration_s": 1.0}, headers=spoof)
                assert r.status_code == 409
                r = await c.post("/api/control/heartbeat", headers=spoof)
                assert r.status_code == 200 and r.json()["renewed"] is False
            r = await c.post("/api/jog", json=jog, headers={"X-Lease": pub["client_id"]})  # not even shaped like one
            assert r.status_code == 422 and r.json()["field"] == "X-Lease"
            await asyncio.sleep(0.1)
            assert moved(c.world, q0, h0) == 0.0
            assert (await c.get("/api/control")).json()["holder"]["client_id"] == pub["client_id"]
            r = await c.post("/api/jog", json=jog, headers=lease)  # the holder's own secret moves it
            assert r.status_code == 200
            r = await c.post("/api/abort")  # abort: every token holder, no lease
            assert r.status_code == 200

    run(main())


def test_two_clients_of_one_kind_get_distinct_names_and_ids(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            seen = []
            for _ in range(2):
                r = (await c.post("/api/control/acquire", json={"client_id": "browser", "name": "browser"})).json()
                seen.append(r["holder"])
                assert (await c.post("/api/control/release", headers={"X-Lease": r["lease"]})).status_code == 200
            assert seen[0]["client_id"] != seen[1]["client_id"] and seen[0]["name"] != seen[1]["name"]
            assert all(h["name"].startswith("browser (browser-") for h in seen)

    run(main())


def test_motions_are_bound_to_the_holders_public_id(tmp_path):
    """The loop reads the lease only through holder()["client_id"] (the owner it binds a motion
    to, also sent to the control process with each request) and silent_s(owner)."""

    async def main():
        async with running_app(tmp_path) as c:
            owners = []
            loop = c.app.state.ctx.loop
            submit = loop.submit
            loop.submit = lambda req, payload=None, **kw: (
                owners.append(c.app.state.ctx.lease.holder()),
                submit(req, payload, **kw),
            )[1]
            r = await c.post("/api/control/acquire", json={"client_id": "browser"})
            me = r.json()["holder"]["client_id"]
            assert (await c.post("/api/enable", headers={"X-Lease": r.json()["lease"]})).status_code == 200
            assert owners[-1]["client_id"] == me and r.json()["lease"] not in json.dumps(owners)
            assert c.app.state.ctx.lease.silent_s(me) < 0.5 and c.app.state.ctx.lease.silent_s("api") == float("inf")

    run(main())


def test_the_anonymous_script_lease_is_shared_until_someone_takes_a_real_one(tmp_path):
    async def main():
        async with running_app(tmp_path, lease_s=5.0) as c:
            await ready(c)  # no acquire at all: the anonymous script lease ("api")
            assert (await c.get("/api/control")).json()["holder"]["client_id"] == "api"
            assert (await c.post("/api/control/heartbeat", json={})).json()["renewed"] is True
            r = await c.post("/api/control/acquire", json={"client_id": "browser"})
            assert r.status_code == 409  # a script is driving: wait until it releases or goes silent
            assert (await c.post("/api/control/release")).status_code == 200
            lease = (await c.post("/api/control/acquire", json={"client_id": "browser"})).json()["lease"]
            assert (await c.post("/api/jog", json={"delta_mm": [1, 0, 0]})).status_code == 409
            assert (
                await c.post("/api/jog", json={"delta_mm": [1, 0, 0]}, headers={"X-Lease": lease})
            ).status_code == 200

    run(main())


def test_a_refused_request_grants_no_lease(tmp_path):
    """Handlers check the lease before the request's meaning: a script's 422/409 must not leave it
    holding the anonymous lease (which would lock the operator's acquire out for lease_s)."""

    async def main():
        async with running_app(tmp_path, lease_s=30.0) as c:
            both = {"delta_mm": [1, 0, 0], "target_mm": [0, 0, 60]}
            for path, body in (("/api/jog", both), ("/api/runs", {"name": "nope"}), ("/api/home", {})):
                r = await c.post(path, json=body)  # 422 (meaning) / 409 (home while DISABLED)
                assert r.status_code in (409, 422), (path, r.text)
                assert (await c.get("/api/control")).json()["holder"] is None, path
            r = await c.post("/api/control/acquire", json={"client_id": "browser"})
            assert r.status_code == 200 and r.json()["lease"]

    run(main())


def test_a_withdrawn_grant_spares_a_lease_another_request_acted_under():
    from vertip.server.auth import ANON, Lease

    lease = Lease(5.0, clock=lambda: 0.0)
    cid, granted = lease.require_granting(None)
    assert cid == ANON and granted is not None
    assert lease.require_granting(None) == (ANON, None)  # a second script request acts under it
    assert lease.withdraw(granted) is False and lease.holder()["client_id"] == ANON
    lease.release(None)
    _, granted = lease.require_granting(None)
    assert lease.withdraw(granted) is True and lease.holder() is None


@contextlib.contextmanager
def sync_app(tmp_path, **kw):
    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    rig, pipe, world = make_fake()
    rec = tmp_path / "rec"
    rec.mkdir()
    shutil.copy(DEMO, rec / DEMO.name)
    kw = {"rate_hz": 100.0, **kw}
    cfg = ServerConfig(viser=False, recordings_dir=rec, token=TOKEN, planner_process=False, **kw)
    app = create_app(cfg, rig=rig, pipeline=pipe)
    with TestClient(app, base_url="http://127.0.0.1:8000", headers=AUTH) as tc:
        tc.world = world
        yield tc


def ws_url(path="/api/telemetry"):
    return f"{path}?token={TOKEN}"


def test_spoofed_websocket_heartbeats_do_not_keep_a_gone_operator_alive(tmp_path):
    with sync_app(tmp_path, lease_s=1.0) as tc:
        lease = tc.app.state.ctx.lease
        now = [1000.0]
        lease.clock = lambda: now[0]  # manual clock: lapses are decided by it, not by sleeps
        got = tc.post("/api/control/acquire", json={"client_id": "browser"}).json()
        pub = got["holder"]["client_id"]
        with tc.websocket_connect(ws_url()) as ws:
            assert ws.receive_json()["type"] == "hello"
            now[0] += 0.6
            ws.send_json({"type": "heartbeat", "lease": got["lease"]})  # the operator's own beat counts
            for _ in range(200):
                if tc.get("/api/control").json()["holder"]["last_seen_s_ago"] == 0.0:
                    break
            assert tc.get("/api/control").json()["holder"]["last_seen_s_ago"] == 0.0
        with tc.websocket_connect(ws_url()) as spy:  # the operator is gone; a spy beats on their behalf
            assert spy.receive_json()["type"] == "hello"
            for _i in range(4):
                now[0] += 0.3
                spy.send_json({"type": "heartbeat", "client_id": pub, "lease": pub + "-not-the-secret"})
                m = next((m for m in (spy.receive_json() for _ in range(500)) if m["type"] == "error"), None)
                assert m is not None and "lease secret" in m["detail"]  # told, and not counted
        assert tc.get("/api/control").json()["holder"] is None  # lapsed after 1.2 s: the dead-man holds
        assert lease.silent_s(pub) == float("inf")


def _collect(ws, n):
    out = []
    while len(out) < n:
        m = ws.receive_json()
        if m.get("type") == "tick":
            out.append(m)
    return out


def test_a_viewers_replay_never_reaches_the_operators_stream(tmp_path):
    # the operator does not beat here: a long lease; deep queues, so a slow test reader loses nothing
    with sync_app(tmp_path, lease_s=60.0, rate_hz=20.0, telemetry_queue=256) as tc:
        got = tc.post("/api/control/acquire", json={"client_id": "browser", "name": "operator"}).json()
        op_lease = {"X-Lease": got["lease"]}
        with tc.websocket_connect(ws_url()) as op, tc.websocket_connect(ws_url()) as viewer:
            assert op.receive_json()["type"] == "hello"
            hello = viewer.receive_json()
            sid = hello["stream_id"]
            r = tc.post("/api/replays", json={"recording_id": DEMO.name, "speed": 4.0})  # the shared view: lease
            assert r.status_code == 409
            r = tc.post("/api/replays", json={"recording_id": DEMO.name, "speed": 0.5, "stream_id": sid})
            assert r.status_code == 201 and r.json()["target"] == "stream"
            rid = r.json()["replay_id"]
            mine = []
            while sum(m["replay"] for m in mine) < 10 and len(mine) < 5000:
                mine += _collect(viewer, 1)
            assert sum(m["replay"] for m in mine) >= 10
            t0 = tc.get(f"/api/replays/{rid}").json()["t_s"]
            theirs = _collect(op, 40)
            assert tc.get(f"/api/replays/{rid}").json()["t_s"] > t0  # it played on meanwhile ...
            assert sum(m["replay"] for m in theirs) == 0  # ... and 40 live ticks carry not one replay tick
            assert tc.post(f"/api/replays/{rid}/control", json={"action": "stop"}).status_code == 200
            r = tc.post("/api/replays", json={"recording_id": DEMO.name, "speed": 4.0}, headers=op_lease)
            assert r.status_code == 201 and r.json()["target"] == "shared"  # the operator may share one
            r2 = tc.post(f"/api/replays/{r.json()['replay_id']}/control", json={"action": "pause"})
            assert r2.status_code == 409  # ... and only the operator steers it
            assert tc.post("/api/replays", json={"recording_id": DEMO.name, "stream_id": "x" * 16}).status_code == 422


# ------------------------------------------------------------------ same origin only
def test_foreign_host_and_origin_are_refused_and_change_nothing(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            evil = {"Host": "evil.example"}
            assert (await c.get("/", headers=evil)).status_code == 403  # DNS rebinding
            assert (await c.get("/api/status", headers=evil)).status_code == 403
            r = await c.post(
                f"/api/abort?token={TOKEN}", headers={"Origin": "http://evil.example", "Authorization": ""}
            )
            assert r.status_code == 403 and r.json()["field"] == "Origin"
            r = await c.post("/api/enable", headers={"Origin": "http://evil.example"})  # even with the token
            assert r.status_code == 403
            assert (await c.post("/api/enable", headers={"Origin": "null"})).status_code == 403
            assert (await c.get("/api/status")).json()["state"] == "DISABLED"
            assert (await c.get("/api/control")).json()["holder"] is None  # not even the anonymous lease
            for host, origin in (
                ("localhost:8000", "http://localhost:8000"),
                ("[::1]:8000", "http://[::1]:8000"),
                ("127.0.0.1", "http://127.0.0.1"),
            ):
                r = await c.post("/api/abort", headers={"Host": host, "Origin": origin})
                assert r.status_code == 200, (host, r.text)
            r = await c.post("/api/abort", headers={"Host": "127.0.0.1:8000", "Origin": "http://127.0.0.1:8001"})
            assert r.status_code == 403  # another port is another origin
            r = await c.get("/api/status", headers={"Host": "127.0.0.1:8000", "Origin": "http://evil.example"})
            assert r.status_code == 200  # a read; CORS keeps its answer from the foreign page
            assert r.headers["x-frame-options"] == "DENY" and r.headers["referrer-policy"] == "no-referrer"
            r = await c.get(f"/api/status?token={TOKEN}", headers={"Authorization": ""})
            assert r.status_code == 401 and "WebSocket" in r.json()["detail"]  # URL token: page/WS only

    run(main())


def test_configured_host_names_are_allowed(tmp_path):
    async def main():
        async with running_app(tmp_path, allowed_hosts=("Vertip-OR3.hospital.lan",)) as c:
            r = await c.post(
                "/api/abort",
                headers={"Host": "vertip-or3.hospital.lan:8000", "Origin": "http://vertip-or3.hospital.lan:8000"},
            )
            assert r.status_code == 200
            assert (await c.get("/api/status", headers={"Host": "vertip-or3.evil.example"})).status_code == 403

    run(main())


def test_websocket_upgrade_checks_origin_host_and_token(tmp_path):
    from starlette.websockets import WebSocketDisconnect

    with sync_app(tmp_path) as tc:
        for headers in ({"Origin": "http://evil.example"}, {"Host": "evil.example"}):
            with pytest.raises(WebSocketDisconnect) as e:
                with tc.websocket_connect(ws_url(), headers=headers) as ws:
                    ws.receive_json()
            assert e.value.code == 1008, headers
        with pytest.raises(WebSocketDisconnect) as e:
            with tc.websocket_connect("/api/telemetry?token=wrong-token-123", headers={"Authorization": ""}) as ws:
                ws.receive_json()
        assert e.value.code == 4401
        # (starlette's test client upgrades with Host 'testserver' whatever its base_url says)
        with tc.websocket_connect(ws_url(), headers={"Origin": "http://testserver"}) as ws:
            assert ws.receive_json()["type"] == "hello"
