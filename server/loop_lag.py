"""How late the API process's event loop runs its callbacks (it serves every viewer's telemetry).

A viewer at 30 Hz loses a slot (newest wins) whenever the event loop cannot hand its socket a
tick for longer than a period. This probe wakes every ``interval_s`` and records how late it
woke; stalls longer than ``stall_ms`` are kept with their time and the request paths that were
being served then, so a bench or an operator can see what held the loop.

The clock is injected; ``observe`` is the pure part (tested with a manual clock).
"""

from __future__ import annotations

import asyncio
import collections
import time
from collections.abc import Callable
from typing import Any

from vertip.server.rolling_stats import CachedPercentiles

STALL_MS = 25.0  # a 30 Hz viewer's slot is 33 ms: a stall this long risks it


class LoopLag:
    """Lateness of event-loop wake-ups (ms): percentiles, the worst, and the recent stalls."""

    def __init__(
        self, interval_s: float = 0.005, stall_ms: float = STALL_MS, clock: Callable[[], float] = time.monotonic
    ):
        self.interval_s, self.stall_ms, self.clock = float(interval_s), float(stall_ms), clock
        self.lag_ms: collections.deque[float] = collections.deque(maxlen=6000)
        self._pct = CachedPercentiles(self.lag_ms)
        self.stalls: collections.deque[dict[str, Any]] = collections.deque(maxlen=20)
        self.n_stalls = 0
        self.max_ms = 0.0
        self.in_flight: collections.Counter[str] = collections.Counter()  # request paths being served
        self._task: asyncio.Task | None = None
        self.gc: Any = None  # server/gc_pauses.GcPauses of this process, when installed

    def observe(self, due_s: float, woke_s: float) -> float:
        """Record a wake-up that was due at ``due_s`` and happened at ``woke_s``; returns the lag (ms)."""
        lag = max(0.0, (woke_s - due_s) * 1e3)
        self.lag_ms.append(lag)
        self.max_ms = max(self.max_ms, lag)
        if lag >= self.stall_ms:
            self.n_stalls += 1
            stall: dict[str, Any] = {"at_s": round(woke_s, 3), "lag_ms": round(lag, 1)}
            stall["serving"] = sorted(self.in_flight)
            if self.gc is not None:  # the collector's share of it
                stall["gc_ms"] = self.gc.paused_ms_between(due_s - 0.001, woke_s + 0.001)
            self.stalls.append(stall)
        return lag

    async def _run(self) -> None:
        while True:
            due = self.clock() + self.interval_s
            await asyncio.sleep(self.interval_s)
            self.observe(due, self.clock())

    def start(self) -> None:
        """Start probing on the running event loop (idempotent)."""
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="vertip-loop-lag")

    def stop(self) -> None:
        """Stop probing."""
        if self._task is not None:
            self._task.cancel()
            self._task = None

    def stats(self) -> dict[str, Any]:
        """Lag p50/p99/max (ms), stalls (count and the last few with what was being served)."""
        return {
            "lag_ms_p50": self._pct.get(50.0),
            "lag_ms_p99": self._pct.get(99.0),
            "lag_ms_max": round(self.max_ms, 2),
            "stall_ms": self.stall_ms,
            "stalls": self.n_stalls,
            "recent_stalls": list(self.stalls),
            "gc": None if self.gc is None else self.gc.stats(),
        }


class InFlightMiddleware:
    """Pure ASGI middleware: counts the HTTP paths being served, for the stall records."""

    def __init__(self, app: Any, lag: LoopLag):
        self.app, self.lag = app, lag

    async def __call__(self, scope, receive, send):
        if scope.get("type") != "http":
            return await self.app(scope, receive, send)
        path = str(scope.get("path", ""))
        self.lag.in_flight[path] += 1
        try:
            return await self.app(scope, receive, send)
        finally:
            self.lag.in_flight[path] -= 1
            if self.lag.in_flight[path] <= 0:
                del self.lag.in_flight[path]
