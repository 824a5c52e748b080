"""The control loop in its own process, and the API process's proxy of it.

Why a process: in one process the tick shares the GIL with HTTP parsing, 20 WebSocket
fan-outs, image uploads and the viser server, and waits for it (p99 period error 22-33 ms,
missed ticks). Here the child owns the rig, the pipeline and the ``ControlLoop``; nothing
else runs in it, so its tick timing depends only on the OS scheduler.

Protocol over one duplex pipe (pickled tuples):
  API -> child  ("req", id, request, payload) | ("lease", holder_id, silent_s) | ("call", id, name) | ("stop",)
  child -> API  ("ready", info) | ("tick", text, tick, snapshot, run_infos, stats) |
                ("resp", id, ok, value, run_infos) | ("bye", errors)
A dead API process (EOF) makes the child stop the loop into its safe state (run ended,
pump off, slide feed-hold, devices closed); a dead child puts the proxy into FAULT.
"""
from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import itertools
import multiprocessing
import pickle
import threading
import time
from typing import Any, Callable

import numpy as np

from vertip.core.errors import DeviceError
from vertip.server.config import ServerConfig
from vertip.server.errors import StateConflict
from vertip.core.metrics import percentile
from vertip.server.loop import ControlLoop, request_checked, try_realtime
from vertip.server.states import Request, State

_TICK_BACKLOG = 200  # ticks queued for a stalled API process before new ones are dropped
_STATS_EVERY_S = 0.2


# ------------------------------------------------------------------ errors across the pipe
def pack_exception(exc: BaseException) -> tuple:
    if isinstance(exc, StateConflict):
        return ("StateConflict", str(exc), exc.state, tuple(exc.needed))
    try:
        pickle.loads(pickle.dumps(exc))
        return ("pickled", exc)
    except Exception:
        return ("message", f"{type(exc).__name__}: {exc}")


def unpack_exception(packed: tuple) -> BaseException:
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
        self._holder, self._silent_s, self._at = holder_id, float(silent_s), self.clock()

    def silent_s(self, client_id: str) -> float:
        if self._holder is None or client_id != self._holder:
            return float("inf")
        return self._silent_s + (self.clock() - self._at)


class _Outbox:
    """All child -> API messages, in order, sent by one thread (the control thread never
    blocks on the pipe). Ticks beyond the backlog are dropped; responses never are."""

    def __init__(self, conn):
        self.conn = conn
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


def child_main(config: ServerConfig, conn) -> None:
    """Entry point of the control process (spawned: no threads or sockets inherited)."""
    import os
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
        pipeline = default_pipeline(config.geometry, rig)
    except Exception as exc:  # the API still serves and shows why
        conn.send(("failed", pack_exception(exc)))
        conn.close()
        return
    lease = LeaseMirror()
    loop = ControlLoop(config, rig, pipeline, lease=lease, realtime=True)
    attach_sim_pool(loop)
    # Every thread of ours inherits this (so it is set after the imports and the rig set-up, and
    # before any of them starts). A thread holding the GIL the control thread waits for must not
    # be preempted by the rest of the machine (priority inversion through the GIL): real-time
    # just below the control thread where permitted; they all block on I/O or timers, and the
    # kernel's RT throttling still bounds them.
    if config.control_rt_priority is not None:
        try_realtime(max(1, int(config.control_rt_priority) - 5))
    out = _Outbox(conn)
    stats_at = [0.0]

    def emit(text: str, tick: dict[str, Any]) -> None:  # control thread: cheap, never blocks
        stats = None
        now = time.monotonic()
        if now - stats_at[0] > _STATS_EVERY_S:
            stats_at[0] = now
            stats = loop.loop_stats()
            stats["ipc_dropped_ticks"] = out.dropped_ticks
        out.put(("tick", text, tick, loop.snapshot, loop.take_changed_run_infos(), stats))

    loop.emit = emit
    loop.open_devices()
    out.put(("ready", {"mode": rig.mode, "snapshot": loop.snapshot,
                       "events": list(loop.events), "stats": loop.loop_stats()}))
    pace = threading.Thread(target=loop.pace_forever, name="vertip-control", daemon=True)
    pace.start()
    calls = {"capture_endoscope": loop.capture_endoscope}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):  # the API process is gone: stop into the safe state
            break
        kind = msg[0]
        if kind == "req":
            _, rid, req, payload = msg
            fut = loop.submit(Request(req), payload)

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
            _, rid, name = msg
            try:
                out.put(("resp", rid, True, calls[name](), {}))
            except Exception as exc:
                out.put(("resp", rid, False, pack_exception(exc), {}))
        elif kind == "stop":
            break
    loop.request_stop()
    pace.join(5.0)
    loop.shutdown()
    out.put(("bye", list(getattr(loop, "shutdown_errors", []))))
    out.close()
    try:
        conn.close()
    except OSError:
        pass


