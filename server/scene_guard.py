"""Access control for viser's scene port, which has none of its own.

viser serves its client page and its WebSocket on one port to anyone who asks, so any local web
page could read the live pose cross-origin, and a rebinding DNS name could reach it. The guard
wraps viser's ``process_request`` (a hook of the ``websockets`` server viser runs):

- every request must name a loopback ``Host`` (DNS rebinding);
- every path must start with ``/s/<secret>``: the secret travels only in the scene URL, which the
  console hands out behind its token (status, telemetry hello) and prints at start-up;
- a WebSocket upgrade must also come from the scene's own page (``Origin`` on a loopback name).

viser's client connects its WebSocket to its page's URL without the query, so the secret in the
path reaches the WebSocket too. The prefix is stripped before viser's own file server sees it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hmac
import http
import secrets
from collections.abc import Callable, Iterator
from typing import Any
from urllib.parse import urlsplit

from vertip.server.hosts import LOOPBACK_NAMES, host_name

LOOPBACK = frozenset(LOOPBACK_NAMES)
PREFIX = "/s/"


def new_secret() -> str:
    """A random URL-safe secret (18 bytes) for the 3-D scene."""
    return secrets.token_urlsafe(18)


def _origin_name(value: str | None) -> str | None:
    if not value:
        return None
    try:
        netloc = urlsplit(value.strip()).netloc
    except ValueError:
        return None
    return host_name(netloc) if netloc else None


def check(
    path: str, headers: Any, secret: str, *, websocket: bool, allowed: frozenset[str] = LOOPBACK
) -> tuple[str | None, str]:
    """``(refusal or None, path without the secret prefix)`` for one request to the scene port."""
    if host_name(headers.get("Host") or "") not in allowed:
        return "the 3-D scene answers only on this machine's loopback names", path
    head = PREFIX + secret
    given = path.split("?", 1)[0]
    if not (given == head or given.startswith(head + "/")) or not hmac.compare_digest(given[: len(head)], head):
        return "open the 3-D scene from the console (its URL carries the scene key)", path
    if websocket and _origin_name(headers.get("Origin")) not in allowed:
        return "the 3-D scene's WebSocket accepts only its own page", path
    rest = path[len(head) :] or "/"
    return None, rest if rest.startswith("/") else "/" + rest


def guard(original: Callable | None, secret: str, allowed: frozenset[str] = LOOPBACK) -> Callable:
    """A ``process_request`` for ``websockets.asyncio.server.serve`` wrapping viser's own."""

    def process_request(connection: Any, request: Any) -> Any:
        is_ws = (request.headers.get("Upgrade") or "").lower() == "websocket"
        refusal, rest = check(request.path, request.headers, secret, websocket=is_ws, allowed=allowed)
        if refusal is not None:
            return connection.respond(http.HTTPStatus.FORBIDDEN, refusal + "\n")
        if is_ws or original is None:
            return None
        return original(connection, dataclasses.replace(request, path=rest))

    return process_request


@contextlib.contextmanager
def guarded_serve(secret: str, allowed: frozenset[str] = LOOPBACK) -> Iterator[None]:
    """While a ``viser.ViserServer`` is constructed (it has started serving when its constructor
    returns), its ``websockets`` server gets the guard; restored afterwards."""
    import websockets.asyncio.server as wss

    serve = wss.serve

    def guarded(*args: Any, process_request: Callable | None = None, **kw: Any) -> Any:
        return serve(*args, process_request=guard(process_request, secret, allowed), **kw)

    # `serve` is a class in websockets; the module attribute is swapped for a function that
    # builds one, which the type checker cannot express as an assignment to a type.
    setattr(wss, "serve", guarded)  # noqa: B010
    try:
        yield
    finally:
        setattr(wss, "serve", serve)  # noqa: B010
