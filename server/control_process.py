"""The control loop in its own process, and the API process's proxy of it.

Why a process: in one process the tick shares the GIL with HTTP parsing, 20 WebSocket
fan-outs, image uploads and the viser server, and waits for it (p99 period error 22-33 ms,
missed ticks). Here the child owns the rig, the pipeline and the ``ControlLoop``; nothing
else runs in it, so its tick timing depends only on the OS scheduler.

Protocol over one duplex pipe (pickled tuples):
  API -> child  ("req", id, request, payload, arrival, holder_id, silent_s) | ("lease", holder_id, silent_s) |
                ("call", id, name, *args) | ("input", BloodInput) | ("stop",)
A call runs a named function off the control thread (``capture_endoscope``; on the simulator
``field_info``, ``field_reset(scene)`` and ``field_tissue``, the surgical field that lives here); an input is a
typed, timestamped measurement for the step (server/control/inputs.py), no reply.
A request carries the lease as it was when the API process received it (a run started right after
acquiring the lease is not paused by the 10 Hz mirror being a beat behind) and its arrival number.
  child -> API  ("ready", info) | ("tick", text, tick, snapshot, run_infos, stats) |
                ("resp", id, ok, value, run_infos) | ("bye", errors)
A dead API process (EOF) makes the child stop the loop into its safe state (run ended,
pump off, slide feed-hold, devices closed); a dead child puts the proxy into FAULT.
"""

from __future__ import annotations

import collections
import gc
import os
import pickle
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from vertip.core.errors import DeviceError
from vertip.server.config import ServerConfig
from vertip.server.control.records import TelemetryText
from vertip.server.errors import StateConflict
from vertip.server.loop import ControlLoop, try_realtime
from vertip.server.states import Request

_TICK_BACKLOG = 200  # ticks queued for a stalled API process before new ones are dropped
_STATS_EVERY_S = 0.2
STATS_DUE = object()  # placeholder in a tick message: the outbox thread fills in loop_stats()


# ------------------------------------------------------------------ errors across the pipe
def pack_exception(exc: BaseException) -> tuple:
    """An exception as a picklable tuple for the pipe: StateConflict field by field, else pickled,
    else its type and message."""
    if isinstance(exc, StateConflict):
        return ("StateConflict", str(exc), exc.state, tuple(exc.needed))
    try:
        pickle.loads(pickle.dumps(exc))
        return ("pickled", exc)
    except Exception:
        return ("message", f"{type(exc).__name__}: {exc}")


def unpack_exception(packed: tuple) -> BaseException:
    """The exception pack_exception() packed (an unpicklable one becomes a DeviceError with its message)."""
    kind = packed[0]
    if kind == "StateConflict":
        return StateConflict(packed[1], state=packed[2], needed=tuple(packed[3]))
    if kind == "pickled":
        return packed[1]
    return DeviceError(packed[1])


# ------------------------------------------------------------------ child side
class LeaseMirror:
    """The API process's lease as last reported, aged by the time since the report: a stalled
    or dead API process reads as a silent operator (the safe direction)."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.clock = clock
        self._holder: str | None = None
        self._silent_s = float("inf")
        self._at = clock()

    def update(self, holder_id: str | None, silent_s: float) -> None:
        """Record the API process's report: who holds the lease and how long they had been silent (s)."""
        self._holder, self._silent_s, self._at = holder_id, float(silent_s), self.clock()

    def holder(self) -> dict[str, Any] | None:
        """``{"client_id": ...}`` of the holder as last reported, or None."""
        return None if self._holder is None else {"client_id": self._holder}

    def silent_s(self, client_id: str) -> float:
        """Seconds ``client_id`` has been silent, aged since the report; inf unless it holds the lease."""
        if self._holder is None or client_id != self._holder:
            return float("inf")
        return self._silent_s + (self.clock() - self._at)


class _Outbox:
    """All child -> API messages, in order, sent by one thread (the control thread never
    blocks on the pipe). Ticks beyond the backlog are dropped; responses never are."""

    def __init__(self, conn, stats: Callable[[], dict[str, Any]] | None = None):
        self.conn = conn
        self.stats = stats  # the loop's stats, computed here when a tick asks for them (not on the tick)
        self.q: collections.deque = collections.deque()
        self.cv = threading.Condition()
        self.ticks_queued = 0
        self.dropped_ticks = 0
        self.closed = False
        self.thread = threading.Thread(target=self._run, name="vertip-outbox", daemon=True)
        self.thread.start()

    def put(self, msg: tuple) -> None:
        with self.cv:
            if msg[0] == "tick":
                if self.ticks_queued >= _TICK_BACKLOG:
                    self.dropped_ticks += 1
                    return
                self.ticks_queued += 1
            self.q.append(msg)
            self.cv.notify()

    def _run(self) -> None:
        while True:
            with self.cv:
                while not self.q and not self.closed:
                    self.cv.wait()
                if not self.q:
                    return
                msg = self.q.popleft()
                if msg[0] == "tick":
                    self.ticks_queued -= 1
            if msg[0] == "tick":  # when it left: splits the tick->API latency into send wait and pipe
                if msg[5] is STATS_DUE:  # percentiles of the loop's windows: ~0.5 ms, off the control thread
                    stats = self.stats() if self.stats is not None else None
                    if stats is not None:
                        stats["ipc_dropped_ticks"] = self.dropped_ticks
                    msg = (*msg[:5], stats)
                msg = (*msg, time.time())
            try:
                self.conn.send(msg)
            except (OSError, EOFError, BrokenPipeError):
                return

    def close(self, timeout_s: float = 2.0) -> None:
        with self.cv:
            self.closed = True
            self.cv.notify()
        self.thread.join(timeout_s)


