"""Who may do what, and when: the state (only through the table), the ordered request queue.

The supervisor is the one place the operating state changes (``transition``); requests from any
thread are queued with their arrival number and taken by the tick in that order. An abort ends
everything that arrived before it: a motion request that arrived earlier but reaches the loop
after the abort is refused, never started.
"""

from __future__ import annotations

import concurrent.futures
import queue
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

from vertip.server.control.arrival import current_arrival
from vertip.server.errors import StateConflict
from vertip.server.states import Request, State, check

R = Request
# requests that start or continue a motion: an abort that arrived after them wins
MOTION_REQUESTS = frozenset({R.RUN, R.JOG, R.HOME, R.RESUME})


@dataclass
class Pending:
    """A submitted request waiting for its tick, with what the dead-man and the abort barrier need."""

    request: Request
    payload: Any
    future: concurrent.futures.Future
    arrival: int  # server arrival order (see arrival.py)
    t_submit: float  # loop clock when submitted
    tick_submit: int
    owner: str | None  # lease holder when submitted: whose heartbeat keeps the motion alive


class Superseded(StateConflict):
    """A motion request that an abort, arrived after it, cancelled before it was applied."""


class Supervisor:
    """The state machine: requests queued from any thread, admitted and applied on the tick thread in
    server arrival order, every state change through the table in server/states.py."""

    def __init__(self, clock: Callable[[], float]):
        self.clock = clock
        self.state = State.DISABLED
        self._queue: queue.SimpleQueue[Pending] = queue.SimpleQueue()
        self.abort_barrier = 0  # arrival number of the newest abort applied
        self.transitions: list[tuple[State, Request, State]] = []  # the last few, for tests/diagnostics

    # ------------------------------------------------------------ any thread
    def submit(
        self,
        request: Request,
        payload: Any = None,
        *,
        tick: int = 0,
        arrival: int | None = None,
        owner: str | None = None,
    ) -> concurrent.futures.Future:
        """Any thread: queue ``request``; the future gets the snapshot once a tick applied it (or its error)."""
        fut: concurrent.futures.Future = concurrent.futures.Future()
        self._queue.put(
            Pending(
                Request(request),
                payload,
                fut,
                current_arrival() if arrival is None else arrival,
                self.clock(),
                tick,
                owner,
            )
        )
        return fut

    # ------------------------------------------------------------ tick thread
    def take(self) -> list[Pending]:
        """Everything queued, in server arrival order (stable for equal numbers)."""
        pending = []
        while True:
            try:
                pending.append(self._queue.get_nowait())
            except queue.Empty:
                break
        pending.sort(key=lambda p: p.arrival)
        return pending

    def admit(self, p: Pending) -> None:
        """Refuse a motion request that an applied abort arrived after (it was cancelled)."""
        if p.request in MOTION_REQUESTS and p.arrival < self.abort_barrier:
            raise Superseded(
                f"{p.request.value} was cancelled by an abort that arrived after it; send it again to start it",
                state=self.state.value,
                needed=(),
            )
        if p.request == R.ABORT:
            self.abort_barrier = max(self.abort_barrier, p.arrival)

    def require(self, request: Request) -> State:
        """The state ``request`` leads to, or StateConflict (409) naming the states that allow it."""
        v = check(self.state, request)
        if not v.ok:
            raise StateConflict(v.reason, state=self.state.value, needed=tuple(s.value for s in v.needed))
        return cast(State, v.next_state)  # set whenever the verdict is ok

    def transition(self, request: Request) -> State:
        """Apply ``request`` through the table (the only assignment of ``state``)."""
        nxt = self.require(request)
        prev = self.state
        self.state = nxt
        self.transitions.append((prev, Request(request), nxt))
        del self.transitions[:-50]
        return nxt
