"""Arrival order of requests: stamped when the server receives them, not when a handler submits.

A handler may await before it submits (validation, planning), so two requests can reach the loop
in the other order than they reached the server. The ASGI middleware stamps every HTTP/WebSocket
request with a process-wide increasing number (a context variable the handler's task inherits);
``submit`` carries it to the loop, which applies requests in that order and lets an abort end
everything that arrived before it.
"""

from __future__ import annotations

import itertools
import threading
from contextvars import ContextVar
from typing import Any

_counter = itertools.count(1)
_lock = threading.Lock()
ARRIVAL: ContextVar[int | None] = ContextVar("vertip_arrival", default=None)


def next_arrival() -> int:
    """A fresh arrival number (increasing, thread-safe)."""
    with _lock:
        return next(_counter)


def current_arrival() -> int:
    """The arrival number of the request being served, or a fresh one (callers outside HTTP)."""
    v = ARRIVAL.get()
    return v if v is not None else next_arrival()


class ArrivalMiddleware:
    """Pure ASGI middleware (no buffering): stamps the request before anything else runs."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope.get("type") not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        token = ARRIVAL.set(next_arrival())
        try:
            return await self.app(scope, receive, send)
        finally:
            ARRIVAL.reset(token)
