"""One small error hierarchy for the whole stack; the API maps it to HTTP codes in one place."""

from __future__ import annotations


class VertipError(Exception):
    """Base of every error Vertip raises on purpose.

    ``field`` names the request field an error is about when it reaches the HTTP API (the 422
    body's ``field``); None until the API layer sets it.
    """

    field: str | None = None


class InvalidInputError(VertipError, ValueError):
    """An argument is malformed: wrong shape, NaN, out of its documented domain (HTTP 422)."""


class ConfigError(VertipError, ValueError):
    """A configuration file or object is invalid: unknown key, duplicate id, out-of-range value.

    Raised by :mod:`vertip.core.validation` with ``key`` (the setting, dotted), ``value`` (what was
    given) and ``allowed`` (the accepted range or set, in words); the message names all three.
    Errors about a whole file (unreadable, wrong version) carry only the message.
    """

    def __init__(
        self, message: str | None = None, *, key: str | None = None, value: object = None, allowed: str | None = None
    ) -> None:
        if message is None:
            message = f"{key} must be {allowed}, got {value!r}"
        super().__init__(message)
        self.key = key
        self.value = value
        self.allowed = allowed


class LimitError(VertipError):
    """A command would leave the configured limits and was refused (not clamped)."""


class UnreachableError(VertipError):
    """Targets lie outside the reachable workspace and projection was not allowed.

    ``indices`` are the offending targets' indices into the input array (tuples, one per
    target); ``points_mm`` their (x, y, z) in the RCM frame, mm.
    """

    def __init__(
        self,
        message: str,
        *,
        indices: tuple[tuple[int, ...], ...] = (),
        points_mm: tuple[tuple[float, float, float], ...] = (),
    ) -> None:
        super().__init__(message)
        self.indices = indices
        self.points_mm = points_mm


class DeviceError(VertipError):
    """A device reported a fault (servo hardware error, GRBL alarm, camera failure)."""


class DeviceAlarm(DeviceError):
    """A device locked itself on an alarm (GRBL ``ALARM:N``): reset it, then home. Shown as that
    device's alarm, whichever call meets it first (a move or a status read)."""


class CommunicationError(DeviceError):
    """A device did not answer, answered garbage, or its port vanished."""


class StaleDataError(VertipError):
    """A measurement is older than its allowed age."""
