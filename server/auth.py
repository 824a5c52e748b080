"""Operator token (constant-time) and the single-operator control lease."""
from __future__ import annotations

import hmac
import re
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from fastapi import Request

from vertip.core.errors import InvalidInputError
from vertip.server.errors import LeaseConflict, Unauthorized

CLIENT_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
ANON = "api"


def token_ok(expected: str, given: str | None) -> bool:
    if not given:
        return False
    return hmac.compare_digest(expected.encode(), given.encode())


def token_from(headers: Any, query: Any) -> str | None:
    auth = headers.get("authorization") or ""
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("token")


def client_id_of(request: Request) -> str:
    cid = request.headers.get("x-client-id")
    if cid is None:
        return ANON
    if not CLIENT_ID_RE.match(cid):
        raise InvalidInputError("X-Client-Id must be 1-64 characters of [A-Za-z0-9_.-]")
    return cid


@dataclass
class Holder:
    client_id: str
    name: str
    since_wall: float
    last_seen: float


class Lease:
    """One operator holds control at a time; it lapses after ``lease_s`` of silence."""

    def __init__(self, lease_s: float, clock: Callable[[], float] = time.monotonic):
        self.lease_s = lease_s
        self.clock = clock
        self._lock = threading.Lock()
        self._holder: Holder | None = None

    def _lapsed(self) -> bool:
        h = self._holder
        return h is not None and self.clock() - h.last_seen > self.lease_s

    def holder(self) -> dict[str, Any] | None:
        with self._lock:
            if self._lapsed():
                self._holder = None
            h = self._holder
            if h is None:
                return None
            return {"client_id": h.client_id, "name": h.name, "since_utc": h.since_wall,
                    "last_seen_s_ago": round(self.clock() - h.last_seen, 3)}

    def acquire(self, client_id: str, name: str = "") -> dict[str, Any]:
        with self._lock:
            if self._lapsed():
                self._holder = None
            h = self._holder
            if h is not None and h.client_id != client_id:
                raise LeaseConflict(self._conflict_msg(h), self._describe(h))
            now = self.clock()
            if h is None:
                self._holder = Holder(client_id, name or client_id, time.time(), now)
            else:
                h.last_seen = now
                h.name = name or h.name
            return self._describe(self._holder)

    def release(self, client_id: str) -> None:
        with self._lock:
            h = self._holder
            if h is not None and h.client_id != client_id and not self._lapsed():
                raise LeaseConflict(self._conflict_msg(h), self._describe(h))
            self._holder = None

    def heartbeat(self, client_id: str) -> bool:
        with self._lock:
            h = self._holder
            if h is not None and h.client_id == client_id and not self._lapsed():
                h.last_seen = self.clock()
                return True
            return False

    def require(self, client_id: str) -> None:
        """Allow a mutating request: the holder passes; with no holder, grant it implicitly."""
        with self._lock:
            if self._lapsed():
                self._holder = None
            h = self._holder
            if h is None:
                self._holder = Holder(client_id, client_id, time.time(), self.clock())
                return
            if h.client_id != client_id:
                raise LeaseConflict(self._conflict_msg(h), self._describe(h))
            h.last_seen = self.clock()

    def silent_s(self, client_id: str) -> float:
        with self._lock:
            h = self._holder
            if h is None or h.client_id != client_id:
                return float("inf")
            return self.clock() - h.last_seen

    def _describe(self, h: Holder) -> dict[str, Any]:
        return {"client_id": h.client_id, "name": h.name, "since_utc": h.since_wall,
                "last_seen_s_ago": round(self.clock() - h.last_seen, 3)}

    def _conflict_msg(self, h: Holder) -> str:
        return (f"control is held by {h.name!r} (client {h.client_id}); ask them to release it, or wait until "
                f"their lease lapses ({self.lease_s:.0f} s without heartbeat)")


def check_token(expected: str, request_headers: Any, query: Any) -> None:
    if not token_ok(expected, token_from(request_headers, query)):
        raise Unauthorized("missing or wrong operator token: send 'Authorization: Bearer <token>' "
                           "(the token is in the URL printed by `vertip serve`)")
