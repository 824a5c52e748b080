"""The garbage collector's pauses in the control process, measured, and kept off the tick.

A collection stops every thread of the process while it runs (it holds the GIL), so a full
(generation 2) collection over the set-up's objects (numpy, scipy, cv2, the rig, the plant's
tables: a few hundred thousand) stalls the control thread for tens of ms wherever it triggers,
in any thread. ``freeze_setup`` moves everything alive after the set-up into the permanent
generation (``gc.freeze``: never scanned again, the documented use), so what is left to scan is
what the running loop allocates. ``GcPauses`` times every collection (``gc.callbacks``) so the
loop's statistics say whether a stall was the collector's.
"""

from __future__ import annotations

import collections
import gc
import time
from typing import Any


def freeze_setup() -> int:
    """Collect once, then freeze every object alive now (the imports and the set-up); returns
    how many were frozen. Call after the set-up, before the loop starts."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


class GcPauses:
    """Duration of each collection, per generation (ms), from ``gc.callbacks``."""

    def __init__(self, keep: int = 2000):
        self._start: float | None = None
        self.pauses_ms: dict[int, collections.deque[float]] = {g: collections.deque(maxlen=keep) for g in range(3)}
        self.counts = [0, 0, 0]
        self.max_ms = [0.0, 0.0, 0.0]
        self.recent: collections.deque[tuple[float, float]] = collections.deque(maxlen=64)  # (end, monotonic s; ms)

    def _callback(self, phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            self._start = time.perf_counter()
            return
        if self._start is None:
            return
        ms = (time.perf_counter() - self._start) * 1e3
        self._start = None
        g = int(info.get("generation", 0))
        self.counts[g] += 1
        self.pauses_ms[g].append(ms)
        self.max_ms[g] = max(self.max_ms[g], ms)
        self.recent.append((time.monotonic(), ms))

    def paused_ms_between(self, t0_s: float, t1_s: float) -> float:
        """Collector pauses (ms) that ended in [t0_s, t1_s] (time.monotonic): was a stall the collector's?"""
        return round(sum(ms for end, ms in list(self.recent) if t0_s <= end <= t1_s), 3)

    def install(self) -> GcPauses:
        if self._callback not in gc.callbacks:
            gc.callbacks.append(self._callback)
        return self

    def uninstall(self) -> None:
        if self._callback in gc.callbacks:
            gc.callbacks.remove(self._callback)

    def stats(self) -> dict[str, Any]:
        """Per generation: collections, max and p99 pause (ms); the frozen objects' count."""
        out: dict[str, Any] = {"frozen_objects": gc.get_freeze_count()}
        for g in range(3):
            p = sorted(self.pauses_ms[g])
            out[f"gen{g}"] = {
                "collections": self.counts[g],
                "pause_ms_max": round(self.max_ms[g], 3),
                "pause_ms_p99": round(p[min(len(p) - 1, int(0.99 * len(p)))], 3) if p else None,
            }
        return out


class SlackCollector:
    """Collections run by the control thread in the slack after a tick, not wherever an
    allocation happens to trigger one (the automatic collector is disabled in the control
    process). Generation 0 when ``gc.get_count()[0]`` reaches ``threshold``, every 10th of them
    generation 1, every 10th of those generation 2 (cheap: the set-up is frozen). With less than
    ``min_slack_s`` to the next tick it waits, unless ``force_factor`` x ``threshold`` objects
    are pending (a loop that never has slack must still collect)."""

    def __init__(self, threshold: int = 700, min_slack_s: float = 0.004, force_factor: int = 20):
        self.threshold, self.min_slack_s, self.force = int(threshold), float(min_slack_s), int(force_factor)
        self._young = 0
        self.runs = [0, 0, 0]

    def __call__(self, slack_s: float) -> int | None:
        """Maybe collect; returns the generation collected, or None."""
        pending = gc.get_count()[0]
        if pending < self.threshold:
            return None
        if slack_s < self.min_slack_s and pending < self.force * self.threshold:
            return None
        self._young += 1
        gen = 0
        if self._young % 10 == 0:
            gen = 2 if self._young % 100 == 0 else 1
        gc.collect(gen)
        self.runs[gen] += 1
        return gen
