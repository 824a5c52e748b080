"""Fan-out of per-tick telemetry to WebSocket clients (event-loop side, never blocks the loop).

Each client has a small bounded queue; a slow client loses its oldest messages instead of
growing memory or delaying anyone else.
"""
from __future__ import annotations

import asyncio
from typing import Any


class Hub:
    def __init__(self, queue_size: int = 8):
        self.queue_size = queue_size
        self.clients: set[asyncio.Queue] = set()
        self.dropped = 0
        self.sent = 0

    def subscribe(self) -> asyncio.Queue:
        q: asyncio.Queue = asyncio.Queue(self.queue_size)
        self.clients.add(q)
        return q

    def unsubscribe(self, q: asyncio.Queue) -> None:
        self.clients.discard(q)

    def publish(self, text: str, _tick: Any = None) -> None:
        for q in list(self.clients):
            if q.full():
                try:
                    q.get_nowait()
                    self.dropped += 1
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(text)
            self.sent += 1
