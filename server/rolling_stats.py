"""Percentiles of a rolling window for status pages, recomputed at most every ``max_age_s``.

``GET /api/status`` reports p50/p99 of several 2,000-4,000-sample windows (tick arrival, outbox
wait, telemetry latency). Each ``np.percentile`` of a copied deque costs ~0.5 ms of CPU on the
target machine, six of them ~3 ms per status request; at 100 Hz the status cache (one per tick)
no longer hits, so 100 polls/s took a third of a core from the API process and its telemetry
(status p50 1.3 s in ``bench loop``). A window that gains ~100 samples a second does not
change its p99 meaningfully in a quarter of a second: the figures are cached that long.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable

import numpy as np


class CachedPercentiles:
    """``get(q)`` -> the q-th percentile of ``values`` (rounded to ``ndigits``) or None when empty,
    from one sorted copy made at most every ``max_age_s`` (clock injected) for all ``qs`` at once."""

    def __init__(
        self,
        values: Iterable[float],
        qs: tuple[float, ...] = (50.0, 99.0),
        *,
        max_age_s: float = 0.25,
        ndigits: int | None = 3,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not (max_age_s >= 0):
            raise ValueError(f"max_age_s must be >= 0, got {max_age_s}")
        self.values, self.qs, self.max_age_s, self.ndigits, self.clock = (
            values,
            tuple(qs),
            float(max_age_s),
            ndigits,
            clock,
        )
        self._at: float | None = None
        self._cache: dict[float, float | None] = {q: None for q in self.qs}
        self.recomputed = 0  # how many times the window was copied and sorted (for tests)

    def _refresh(self) -> None:
        now = self.clock()
        if self._at is not None and now - self._at < self.max_age_s:
            return
        self._at = now
        self.recomputed += 1
        a = np.asarray(list(self.values), float)  # list() of a deque another thread appends to is atomic
        if a.size == 0:  # not cached: the first values must show at once (and an empty copy costs nothing)
            self._cache, self._at = {q: None for q in self.qs}, None
            return
        vals = np.percentile(a, self.qs)
        self._cache = {
            q: (float(v) if self.ndigits is None else round(float(v), self.ndigits))
            for q, v in zip(self.qs, vals, strict=False)
        }

    def get(self, q: float) -> float | None:
        """Percentile ``q`` of the window, recomputed at most every ``max_age_s`` s; None when empty. Raises KeyError
        for a ``q`` not configured."""
        if q not in self._cache:
            raise KeyError(f"percentile {q} is not one of {self.qs}")
        self._refresh()
        return self._cache[q]