# ------------------------------------------------------------------ API side
class RigInfo:
    """What the API needs to know of the rig in the other process."""

    def __init__(self, mode: str):
        self.mode = mode


class RemoteLoop:
    """Stands where ``ControlLoop`` stands for the API: same reads (snapshot, state, events,
    run infos, loop stats, reference tip) and the same ``submit``/``request``, backed by the
    control process."""

    def __init__(self, config: ServerConfig, lease: Any):
        self.cfg, self.lease, self.geometry = config, lease, config.geometry
        self.rig = RigInfo("hardware" if config.hardware else "sim")
        self.snapshot: dict[str, Any] = {"state": State.DISABLED.value, "tick": 0}
        self.events: collections.deque = collections.deque(maxlen=200)
        self.run_infos: collections.OrderedDict[str, dict[str, Any]] = collections.OrderedDict()
        self.publishers: list[Callable[[str, dict[str, Any]], None]] = []
        self.tick_listeners: list[Callable[[dict[str, Any]], None]] = []
        self._stats: dict[str, Any] = {"rate_hz": config.rate_hz}
        self._arrival_ms: collections.deque[float] = collections.deque(maxlen=4000)  # tick start -> here
        self._outbox_ms: collections.deque[float] = collections.deque(maxlen=4000)  # tick start -> sent
        self._ids = itertools.count(1)
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._send_lock = threading.Lock()
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._proc = None
        self._conn = None
        self._dead: str | None = None
        self._stopping = False
        self._ready = threading.Event()
        self._last_tick_at = time.monotonic()
        self.shutdown_errors: list[str] = []

    # ---------------------------------------------------------------- reads
    @property
    def state(self) -> State:
        return State(self.snapshot["state"])

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def loop_stats(self) -> dict[str, Any]:
        pct = lambda d, q: percentile(d, q, 3)
        return {**self._stats, "control_pid": self.pid,
                "tick_to_api_ms_p50": pct(self._arrival_ms, 50), "tick_to_api_ms_p99": pct(self._arrival_ms, 99),
                "tick_to_sent_ms_p50": pct(self._outbox_ms, 50), "tick_to_sent_ms_p99": pct(self._outbox_ms, 99)}

    def run_info(self, run_id: str) -> dict[str, Any] | None:
        return self.run_infos.get(run_id)

    def reference_tip(self) -> np.ndarray:
        ref = self.snapshot.get("reference_tip_mm")
        if ref is None:
            raise DeviceError("the control process has not reported the tip yet; retry in a second")
        return np.asarray(ref, float)

    # ---------------------------------------------------------------- requests
    def submit(self, request: Request, payload: Any = None) -> concurrent.futures.Future:
        return self._send_for_reply("req", Request(request).value, payload)

    async def request(self, request: Request, payload: Any = None, timeout_s: float = 5.0) -> dict[str, Any]:
        return await request_checked(self, request, payload, timeout_s)

    def capture_endoscope(self, timeout_s: float = 5.0):
        """Blocking (call from an executor): the newest endoscope frame and its calibration."""
        return self._send_for_reply("call", "capture_endoscope").result(timeout_s)

    def _send_for_reply(self, kind: str, *args: Any) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if self._dead is not None:
            fut.set_exception(DeviceError(f"control process is not running ({self._dead}); restart the console"))
            return fut
        rid = next(self._ids)
        self._pending[rid] = fut
        try:
            self._send((kind, rid, *args))
        except Exception as exc:
            self._pending.pop(rid, None)
            fut.set_exception(DeviceError(f"control process unreachable: {exc}"))
        return fut

    def _send(self, msg: tuple) -> None:
        with self._send_lock:
            self._conn.send(msg)

    # ---------------------------------------------------------------- lifecycle
    async def start(self) -> None:
        self._aloop = asyncio.get_running_loop()
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        self._conn = parent
        self._proc = ctx.Process(target=child_main, args=(self.cfg, child), name="vertip-control", daemon=True)
        self._proc.start()
        child.close()
        threading.Thread(target=self._receive, name="vertip-control-rx", daemon=True).start()
        threading.Thread(target=self._lease_feed, name="vertip-lease-feed", daemon=True).start()
        ok = await self._aloop.run_in_executor(None, self._ready.wait, 60.0)
        if not ok:
            self._die("the control process did not start within 60 s")
            self._proc.kill()
        self._last_tick_at = time.monotonic()
        threading.Thread(target=self._watchdog, name="vertip-control-watchdog", daemon=True).start()

    async def stop(self) -> None:
        self._stopping = True
        if self._proc is None:
            return
        try:
            self._send(("stop",))
        except Exception:
            pass
        await self._aloop.run_in_executor(None, self._proc.join, 10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)

    def stall_limit_s(self) -> float:
        return max(1.0, 20.0 * self.cfg.period_s)

    def _watchdog(self) -> None:
        """A control process that is alive but stopped ticking (hung, stopped, starved) is a
        fault too: kill it, so the OS closes its ports and the devices fall back to their own
        safe behaviour (servos hold, the slide controller resets), and show why."""
        while self._dead is None and not self._stopping:
            time.sleep(0.1)
            quiet = time.monotonic() - self._last_tick_at
            if quiet > self.stall_limit_s() and self._dead is None and not self._stopping:
                self._die(f"the control process stopped ticking ({quiet:.1f} s without a tick); it was killed")
                try:
                    self._proc.kill()
                except Exception:
                    pass
                return

    def _lease_feed(self) -> None:
        """Tell the child who holds control and how long they have been silent (10 Hz)."""
        while self._dead is None and not self._stopping:
            h = self.lease.holder()
            try:
                self._send(("lease", None if h is None else h["client_id"],
                            float("inf") if h is None else float(h["last_seen_s_ago"])))
            except Exception:
                return
            time.sleep(0.1)

    def _receive(self) -> None:
        while True:
            try:
                msg = self._conn.recv()
            except (EOFError, OSError):
                break
            except Exception as exc:  # an unpicklable message: a bug, but keep the link alive
                self._event("error", "ipc", f"bad message from the control process: {exc}")
                continue
            kind = msg[0]
            if kind == "tick":
                _, text, tick, snap, infos, stats, t_sent = msg
                self._last_tick_at = time.monotonic()
                now = time.time()
                self._arrival_ms.append((now - tick["wall_s"]) * 1e3)
                self._outbox_ms.append((t_sent - tick["wall_s"]) * 1e3)
                self._merge(snap, infos, stats)
                for ev in tick.get("events", ()):
                    self.events.append(ev)
                for fn in self.tick_listeners:
                    try:
                        fn(tick)
                    except Exception:
                        pass
                try:
                    self._aloop.call_soon_threadsafe(self._publish, text, tick)
                except RuntimeError:
                    pass
            elif kind == "resp":
                _, rid, ok, value, infos = msg
                fut = self._pending.pop(rid, None)
                if ok and isinstance(value, dict) and "state" in value:
                    self._merge(value, infos, None)
                if fut is not None and not fut.done():
                    if ok:
                        fut.set_result(value)
                    else:
                        fut.set_exception(unpack_exception(value))
            elif kind == "ready":
                info = msg[1]
                self.rig = RigInfo(info["mode"])
                self.events.extend(info["events"])
                self._merge(info["snapshot"], {}, info["stats"])
                self._ready.set()
            elif kind == "failed":
                self._die(f"could not open the rig: {unpack_exception(msg[1])}")
                self._ready.set()
                return
            elif kind == "bye":
                self.shutdown_errors = list(msg[1])
        self._die("the control process exited" if self._stopping else
                  f"the control process died (exit code {self._proc.exitcode if self._proc else '?'})")
        self._ready.set()

    def _merge(self, snap: dict[str, Any], infos: dict[str, dict], stats: dict | None) -> None:
        if self._dead is None:  # one ordered stream: the newest message is the newest picture
            self.snapshot = snap
        for rid, info in infos.items():
            self.run_infos[rid] = info
            self.run_infos.move_to_end(rid)
        while len(self.run_infos) > 50:
            self.run_infos.popitem(last=False)
        if stats is not None:
            self._stats = stats

    def _die(self, why: str) -> None:
        if self._dead is not None:
            return
        self._dead = why
        ev = {"t_s": self.snapshot.get("t_s", 0.0), "level": "error", "kind": "fault.control_process",
              "message": f"FAULT (control_process): {why}"}
        self.events.append(ev)
        snap = dict(self.snapshot)
        snap.update(state=State.FAULT.value, fault={"kind": "control_process", "detail": why, "t_s": ev["t_s"]},
                    health_issue=why, run=None, jogging=False, pump_on=False)
        self.snapshot = snap
        for rid in list(self._pending):
            fut = self._pending.pop(rid, None)
            if fut is not None and not fut.done():
                fut.set_exception(DeviceError(f"control process is not running ({why}); restart the console"))

    _publish = ControlLoop._publish  # same fan-out to the API's publishers

    def _event(self, level: str, kind: str, message: str) -> None:
        self.events.append({"t_s": self.snapshot.get("t_s", 0.0), "level": level, "kind": kind, "message": message})
