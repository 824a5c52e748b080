"""Per-viewer telemetry rate with newest-wins coalescing (used by the hub in telemetry.py).

The control loop publishes every tick (the recording keeps the full rate); each viewer gets the
rate it asked for (``?rate_hz=30`` on the WebSocket URL, or a ``{"type": "rate", "rate_hz": 30}``
message), decimated on the ticks' own loop time so the schedule does not depend on when the
event loop happens to run. A viewer holds at most ONE pending tick: a newer due tick replaces an
undelivered one (newest wins; that one is counted as dropped, since it was due at the viewer's
rate). Ticks that carry events (faults, state changes, run ends) are never decimated or
replaced, so a viewer at 5 Hz still sees every event; they queue behind a small bound.

Nothing here blocks or reads a wall clock for scheduling; a manual clock (tick ``t_s``) drives it.
"""

from __future__ import annotations

import asyncio
import collections
import math
from dataclasses import dataclass
from typing import Any

DEFAULT_RATE_HZ = 30.0  # a browser's comfortable rate; the page asks for its own
MAX_RATE_HZ = 1000.0  # "every tick" in practice (the loop runs at <= 500 Hz)
MAX_EVENT_BACKLOG = 64  # event-carrying ticks held for one slow viewer before the oldest goes
_EPS_S = 1e-6


class RateError(ValueError):
    """A viewer asked for a rate the hub cannot give (the route turns it into a 4400 close)."""


def parse_rate_hz(value: Any, default_hz: float = DEFAULT_RATE_HZ) -> float:
    """``None``/empty -> ``default_hz``; ``"max"``/``"all"`` -> every tick; else a number in (0, 1000] Hz."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return float(default_hz)
    if isinstance(value, str) and value.strip().lower() in ("max", "all", "full"):
        return MAX_RATE_HZ
    try:
        hz = float(value)
    except (TypeError, ValueError):
        raise RateError(f"rate_hz must be a number of Hz in (0, {MAX_RATE_HZ:g}] or 'max', got {value!r}") from None
    if not (math.isfinite(hz) and 0.0 < hz <= MAX_RATE_HZ):
        raise RateError(f"rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz or 'max', got {value!r}")
    return hz


@dataclass
class StreamStats:
    """Per-viewer counts: ticks due, decimated by rate, delivered, dropped, and the backlog high-water."""

    due: int = 0  # ticks that were due at this viewer's rate (or carried events)
    decimated: int = 0  # ticks skipped by the rate (not due): by design, not a loss
    delivered: int = 0  # handed to the socket
    dropped: int = 0  # due but replaced by a newer tick before the socket took it
    max_pending: int = 0  # high-water mark of the pending ticks (1 + event backlog at most)


class ClientStream:
    """One viewer's stream: rate gate + newest-wins slot. Event-loop side only (not thread-safe)."""

    def __init__(self, rate_hz: float = DEFAULT_RATE_HZ):
        self.rate_hz = parse_rate_hz(rate_hz)
        self.stats = StreamStats()
        self.stream_id = ""  # the hub's secret id for this stream, set when it subscribes
        self._next_s: float | None = None  # loop time from which the next tick is due
        self._pending: collections.deque[tuple[str, float | None, bool]] = collections.deque()
        self._ready = asyncio.Event()

    @property
    def period_s(self) -> float:
        """Seconds between this viewer's ticks (1 / ``rate_hz``)."""
        return 1.0 / self.rate_hz

    def set_rate(self, rate_hz: Any) -> float:
        """Change the viewer's rate (Hz, see ``parse_rate_hz``); returns it. Raises RateError for a bad value."""
        self.rate_hz = parse_rate_hz(rate_hz, self.rate_hz)
        self._next_s = None  # the next tick is due at once, then the new schedule
        return self.rate_hz

    def _due(self, t_s: float | None) -> bool:
        if t_s is None:  # no loop time (e.g. a replay's message): never decimated
            return True
        nxt = self._next_s
        if nxt is not None and t_s < nxt - _EPS_S:
            return False
        # next slot one period after the previous one (average rate exact even when it does not
        # divide the loop rate); after a gap longer than a period, restart from this tick
        self._next_s = t_s + self.period_s if nxt is None or t_s - nxt >= self.period_s else nxt + self.period_s
        return True

    def offer(
        self, text: str, *, wall_s: float | None = None, t_s: float | None = None, has_events: bool = False
    ) -> bool:
        """A published tick; True when it was queued for this viewer."""
        if not self._due(t_s) and not has_events:
            self.stats.decimated += 1
            return False
        self.stats.due += 1
        p = self._pending
        if p and not p[-1][2]:  # an undelivered plain tick: the newer one wins
            p.pop()
            self.stats.dropped += 1
        if has_events and sum(1 for m in p if m[2]) >= MAX_EVENT_BACKLOG:
            for i, m in enumerate(p):
                if m[2]:
                    del p[i]
                    self.stats.dropped += 1
                    break
        p.append((text, wall_s, has_events))
        self.stats.max_pending = max(self.stats.max_pending, len(p))
        self._ready.set()
        return True

    def pending(self) -> int:
        """Ticks waiting for the socket."""
        return len(self._pending)

    def take(self) -> tuple[str, float | None] | None:
        """The oldest pending message (events first, then the newest plain tick), or None."""
        if not self._pending:
            return None
        text, wall_s, _ = self._pending.popleft()
        if not self._pending:
            self._ready.clear()
        self.stats.delivered += 1
        return text, wall_s

    async def get(self) -> tuple[str, float | None]:
        """Wait for the next message: ``(text, wall_s of its tick)``."""
        while True:
            item = self.take()
            if item is not None:
                return item
            self._ready.clear()
            await self._ready.wait()

    def info(self) -> dict[str, Any]:
        """The viewer's rate (Hz) and counts, for telemetry stats."""
        s = self.stats
        return {
            "rate_hz": self.rate_hz,
            "due": s.due,
            "delivered": s.delivered,
            "dropped": s.dropped,
            "decimated": s.decimated,
            "pending": len(self._pending),
            "max_pending": s.max_pending,
        }
