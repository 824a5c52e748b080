"""Operator token (constant-time) and the single-operator control lease.

Two secrets, two jobs:

- the **operator token** (``Authorization: Bearer``) lets a client talk to the console at all;
- the **lease secret** (``X-Lease``) is handed to one client by ``POST /api/control/acquire``
  and is what every moving or lease-changing request must carry. Status shows the holder's
  public short id and display name, never the secret (only its SHA-256 is kept).

While nobody holds the lease, a request without ``X-Lease`` is granted the shared anonymous
script lease (public id ``api``): scripts that never acquire keep working, but as soon as a
client holds the lease with a secret, anonymous moving requests get 409.

The control loop reads the lease only through ``silent_s(client_id)`` (``client_id`` = the
public id that the run was started under) and ``holder()["client_id"]`` / ``["last_seen_s_ago"]``
(the control process's LeaseMirror feed); both keep their meaning.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from vertip.core.errors import InvalidInputError
from vertip.server.errors import LeaseConflict, Unauthorized

CLIENT_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
LEASE_RE = re.compile(r"^[A-Za-z0-9_\-]{16,128}$")
ANON = "api"
LEASE_HEADER = "x-lease"


def token_ok(expected: str | None, given: str | None) -> bool:
    """Constant-time token comparison; no configured token matches nothing."""
    if not given or not expected:
        return False
    return hmac.compare_digest(expected.encode(), given.encode())


def token_from(headers: Any, query: Any, *, allow_query: bool = True) -> str | None:
    """The bearer token from ``Authorization``, else the ``token`` query parameter when ``allow_query``; None if
    neither."""
    auth = headers.get("authorization") or ""
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return query.get("token") if allow_query else None


def _digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


def lease_of(headers: Any) -> str | None:
    """The ``X-Lease`` header (None when absent); a malformed one is a 422 naming the header."""
    s = headers.get(LEASE_HEADER)
    if s is None or s == "":
        return None
    if not LEASE_RE.match(s):
        e = InvalidInputError("X-Lease must be the lease secret returned by POST /api/control/acquire")
        e.field = "X-Lease"
        raise e
    return s


@dataclass
class Holder:
    """The current control lease holder: public id, kind, display name, secret digest and when it was last seen
    (monotonic s)."""

    client_id: str  # public short id, e.g. "browser-3fa2c1" (shown in status; runs are bound to it)
    kind: str  # what the client said it is ("browser", "cli", ...)
    name: str  # display name, distinct per holder: "<name> (<client_id>)"
    digest: bytes | None  # SHA-256 of the lease secret; None for the anonymous script lease
    since_wall: float
    last_seen: float
    uses: int = 0  # anonymous lease: requests that acted under it (a refused first one withdraws it)


class Lease:
    """One operator holds control at a time; it lapses after ``lease_s`` of silence."""

    def __init__(self, lease_s: float, clock: Callable[[], float] = time.monotonic):
        self.lease_s = lease_s
        self.clock = clock
        self._lock = threading.Lock()
        self._holder: Holder | None = None

    # ------------------------------------------------------------ inside the lock
    def _current(self) -> Holder | None:
        h = self._holder
        if h is not None and self.clock() - h.last_seen > self.lease_s:
            self._holder = h = None
        return h

    @staticmethod
    def _matches(h: Holder, secret: str | None) -> bool:
        if h.digest is None:
            return secret is None
        return secret is not None and hmac.compare_digest(h.digest, _digest(secret))

    def _conflict(self, h: Holder | None, why: str = "") -> LeaseConflict:
        if h is None:
            return LeaseConflict(
                f"{why or 'this lease is no longer valid'}: nobody holds control now; "
                "POST /api/control/acquire to take it",
                None,
            )
        msg = (
            f"control is held by {h.name!r}; ask them to release it, or wait until their lease lapses "
            f"({self.lease_s:g} s without heartbeat)"
        )
        return LeaseConflict(f"{why}: {msg}" if why else msg, self._describe(h))

    def _describe(self, h: Holder) -> dict[str, Any]:
        return {
            "client_id": h.client_id,
            "name": h.name,
            "kind": h.kind,
            "since_utc": h.since_wall,
            "last_seen_s_ago": round(self.clock() - h.last_seen, 3),
        }

    # ------------------------------------------------------------ public
    def holder(self) -> dict[str, Any] | None:
        """Public view (no secret): client_id (public short id), name, kind, since_utc, last_seen_s_ago."""
        with self._lock:
            h = self._current()
            return None if h is None else self._describe(h)

    def acquire(
        self, kind: str = "client", name: str = "", secret: str | None = None
    ) -> tuple[dict[str, Any], str | None]:
        """Take the lease (returns the public holder and the new secret), or renew it with
        ``secret`` (returns None as the secret: the caller keeps its own)."""
        with self._lock:
            h = self._current()
            now = self.clock()
            if h is not None:
                if h.digest is None or not self._matches(h, secret):
                    raise self._conflict(h)
                h.last_seen = now
                return self._describe(h), None
            # free (a stale secret from before a lapse also lands here): a fresh lease and secret
            new = secrets.token_urlsafe(24)
            kind = kind if CLIENT_ID_RE.match(kind or "") else "client"
            cid = f"{kind[:24]}-{secrets.token_hex(3)}"
            label = (name or kind).strip()[:64] or kind
            self._holder = Holder(cid, kind, f"{label} ({cid})", _digest(new), time.time(), now)
            return self._describe(self._holder), new

    def release(self, secret: str | None) -> None:
        """Give control back. Raises LeaseConflict (409) when ``secret`` is not the holder's; nothing held is a
        no-op."""
        with self._lock:
            h = self._current()
            if h is None:
                return
            if not self._matches(h, secret):
                raise self._conflict(h, "release needs the holder's X-Lease")
            self._holder = None

    def heartbeat(self, secret: str | None) -> bool:
        """Renew the lease when ``secret`` is the holder's; never grants or renews anything else.
        The anonymous script lease (no secret: any token holder acts under it anyway) is renewed by
        a heartbeat without X-Lease, so a script's motion can live on its heartbeat (dead-man)."""
        with self._lock:
            h = self._current()
            if h is not None and self._matches(h, secret):
                h.last_seen = self.clock()
                return True
            return False

    def is_holder(self, secret: str | None) -> bool:
        """Would ``require(secret)`` pass (without granting or renewing anything)?"""
        with self._lock:
            h = self._current()
            return secret is None if h is None else self._matches(h, secret)

    def require(self, secret: str | None) -> str:
        """Allow a moving request; returns the public id it acts under. The holder's secret
        passes (and renews); with no holder, a request without a secret gets the anonymous
        script lease; everything else is a LeaseConflict (409)."""
        return self.require_granting(secret)[0]

    def require_granting(self, secret: str | None) -> tuple[str, Holder | None]:
        """``require``, and the anonymous lease when this very call granted it (else None): the
        caller hands it to ``withdraw`` if the request is then refused."""
        with self._lock:
            h = self._current()
            now = self.clock()
            if h is None:
                if secret is not None:
                    raise self._conflict(None, "X-Lease is not a current lease (it lapsed or was released)")
                self._holder = h = Holder(ANON, "script", f"anonymous script ({ANON})", None, time.time(), now, 1)
                return h.client_id, h
            if not self._matches(h, secret):
                why = "this request needs the holder's X-Lease" if secret is None else "X-Lease is not the holder's"
                raise self._conflict(h, why)
            h.last_seen = now
            h.uses += 1
            return h.client_id, None

    def withdraw(self, granted: Holder) -> bool:
        """Undo the anonymous lease a refused request was granted on its way (a refused request
        grants nothing: an operator's acquire is not locked out for ``lease_s`` by a script's 422),
        unless another request has acted under it since (then it is that request's)."""
        with self._lock:
            if self._holder is granted and granted.uses <= 1:
                self._holder = None
                return True
            return False

    def silent_s(self, client_id: str) -> float:
        """Seconds since ``client_id`` (a public id) was last heard of; inf if it does not hold the lease."""
        with self._lock:
            h = self._holder
            if h is None or h.client_id != client_id:
                return float("inf")
            return self.clock() - h.last_seen