def child_main(config: ServerConfig, conn: Connection, beat: Any = None) -> None:
    """Entry point of the control process (spawned: no threads or sockets inherited).

    ``beat`` is a shared double the control thread stamps with ``time.monotonic()`` every tick
    (system-wide clock): the API's watchdog reads the child's own ticking from it, so a starved
    API process, which has not yet read the queued ticks, does not kill a healthy control process."""
    import sys

    sys.setswitchinterval(0.0002)  # the outbox/command/camera threads hand the GIL back quickly
    if config.control_nice is not None:  # inherited by every thread started from here on
        try:
            os.setpriority(os.PRIO_PROCESS, 0, int(config.control_nice))
        except OSError:
            pass
    from vertip.server.app import make_rig
    from vertip.server.pipeline import default_pipeline
    from vertip.server.sim_pool import attach_sim_pool

    try:
        rig = make_rig(config)
        from vertip.server.dynamics import resolve_dynamics

        dyn = resolve_dynamics(config.dynamics_calibration, hardware=bool(config.hardware), scenario=config.scenario)
        pipeline = default_pipeline(config.geometry, rig, dyn.calibration)
    except Exception as exc:  # the API still serves and shows why
        conn.send(("failed", pack_exception(exc)))
        conn.close()
        return
    lease = LeaseMirror()
    loop = ControlLoop(config, rig, pipeline, lease=lease, realtime=True)
    sim_field = attach_sim_pool(loop)
    from vertip.server.endoscope_record import attach_endoscope_recorder

    frames = attach_endoscope_recorder(loop)  # endoscope frames into run recordings at 2 Hz (JPEG on the writer thread)
    # Every thread of ours inherits this (so it is set after the imports and the rig set-up, and
    # before any of them starts). A thread holding the GIL the control thread waits for must not
    # be preempted by the rest of the machine (priority inversion through the GIL): real-time
    # just below the control thread where permitted; they all block on I/O or timers, and the
    # kernel's RT throttling still bounds them.
    if config.control_rt_priority is not None:
        try_realtime(max(1, int(config.control_rt_priority) - 5))
    from vertip.server.gc_pauses import GcPauses, SlackCollector, freeze_setup

    loop.gc_stats = GcPauses().install().stats
    if os.environ.get("VERTIP_GC_FREEZE", "1") != "0":  # 0: the automatic collector, for comparison
        freeze_setup()
        gc.disable()  # collections happen in the control thread's slack, not mid-tick in any thread
        loop.slack_hook = SlackCollector()
    out = _Outbox(conn, stats=loop.loop_stats)
    stats_at = [0.0]

    def emit(text: TelemetryText, tick: dict[str, Any]) -> None:  # control thread: cheap, never blocks
        stats = None
        now = time.monotonic()
        if beat is not None:
            beat.value = now
        if now - stats_at[0] > _STATS_EVERY_S:
            stats_at[0] = now
            stats = STATS_DUE  # the outbox thread computes them when it sends this tick
        out.put(("tick", text, tick, loop.snapshot, loop.take_changed_run_infos(), stats))

    loop.emit = emit
    loop.open_devices()
    out.put(
        (
            "ready",
            {
                "mode": rig.mode,
                "has_endoscope": getattr(rig, "endoscope", None) is not None,
                "has_field": sim_field is not None,
                "snapshot": loop.snapshot,
                "events": list(loop.events),
                "stats": loop.loop_stats(),
            },
        )
    )
    pace = threading.Thread(target=loop.pace_forever, name="vertip-control", daemon=True)
    pace.start()
    calls: dict[str, Callable[..., Any]] = {"capture_endoscope": loop.capture_endoscope}
    if sim_field is not None:
        calls.update(field_info=sim_field.truth, field_reset=sim_field.reset, field_tissue=sim_field.tissue_map)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the API process is gone: stop into the safe state
            break
        kind = msg[0]
        if kind == "req":
            _, rid, req, payload, arrival, holder, silent = msg
            lease.update(holder, silent)
            fut = loop.submit(Request(req), payload, arrival=arrival, owner=holder)

            def done(f, rid=rid):
                exc = f.exception()
                if exc is None:
                    out.put(("resp", rid, True, f.result(), loop.peek_changed_run_infos()))
                else:
                    out.put(("resp", rid, False, pack_exception(exc), {}))

            fut.add_done_callback(done)
        elif kind == "lease":
            lease.update(msg[1], msg[2])
        elif kind == "call":
            _, rid, name, *args = msg
            try:
                if name not in calls:
                    raise DeviceError(
                        f"the control process has no {name!r} here (simulated field only on the simulator)"
                    )
                out.put(("resp", rid, True, calls[name](*args), {}))
            except Exception as exc:
                out.put(("resp", rid, False, pack_exception(exc), {}))
        elif kind == "input":
            loop.submit_input(msg[1])
        elif kind == "stop":
            break
    if frames is not None:
        frames.close()
    loop.request_stop()
    pace.join(5.0)
    loop.shutdown()
    out.put(("bye", list(getattr(loop, "shutdown_errors", []))))
    out.close()
    try:
        conn.close()
    except OSError:
        pass


from vertip.server.control.remote import RemoteLoop, RigInfo  # noqa: E402,F401  (the API side)
