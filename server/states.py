"""Operating states and the pure transition table (dVRK/CRTK-style console states).

No I/O here: ``check(state, request)`` says whether a request is legal and where it leads, so
the table is unit-testable and the HTTP layer can answer 409 with the states that would allow it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class State(str, enum.Enum):
    """Console states; ``TRANSITIONS`` says which requests move between them."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    HOMING = "HOMING"
    READY = "READY"
    RUNNING = "RUNNING"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


class Request(str, enum.Enum):
    """What clients (and the loop itself, for the internal ones) ask of the state machine."""

    ENABLE = "enable"
    DISABLE = "disable"
    HOME = "home"
    HOMED = "homed"  # internal: homing finished
    RESET = "reset"
    RUN = "run"
    FINISH = "finish"  # internal: run finished
    PAUSE = "pause"
    RESUME = "resume"
    ABORT = "abort"
    JOG = "jog"
    FAULT = "fault"  # internal: any driver/tracker/estimator fault
    REBOOT = "reboot"  # servo reboot (Dynamixel instruction): clears a hardware error, torque off


S, R = State, Request

# (state, request) -> next state. Missing pairs are illegal. ABORT/FAULT/JOG handled below too.
TRANSITIONS: dict[tuple[State, Request], State] = {
    (S.DISABLED, R.ENABLE): S.ENABLED,
    (S.ENABLED, R.DISABLE): S.DISABLED,
    (S.READY, R.DISABLE): S.DISABLED,
    (S.PAUSED, R.DISABLE): S.DISABLED,
    (S.FAULT, R.DISABLE): S.DISABLED,
    (S.ENABLED, R.HOME): S.HOMING,
    (S.READY, R.HOME): S.HOMING,
    (S.HOMING, R.HOMED): S.READY,
    (S.HOMING, R.ABORT): S.ENABLED,
    (S.READY, R.RUN): S.RUNNING,
    (S.READY, R.JOG): S.READY,
    (S.RUNNING, R.FINISH): S.READY,
    (S.RUNNING, R.PAUSE): S.PAUSED,
    (S.PAUSED, R.RESUME): S.RUNNING,
    (S.RUNNING, R.ABORT): S.READY,
    (S.PAUSED, R.ABORT): S.READY,
    (S.READY, R.ABORT): S.READY,  # abort is always safe to press: idempotent where nothing runs
    (S.ENABLED, R.ABORT): S.ENABLED,
    (S.DISABLED, R.ABORT): S.DISABLED,
    (S.FAULT, R.ABORT): S.FAULT,
    (S.FAULT, R.RESET): S.ENABLED,  # re-home before READY: the pose may have been disturbed
    (S.FAULT, R.REBOOT): S.FAULT,  # a rebooted servo has no torque: reset, then home
    (S.DISABLED, R.REBOOT): S.DISABLED,
}
for _s in State:
    TRANSITIONS[(_s, R.FAULT)] = S.FAULT


@dataclass(frozen=True)
class Verdict:
    """Whether a request is legal now, the state it leads to, and the states where it would be."""

    ok: bool
    next_state: State | None
    needed: tuple[State, ...]  # states in which the request would be legal
    reason: str


def allowed_from(request: Request) -> tuple[State, ...]:
    """The states from which ``request`` is legal."""
    return tuple(s for s in State if (s, request) in TRANSITIONS)


def check(state: State, request: Request) -> Verdict:
    """Pure: is ``request`` legal in ``state`` and where does it lead."""
    state, request = State(state), Request(request)
    nxt = TRANSITIONS.get((state, request))
    needed = allowed_from(request)
    if nxt is not None:
        return Verdict(True, nxt, needed, "")
    names = ", ".join(s.value for s in needed)
    return Verdict(False, None, needed, f"cannot {request.value} while {state.value}; allowed in: {names}")
