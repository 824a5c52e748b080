"""What the API process needs of a control loop, in-process (``ControlLoop``) or in its own process
(``RemoteLoop``): one protocol, so routes and tests are written against it once."""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vertip.server.states import Request, State


@runtime_checkable
class LoopHandle(Protocol):
    """The control loop as routes see it; ``snapshot`` is the newest status (JSON-ready dict)."""

    cfg: Any
    geometry: Any
    rig: Any  # .mode at least
    snapshot: dict[str, Any]
    events: Any  # deque of event dicts
    run_infos: dict[str, dict[str, Any]]
    publishers: list[Callable[[str, dict[str, Any]], None]]
    tick_listeners: list[Callable[[dict[str, Any]], None]]

    @property
    def state(self) -> State:
        """The supervisor's state now."""

    def submit(self, request: Request, payload: Any = None) -> concurrent.futures.Future:
        """Any thread: queue ``request`` for the next tick; the future gets the snapshot once applied."""

    async def request(self, request: Request, payload: Any = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """Check legality now (StateConflict, HTTP 409), apply at the next tick, return the snapshot."""

    async def start(self) -> None:
        """Open the devices and start ticking."""

    async def stop(self) -> None:
        """Stop ticking and close the devices (safe state first)."""

    def loop_stats(self) -> dict[str, Any]:
        """Tick period, compute and abort-latency percentiles (ms) and counters."""

    def run_info(self, run_id: str) -> dict[str, Any] | None:
        """A run's info (status, progress, result) or None if unknown."""

    def reference_tip(self) -> np.ndarray:
        """Where a relative jog starts: (3,) mm, RCM frame."""

    def capture_endoscope(self) -> tuple[np.ndarray, Any]:
        """Blocking: the newest endoscope RGB image and its calibration."""
