"""Cable-actuator tick time against the Protocol 2.0 emulator: sync write + sync read of 6 servos.

Baseline in the same process: the same data moved with six individual write + six
individual read transactions per tick. The emulator runs in a thread of this process (the
GIL is shared), so absolute numbers are pessimistic compared with a real U2D2 at 1 Mbps
with its latency timer at 1 ms; the ratio is the point.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time

import numpy as np

from vertip.core.metrics import percentile


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    p.add_argument("--ticks", type=int, default=300, help="ticks per variant")
    p.add_argument(
        "--latency-timer-ms",
        type=int,
        default=None,
        help="SDK LATENCY_TIMER (packet timeout ~2x+2 ms); default: the example config's",
    )
    p.add_argument(
        "--switch-interval-s",
        type=float,
        default=None,
        help="sys.setswitchinterval while timing (default: leave Python's 5 ms)",
    )


def _pct(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e3
    p50, p99 = percentile(a, 50, 3), percentile(a, 99, 3)
    if p50 is None or p99 is None:
        raise ValueError("no tick was timed (--ticks must be >= 1)")
    return {"p50_ms": p50, "p99_ms": p99, "mean_ms": round(float(a.mean()), 3)}


def run(args: argparse.Namespace) -> dict:
    """Time Dynamixel bus reads/writes against the emulated rig per variant; returns the JSON report (latencies in
    ms)."""
    from vertip.core.config import DEFAULT_GEOMETRY as g
    from vertip.drivers.dxl_registers import STATE_LENGTH, STATE_START, Reg
    from vertip.drivers.dynamixel import DynamixelCables
    from vertip.drivers.emulators.rig import EmulatedRig
    from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config

    n = max(10, int(args.ticks))
    old_switch = sys.getswitchinterval()
    if args.switch_interval_s:
        sys.setswitchinterval(args.switch_interval_s)
    cfg = load_hardware_config(EXAMPLE_PATH, g)
    if args.latency_timer_ms:
        cfg = dataclasses.replace(
            cfg, dynamixel=dataclasses.replace(cfg.dynamixel, sdk_latency_timer_ms=args.latency_timer_ms)
        )
    try:
        with EmulatedRig(cfg) as rig, DynamixelCables(rig.config.dynamixel, g) as bus:
            bus.zero_here()
            bus.set_torque(True)
            phase = np.linspace(0, 2 * np.pi, g.n_cables, endpoint=False)

            def q_at(k: int) -> np.ndarray:
                return 2.0 * np.sin(0.05 * k + phase)

            sync = []
            for k in range(n):
                t0 = time.perf_counter()
                bus.write_displacements(q_at(k))
                bus.read()
                sync.append(time.perf_counter() - t0)
            ph, port, ids = bus.transport.ph, bus.transport.port, bus.config.servo_ids  # same SDK objects
            if ph is None or port is None:
                raise RuntimeError("the servo bus closed during the run")
            single, baseline_retries = [], 0

            def retried(call):  # same bounded-retry policy as the driver
                nonlocal baseline_retries
                for _ in range(bus.config.retries + 1):
                    res = call()
                    if res == 0:
                        return
                    baseline_retries += 1
                raise RuntimeError(f"baseline transaction failed: {res}")

            for k in range(n):
                goals = bus.mm_to_ticks(np.clip(q_at(k), -bus.travel_mm, bus.travel_mm))
                t0 = time.perf_counter()
                for sid, goal in zip(ids, goals.tolist(), strict=False):
                    retried(lambda: ph.write4ByteTxRx(port, sid, Reg.GOAL_POSITION, int(goal) & 0xFFFFFFFF)[0])  # noqa: B023
                for sid in ids:
                    retried(lambda: ph.readTxRx(port, sid, STATE_START, STATE_LENGTH)[1])  # noqa: B023
                single.append(time.perf_counter() - t0)
            stats = dict(bus.stats)
    finally:
        sys.setswitchinterval(old_switch)
    s, b = _pct(sync), _pct(single)
    return {
        "servos": g.n_cables,
        "ticks": n,
        "sync_tick": s,
        "individual_tick": b,
        "speedup_p50": round(b["p50_ms"] / s["p50_ms"], 2),
        "speedup_p99": round(b["p99_ms"] / s["p99_ms"], 2),
        "bus_stats": stats,
        "baseline_retries": baseline_retries,
        "switch_interval_s": args.switch_interval_s or old_switch,
        "note": "emulator shares the process/GIL; real bus adds wire time (~0.3 ms per tick at 1 Mbps)",
    }
