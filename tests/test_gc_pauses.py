"""The collector in the control process: pauses measured, collections moved into the tick's slack."""

import gc

import pytest

from vertip.server.gc_pauses import GcPauses, SlackCollector
from vertip.server.loop_lag import LoopLag


@pytest.fixture
def collector_off():
    was = gc.isenabled()
    gc.disable()
    yield
    if was:
        gc.enable()


class _Node:
    me: object = None


def _garbage(n: int) -> None:
    for _ in range(n):
        a = _Node()
        a.me = a  # a cycle: only the collector frees it


def test_pauses_are_timed_per_generation():
    p = GcPauses().install()
    try:
        gc.collect(0)
        gc.collect(2)
    finally:
        p.uninstall()
    s = p.stats()
    assert s["gen0"]["collections"] >= 1 and s["gen2"]["collections"] >= 1
    assert s["gen2"]["pause_ms_max"] > 0.0
    assert p.paused_ms_between(0.0, float("inf")) > 0.0
    assert p.paused_ms_between(0.0, 0.0) == 0.0


def test_collects_only_with_slack_unless_far_behind(collector_off):
    sc = SlackCollector(threshold=100, min_slack_s=0.004, force_factor=20)
    gc.collect()
    _garbage(300)
    assert sc(0.001) is None  # no slack before the next tick: wait
    assert gc.get_count()[0] >= 100
    assert sc(0.008) == 0  # slack: generation 0 now
    assert gc.get_count()[0] < 100
    assert sc(0.008) is None  # nothing pending
    _garbage(2500)  # 25 x the threshold pending: collected even without slack
    assert sc(0.0) == 0


def test_older_generations_every_tenth(collector_off):
    sc = SlackCollector(threshold=10, min_slack_s=0.0)
    gens = []
    for _ in range(100):
        _garbage(20)
        gens.append(sc(1.0))
    assert gens.count(2) == 1 and gens[99] == 2
    assert gens.count(1) == 9 and gens[9] == 1
    assert sc.runs == [90, 9, 1]


def test_stall_record_names_the_collectors_share():
    lag = LoopLag(stall_ms=25.0, clock=lambda: 0.0)
    p = GcPauses()
    p.recent.append((10.02, 40.0))  # a 40 ms pause that ended inside the stall
    lag.gc = p
    lag.observe(10.0, 10.05)
    assert lag.stalls[-1]["gc_ms"] == 40.0
    lag.observe(20.0, 20.05)
    assert lag.stalls[-1]["gc_ms"] == 0.0
    assert lag.stats()["gc"]["gen0"]["collections"] == 0
