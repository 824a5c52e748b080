"""Event-loop lag probe (what holds viewers' telemetry) and trajectory work kept off the event loop."""

import asyncio
import threading

from fakes import ready, running_app

from vertip.server.loop_lag import LoopLag


def test_lag_is_lateness_of_the_wake_up_and_stalls_name_what_was_served():
    lag = LoopLag(interval_s=0.005, stall_ms=25.0, clock=lambda: 0.0)
    assert abs(lag.observe(1.000, 1.001) - 1.0) < 1e-9
    assert lag.observe(2.000, 1.999) == 0.0  # early is not negative
    lag.in_flight["/api/runs"] += 1
    assert abs(lag.observe(3.000, 3.040) - 40.0) < 1e-9
    st = lag.stats()
    assert st["stalls"] == 1 and abs(st["lag_ms_max"] - 40.0) < 1e-9
    assert st["recent_stalls"] == [{"at_s": 3.04, "lag_ms": 40.0, "serving": ["/api/runs"]}]
    assert lag.observe(4.0, 4.024) < 25.0 and lag.stats()["stalls"] == 1  # just under the bound: no stall


def test_status_reports_the_event_loop_and_runs_build_their_trajectory_off_it(tmp_path, monkeypatch):
    import vertip.server.api.runs as runs_api

    threads = []
    real = runs_api.build_trajectory

    def spy(c, body):
        threads.append(threading.current_thread())
        return real(c, body)

    monkeypatch.setattr(runs_api, "build_trajectory", spy)

    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            loop_thread = threading.current_thread()
            r = await c.post("/api/trajectories/preview", json={"name": "star", "duration_s": 11.25})
            assert r.status_code == 200, r.text
            r = await c.post("/api/runs", json={"name": "oval", "duration_s": 1.0})
            assert r.status_code == 201, r.text
            assert len(threads) == 2 and all(t is not loop_thread for t in threads), threads
            await asyncio.sleep(0.05)  # let the probe wake a few times
            ev = (await c.get("/api/status")).json()["telemetry"]["event_loop"]
            assert ev["lag_ms_p50"] is not None and ev["stall_ms"] == 25.0 and ev["stalls"] >= 0

    asyncio.run(main())


def test_the_console_warms_the_ik_before_serving(tmp_path):
    """The verticalised IK's first call (numpy.polynomial import + seed fit, ~0.2 s of GIL) is paid
    at start-up, not inside the first run request while viewers stream."""
    from vertip.core.ik import _seed_coefficients

    _seed_coefficients.cache_clear()

    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            assert _seed_coefficients.cache_info().currsize >= 1

    asyncio.run(main())
