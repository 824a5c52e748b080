"""Fan-out of per-tick telemetry to WebSocket clients (event-loop side, never blocks the loop).

Each client has a small bounded queue; a slow client loses its oldest messages instead of
growing memory or delaying anyone else.
"""
from __future__ import annotations

import asyncio
import collections
import time
from typing import Any

from vertip.core.metrics import percentile


class Hub:
    def __init__(self, queue_size: int = 8):
        self.queue_size = queue_size
        self.clients: set[asyncio.Queue] = set()
        self.dropped = 0
        self.sent = 0
        # tick start (wall_s) -> message handed to a client's socket, ms: what this server adds
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=4000)

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self.queue_size)
        self.clients.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self.clients.discard(q)

    def publish(self, text: str, tick: Any = None) -> None:
        wall_s = tick.get("wall_s") if isinstance(tick, dict) else None
        item = (text, wall_s)
        for q in list(self.clients):
            if q.full():
                try:
                    q.get_nowait()
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(item)
            self.sent += 1

    def delivered(self, wall_s: float | None) -> None:
        """A client's socket took a message of the tick that started at ``wall_s``."""
        if wall_s is not None:
            self.latency_ms.append((time.time() - wall_s) * 1e3)

    def stats(self) -> dict[str, Any]:
        lat = list(self.latency_ms)
        pct = lambda q: percentile(lat, q, 3)
        return {"clients": len(self.clients), "sent": self.sent, "dropped": self.dropped,
                "server_latency_ms_p50": pct(50), "server_latency_ms_p99": pct(99)}
