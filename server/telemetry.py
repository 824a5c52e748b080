"""Fan-out of per-tick telemetry to WebSocket clients (event-loop side, never blocks the loop).

Each client is a ``ClientStream`` (server/telemetry_rate.py): its own rate, decimated on the
ticks' loop time, and one newest-wins slot, so a slow client never grows a queue or delays anyone
else; ticks carrying events always reach it. Each client also has a secret ``stream_id`` (sent
only to it, in its hello message): a viewer's replay is published to that one stream
(``publish_to``), so nobody else's live view ever carries its ticks.
"""

from __future__ import annotations

import collections
import secrets
import time
from typing import Any

from vertip.server.rolling_stats import CachedPercentiles
from vertip.server.telemetry_rate import DEFAULT_RATE_HZ, ClientStream

MAX_CLIENTS = 32


class Hub:
    """Fans loop ticks out to telemetry WebSocket clients, each at its own rate; newest tick wins when a client is
    slow."""

    def __init__(
        self, queue_size: int = 8, max_clients: int = MAX_CLIENTS, *, default_rate_hz: float = DEFAULT_RATE_HZ
    ):
        self.queue_size = queue_size  # kept for callers; a client holds one tick (+ events) now
        self.max_clients = max_clients
        self.default_rate_hz = float(default_rate_hz)
        self.clients: set[ClientStream] = set()
        self.streams: dict[str, ClientStream] = {}
        self.dropped = 0  # due at a client's rate but replaced before its socket took it (newest wins)
        self.max_pending_seen = 0  # high-water of one client's pending ticks, over departed clients too
        self.sent = 0
        # tick start (wall_s) -> message handed to a client's socket, ms: what this server adds
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=4000)
        self._latency_pct = CachedPercentiles(self.latency_ms)  # status polls: at most every 0.25 s

    def full(self) -> bool:
        """Whether ``max_clients`` are connected."""
        return len(self.clients) >= self.max_clients

    def subscribe(self, rate_hz: float | None = None) -> ClientStream:
        """A new client stream at ``rate_hz`` (Hz; default rate when None), with a fresh ``stream_id``."""
        q = ClientStream(self.default_rate_hz if rate_hz is None else rate_hz)
        q.stream_id = secrets.token_urlsafe(12)
        self.clients.add(q)
        self.streams[q.stream_id] = q
        return q

    def unsubscribe(self, q: ClientStream) -> None:
        """Remove a client stream, keeping its drop and backlog counts in the totals."""
        self.clients.discard(q)
        self.streams.pop(q.stream_id, None)
        self.dropped += q.stats.dropped
        self.max_pending_seen = max(self.max_pending_seen, q.stats.max_pending)

    def publish(self, text: str, tick: Any = None) -> None:
        """To every client at its rate (the live stream, and a lease holder's shared replay)."""
        d = tick if isinstance(tick, dict) else {}
        wall_s, t_s, ev = d.get("wall_s"), d.get("t_s"), bool(d.get("events"))
        for q in list(self.clients):
            if q.offer(text, wall_s=wall_s, t_s=t_s, has_events=ev):
                self.sent += 1

    def publish_to(self, stream_id: str, text: str) -> bool:
        """To one client only (its own replay); False when that stream is gone."""
        q = self.streams.get(stream_id)
        if q is None:
            return False
        q.offer(text)
        self.sent += 1
        return True

    def has_stream(self, stream_id: str) -> bool:
        """Whether a client with this ``stream_id`` is connected."""
        return stream_id in self.streams

    def delivered(self, wall_s: float | None) -> None:
        """A client's socket took a message of the tick that started at ``wall_s``."""
        if wall_s is not None:
            self.latency_ms.append((time.time() - wall_s) * 1e3)

    def stats(self) -> dict[str, Any]:
        """Clients, ticks sent and dropped, client rates (Hz), backlog high-water, server latency p50/p99 (ms)."""
        pct = self._latency_pct.get
        per = [q.info() for q in self.clients]
        return {
            "clients": len(self.clients),
            "sent": self.sent,
            "dropped": self.dropped + sum(c["dropped"] for c in per),
            "client_rates_hz": sorted({c["rate_hz"] for c in per}),
            "max_pending": max([self.max_pending_seen, *(c["max_pending"] for c in per)]),
            "server_latency_ms_p50": pct(50.0),
            "server_latency_ms_p99": pct(99.0),
        }
