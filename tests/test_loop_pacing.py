"""Pacing of the console's loop (ControlLoop.pace_forever) in real time."""

import threading

from vertip.server.config import ServerConfig
from vertip.server.loop import ControlLoop
from vertip.server.states import Request as R


def test_an_abort_wakes_the_paced_loop_instead_of_waiting_for_the_next_tick(tmp_path):
    """At 5 Hz an abort submitted just after a tick is applied by an extra tick at once, not up to
    200 ms later at the next deadline; the regular ticks' period statistics are untouched."""
    import concurrent.futures
    import time

    from vertip.drivers.sim import make_sim_rig
    from vertip.server.pipeline import default_pipeline

    cfg = ServerConfig(rate_hz=5.0, viser=False, recordings_dir=tmp_path, scenario="ideal")
    rig = make_sim_rig(cfg.geometry, scenario="ideal", seed=1, with_endoscope=False)
    loop = ControlLoop(cfg, rig, default_pipeline(cfg.geometry, rig), lease=None)
    loop.open_devices()
    pace = threading.Thread(target=loop.pace_forever, daemon=True)
    pace.start()
    try:
        concurrent.futures.wait([loop.submit(R.ENABLE)], 5.0)
        n = loop.tick_n
        ticked = threading.Event()
        loop.tick_listeners.append(lambda row: ticked.set())
        assert ticked.wait(5.0) and loop.tick_n > n  # a tick just ended: the next is ~200 ms away
        ticked.clear()
        t0 = time.monotonic()
        fut = loop.submit(R.ABORT, {"reason": "test"})
        done, _ = concurrent.futures.wait([fut], 1.0)
        took_s = time.monotonic() - t0
        assert done and took_s < 0.1, f"abort applied after {took_s * 1e3:.0f} ms at a 200 ms period"
        assert loop.urgent_ticks == 1 and loop.abort_ticks[-1] == 1
        assert ticked.wait(1.0) and loop.last_record.period_ms is None  # the extra tick has no period
        ticks = loop.tick_n
        while loop.tick_n < ticks + 2:  # two more regular ticks
            ticked.clear()
            assert ticked.wait(5.0)
        assert min(loop.periods_ms) > 150  # the extra tick did not enter the period statistics
    finally:
        loop.request_stop()
        pace.join(5.0)
        loop.shutdown()


def test_the_simulators_physics_in_a_tick_is_measured_apart_from_the_consoles_work(tmp_path):
    """On the sim the devices' reads and writes integrate the plant: each tick records that share
    (sim_ms, this thread's time in SimWorld.advance) and loop stats give the tick without it."""
    import threading

    from control_harness import StepRig

    from vertip.server.states import Request as R, State

    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    sims = []
    while s.loop.state == State.RUNNING:
        s.tick()
        sims.append(s.loop.sim_ms)
        assert 0.0 <= s.loop.sim_ms <= s.loop.last_record.compute_ms
    assert len(sims) > 10 and min(sims) > 0.0  # every tick advanced the plant
    st = s.loop.loop_stats()
    assert 0.0 < st["compute_sim_ms_p50"] and st["compute_without_sim_ms_p50"] < st["compute_ms_p50"]
    # another thread's physics (the camera grabber's) is not this thread's
    world = s.rig.world
    mine = world.physics_s()
    s.clock.t += 0.5
    t = threading.Thread(target=world.advance)
    t.start()
    t.join()
    assert world.physics_s() == mine
