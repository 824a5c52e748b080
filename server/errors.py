"""Server-side errors and the one place that maps every typed error to an HTTP answer."""

from __future__ import annotations

import json
import math
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from vertip.core.errors import (
    CommunicationError,
    ConfigError,
    DeviceError,
    InvalidInputError,
    LimitError,
    StaleDataError,
    UnreachableError,
    VertipError,
)


class StateConflict(VertipError):
    """A request is illegal in the current operating state (HTTP 409)."""

    def __init__(self, message: str, *, state: str, needed: tuple[str, ...] = ()):
        super().__init__(message)
        self.state, self.needed = state, tuple(needed)


class LeaseConflict(VertipError):
    """Another operator holds control (HTTP 409)."""

    def __init__(self, message: str, holder: dict[str, Any] | None):
        super().__init__(message)
        self.holder = holder


class NotFound(VertipError):
    """An id that does not exist (HTTP 404)."""


class Unauthorized(VertipError):
    """Missing or wrong operator token (HTTP 401)."""


class Forbidden(VertipError):
    """A request from a foreign origin or to a host name this console does not answer to (HTTP 403)."""


class PayloadTooLarge(VertipError):
    """Body over the configured cap (HTTP 413)."""


class UnsupportedMedia(VertipError):
    """Upload is not an image (HTTP 415)."""


def field_error(message: str, field: str, cls: type[VertipError] = InvalidInputError) -> VertipError:
    """A 422 (or ``cls``) that names the request field it is about."""
    e = cls(message)
    e.field = field
    return e


_STATUS: list[tuple[type, int, str]] = [
    (Unauthorized, 401, "unauthorized"),
    (Forbidden, 403, "forbidden"),
    (StateConflict, 409, "conflict"),
    (LeaseConflict, 409, "conflict"),
    (NotFound, 404, "not_found"),
    (PayloadTooLarge, 413, "too_large"),
    (UnsupportedMedia, 415, "unsupported_media"),
    (UnreachableError, 422, "unreachable"),
    (LimitError, 422, "limit"),
    (InvalidInputError, 422, "invalid_input"),
    (ConfigError, 422, "invalid_config"),
    (StaleDataError, 503, "stale_data"),
    (CommunicationError, 503, "communication"),
    (DeviceError, 503, "device"),
    (VertipError, 500, "error"),
]


def error_body(exc: Exception) -> tuple[int, dict[str, Any]]:
    """HTTP status and JSON body (``error``, ``detail``, ``field``; state/holder for 409s) for an exception; 500
    ``internal`` for any unmapped one."""
    for cls, code, kind in _STATUS:
        if isinstance(exc, cls):
            body: dict[str, Any] = {"error": kind, "detail": str(exc), "field": getattr(exc, "field", None)}
            if code == 422 and body["field"] is None:
                body["field"] = "body"  # a 422 always names a field; "body" when the whole request is at fault
            if isinstance(exc, StateConflict):
                body.update(state=exc.state, needed=list(exc.needed))
            if isinstance(exc, LeaseConflict):
                body["holder"] = exc.holder
            return code, body
    return 500, {"error": "internal", "detail": f"{type(exc).__name__}: {exc}", "field": None}


def _finite_or_none(o: Any) -> Any:
    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _finite_or_none(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_finite_or_none(v) for v in o]
    return o


class SafeJSONResponse(JSONResponse):
    """JSON that never fails on a NaN/inf (a lost marker's Θ, an empty statistic): they become null."""

    def render(self, content: Any) -> bytes:
        """Strict compact JSON; NaN/inf become null rather than failing the response."""
        try:
            return json.dumps(content, ensure_ascii=False, allow_nan=False, separators=(",", ":")).encode("utf-8")
        except ValueError:
            return json.dumps(
                _finite_or_none(content), ensure_ascii=False, allow_nan=False, separators=(",", ":")
            ).encode("utf-8")


def _field_path(loc) -> list[str]:
    """pydantic's error location as the request's field path: ('body', 'rcm_mm', 0, 'tuple[...]', 1)
    -> ['rcm_mm', '0', '1'] (where the value came from and union-member labels left out). A key of
    the request itself is kept whatever it is called ("body", "" shown as '""')."""
    parts = list(loc)
    if parts and parts[0] in ("body", "header", "query", "path", "cookie"):
        parts = parts[1:]
    return [
        '""' if p == "" else str(p)
        for p in parts
        if not (isinstance(p, str) and p and ("[" in p or p.startswith("function-")))
    ]


def install_handlers(app: FastAPI) -> None:
    """Register the exception handlers that turn VertipError, validation errors and bugs into the JSON error shape."""

    @app.exception_handler(Exception)
    async def _internal(_: Request, exc: Exception):
        # A bug, not bad input: say so in the same JSON shape so the operator sees the reason.
        return JSONResponse(
            {"error": "internal", "detail": f"{type(exc).__name__}: {exc}", "field": None}, status_code=500
        )

    @app.exception_handler(VertipError)
    async def _vertip(_: Request, exc: VertipError):
        code, body = error_body(exc)
        headers = {"WWW-Authenticate": "Bearer"} if code == 401 else None
        return JSONResponse(body, status_code=code, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError):
        errs = exc.errors()
        first = errs[0] if errs else {}
        loc = _field_path(first.get("loc", ()))
        kind = first.get("type", "")
        if kind == "json_invalid":
            return JSONResponse(
                {
                    "error": "malformed_json",
                    "field": None,
                    "detail": f"request body is not valid JSON: {first.get('msg', '')}",
                },
                status_code=400,
            )
        detail = "; ".join(f"{'.'.join(_field_path(e.get('loc', ()))) or 'body'}: {e.get('msg')}" for e in errs[:5])
        if not loc:  # the body itself (missing, not an object): name it so every 422 has a field
            loc = ["body"]
        return JSONResponse({"error": "invalid_input", "field": ".".join(loc), "detail": detail}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException):
        kinds = {404: "not_found", 405: "method_not_allowed", 413: "too_large", 401: "unauthorized", 403: "forbidden"}
        return JSONResponse(
            {"error": kinds.get(exc.status_code, "http"), "detail": str(exc.detail), "field": None},
            status_code=exc.status_code,
        )
