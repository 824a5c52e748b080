"""One way to validate a frozen configuration: every bad value is a :class:`ConfigError` naming the key.

Each ``__post_init__`` in ``core/`` and ``drivers/`` calls :func:`check` per field (and
:func:`require` for relations between fields, :func:`reject_unknown_keys` for tables read from
files), so a mistake always reads ``"<key> must be <allowed>, got <value>"`` and carries
``key``, ``value`` and ``allowed`` as attributes.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Collection, Iterable, Mapping
from typing import Any, TypeVar

from .errors import ConfigError

T = TypeVar("T")


def _interval(ge: float | None, gt: float | None, le: float | None, lt: float | None) -> str:
    lo = f"[{ge:g}" if ge is not None else f"({gt:g}" if gt is not None else "(-inf"
    hi = f"{le:g}]" if le is not None else f"{lt:g})" if lt is not None else "inf)"
    return f"in {lo}, {hi}"


def check(
    key: str,
    value: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    integer: bool = False,
) -> float:
    """``value`` as a finite number (an ``int`` when ``integer``) within the given bounds.

    ``ge``/``gt`` are the inclusive/exclusive lower bound, ``le``/``lt`` the upper one, in the
    key's own units. Raises ``ConfigError(key=key, value=value, allowed="in [lo, hi)")``
    (``"a finite number ..."`` / ``"an integer ..."`` when the type is wrong).
    """
    bounds = _interval(ge, gt, le, lt)
    kind = "an integer" if integer else "a finite number"
    allowed = kind if bounds == "in (-inf, inf)" else f"{kind} {bounds}"
    if isinstance(value, bool) or not isinstance(value, numbers.Integral if integer else numbers.Real):
        raise ConfigError(key=key, value=value, allowed=allowed)
    v = float(value)
    if (
        not math.isfinite(v)
        or (ge is not None and v < ge)
        or (gt is not None and v <= gt)
        or (le is not None and v > le)
        or (lt is not None and v >= lt)
    ):
        raise ConfigError(key=key, value=value, allowed=allowed)
    return int(value) if integer else v  # type: ignore[call-overload]  # Integral checked above


def check_each(key: str, values: Iterable[Any], **bounds: Any) -> tuple[float, ...]:
    """:func:`check` on every item of a sequence, keyed ``key[i]``; returns the checked tuple."""
    return tuple(check(f"{key}[{i}]", v, **bounds) for i, v in enumerate(values))


def check_choice(key: str, value: T, choices: Collection[T]) -> T:
    """``value`` if it is one of ``choices``, else ``ConfigError`` listing them."""
    if value not in choices:
        shown = sorted(choices, key=repr) if not isinstance(choices, (list, tuple)) else list(choices)
        raise ConfigError(key=key, value=value, allowed=f"one of {shown}")
    return value


def require(ok: bool, key: str, value: Any, allowed: str) -> None:
    """A relation between fields (``slide_max_mm > slide_min_mm``): ``ConfigError`` unless ``ok``."""
    if not ok:
        raise ConfigError(key=key, value=value, allowed=allowed)


def reject_unknown_keys(where: str, data: Mapping[str, Any], known: Collection[str]) -> None:
    """``ConfigError`` naming every key of ``data`` not in ``known`` (and the allowed ones)."""
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ConfigError(
            f"{where}: unknown key(s) {unknown}; allowed: {sorted(known)}",
            key=f"{where}.{unknown[0]}" if where else unknown[0],
            value=unknown,
            allowed=f"one of {sorted(known)}",
        )