class RefusedRequestsGrantNothing:
    """Pure ASGI middleware: a request answered 4xx/5xx (or failing) gives back the anonymous lease
    it was granted on its way (``take_control`` leaves it in ``scope["state"]["lease_grant"]``):
    handlers check the lease first and the request's meaning after, so a 422 must not keep it."""

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope.get("type") != "http":
            return await self.app(scope, receive, send)
        state = scope.setdefault("state", {})  # the same dict the handler's request.state writes to

        def refused() -> None:
            granted = state.pop("lease_grant", None)
            if granted is not None:
                scope["app"].state.ctx.lease.withdraw(granted)

        async def watch(msg):
            if msg["type"] == "http.response.start" and msg["status"] >= 400:
                refused()
            await send(msg)

        try:
            await self.app(scope, receive, watch)
        except BaseException:
            refused()
            raise


def check_token(expected: str | None, request_headers: Any, query: Any) -> None:
    """REST: the token travels in the Authorization header only (a URL is logged, cached, shared)."""
    if token_ok(expected, token_from(request_headers, query, allow_query=False)):
        return
    if query.get("token") is not None:
        raise Unauthorized(
            "the token in the URL (?token=) is accepted only for the page load and the WebSocket "
            "upgrade; send 'Authorization: Bearer <token>'"
        )
    raise Unauthorized(
        "missing or wrong operator token: send 'Authorization: Bearer <token>' "
        "(the token is in the URL printed by `vertip serve`)"
    )
