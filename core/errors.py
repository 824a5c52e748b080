"""One small error hierarchy for the whole stack; the API maps it to HTTP codes in one place."""
from __future__ import annotations


class VertipError(Exception):
    """Base of every error Vertip raises on purpose."""


class InvalidInputError(VertipError, ValueError):
    """An argument is malformed: wrong shape, NaN, out of its documented domain (HTTP 422)."""


class ConfigError(VertipError, ValueError):
    """A configuration file or object is invalid: unknown key, duplicate id, non-finite value."""


class LimitError(VertipError):
    """A command would leave the configured limits and was refused (not clamped)."""


class UnreachableError(VertipError):
    """A target lies outside the reachable workspace and projection was not allowed."""


class DeviceError(VertipError):
    """A device reported a fault (servo hardware error, GRBL alarm, camera failure)."""


class CommunicationError(DeviceError):
    """A device did not answer, answered garbage, or its port vanished."""


class StaleDataError(VertipError):
    """A measurement is older than its allowed age."""
