"""Per-viewer telemetry rate and newest-wins coalescing, on the ticks' loop time (no sleeps)."""

import asyncio
import json

import numpy as np
import pytest

from vertip.server.telemetry import Hub
from vertip.server.telemetry_rate import MAX_EVENT_BACKLOG, ClientStream, RateError, parse_rate_hz

LOOP_HZ = 100.0


def _tick(k: int, events=()):
    t = k / LOOP_HZ
    tick = {"type": "tick", "tick": k, "t_s": t, "wall_s": 1000.0 + t, "events": list(events)}
    return json.dumps(tick), tick


def test_fast_viewer_gets_every_tick_at_its_rate_and_none_dropped():
    hub = Hub()
    q30, qmax = hub.subscribe(30.0), hub.subscribe("max")
    got30, gotmax = [], []
    for k in range(1000):  # 10 s at 100 Hz; each viewer's socket takes its message at once
        text, tick = _tick(k)
        hub.publish(text, tick)
        for q, got in ((q30, got30), (qmax, gotmax)):
            item = q.take()
            if item is not None:
                got.append(json.loads(item[0])["tick"])
    assert gotmax == list(range(1000))  # 'max': every tick
    assert len(got30) == 300  # exactly 30 Hz on average over 10 s
    gaps_ms = np.diff(got30) * 1e3 / LOOP_HZ
    assert set(gaps_ms.round().tolist()) <= {30.0, 40.0}  # never a missed slot (a gap of 50+ ms)
    assert q30.stats.dropped == 0 and qmax.stats.dropped == 0 and hub.stats()["dropped"] == 0
    assert q30.stats.decimated == 700 and hub.stats()["max_pending"] == 1


def test_slow_viewer_never_grows_a_queue_and_gets_the_newest_tick():
    hub = Hub()
    slow = hub.subscribe(30.0)
    for k in range(1000):  # nobody reads: the socket is stuck
        hub.publish(*_tick(k))
        assert slow.pending() <= 1
    assert slow.stats.max_pending == 1
    assert slow.stats.dropped == 299  # 300 were due; the last one is still there, the newest
    text, wall_s = slow.take()
    assert json.loads(text)["tick"] == 997  # the newest tick due at 30 Hz (998, 999 were not due)
    assert wall_s == pytest.approx(1000.0 + 9.97)
    assert slow.take() is None


def test_event_ticks_are_never_decimated_nor_replaced_and_stay_in_order():
    s = ClientStream(5.0)  # a very slow viewer: one tick in 20
    s.offer(*_tick(0)[:1], t_s=0.0)
    assert s.take() is not None
    ev = [{"kind": "fault.camera"}]
    s.offer(_tick(3, ev)[0], t_s=0.03, has_events=True)  # not due at 5 Hz, but it carries an event
    s.offer(_tick(20)[0], t_s=0.20)  # due
    s.offer(_tick(21, ev)[0], t_s=0.21, has_events=True)
    s.offer(_tick(40)[0], t_s=0.40)  # replaces tick 20 (newest wins), not the event ticks
    order = [json.loads(s.take()[0])["tick"] for _ in range(s.pending())]
    assert order == [3, 21, 40]
    assert s.stats.dropped == 1
    for k in range(200):  # an endless burst of event ticks to a dead viewer stays bounded
        s.offer(_tick(100 + k, ev)[0], t_s=1.0 + k / LOOP_HZ, has_events=True)
    assert s.pending() == MAX_EVENT_BACKLOG


def test_rate_change_and_bad_rates():
    s = ClientStream(10.0)
    assert s.set_rate(50) == 50.0
    for k in range(100):
        s.offer(_tick(k)[0], t_s=k / LOOP_HZ)
        s.take()
    assert s.stats.delivered == 50
    assert parse_rate_hz(None, 25.0) == 25.0 and parse_rate_hz("20") == 20.0
    for bad in ("fast", "0", "-3", "nan", "1e9", "inf"):
        with pytest.raises(RateError):
            parse_rate_hz(bad)


def test_get_waits_for_the_next_message():
    async def main():
        s = ClientStream(30.0)
        waiter = asyncio.create_task(s.get())
        await asyncio.sleep(0)
        assert not waiter.done()
        s.offer("a", wall_s=1.0, t_s=0.0)
        assert await asyncio.wait_for(waiter, 1.0) == ("a", 1.0)

    asyncio.run(main())


def test_websocket_rate_query_parameter(tmp_path):
    from fakes import TOKEN, make_fake
    from fastapi.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    rig, pipe, _ = make_fake()
    app = create_app(
        ServerConfig(rate_hz=50, viser=False, recordings_dir=tmp_path, token=TOKEN, telemetry_rate_hz=25.0),
        rig=rig,
        pipeline=pipe,
    )
    with TestClient(app) as c:
        with c.websocket_connect(f"/api/telemetry?token={TOKEN}") as ws:
            assert ws.receive_json()["telemetry_rate_hz"] == 25.0  # the server's default
        with c.websocket_connect(f"/api/telemetry?token={TOKEN}&rate_hz=10") as ws:
            assert ws.receive_json()["telemetry_rate_hz"] == 10.0
            ws.send_text(json.dumps({"type": "rate", "rate_hz": "max"}))
            msg = ws.receive_json()
            while msg["type"] != "rate":
                msg = ws.receive_json()
            assert msg["rate_hz"] == 1000.0
        with pytest.raises(WebSocketDisconnect) as exc:
            with c.websocket_connect(f"/api/telemetry?token={TOKEN}&rate_hz=fast") as ws:
                ws.receive_json()
        assert exc.value.code == 4400


# ---------------------------------------------------------------- status percentiles (cached)
def test_status_percentiles_are_recomputed_at_most_every_max_age():
    import collections

    from vertip.server.rolling_stats import CachedPercentiles

    t = [0.0]
    window = collections.deque(maxlen=4000)
    pct = CachedPercentiles(window, max_age_s=0.25, clock=lambda: t[0])
    assert pct.get(99.0) is None  # empty window
    window.append(7.0)
    assert pct.get(50.0) == 7.0  # an empty answer is not cached: the first value shows at once
    window.clear()
    window.extend(range(1, 101))  # 1..100
    t[0] = 0.3
    assert pct.get(50.0) == 50.5 and pct.get(99.0) == 99.01
    n = pct.recomputed
    for _ in range(100):  # 100 status polls within one window age: one sort, not 100
        t[0] += 0.001
        window.append(1000.0)
        pct.get(50.0), pct.get(99.0)
    assert pct.recomputed == n
    t[0] += 0.25
    assert pct.get(99.0) == 1000.0 and pct.recomputed == n + 1  # fresh once it is old
