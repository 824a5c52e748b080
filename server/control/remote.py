"""The API process's proxy of the control process: ``RemoteLoop`` (see control_process.py for the
pipe protocol). Same reads and requests as ``ControlLoop`` (the ``LoopHandle`` protocol); a dead
or hung child is a FAULT the operator sees, and Reset starts a fresh one."""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import itertools
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from vertip.core.errors import DeviceError
from vertip.server.config import ServerConfig
from vertip.server.control.arrival import current_arrival
from vertip.server.loop import request_checked
from vertip.server.rolling_stats import CachedPercentiles
from vertip.server.states import Request, State


def unpack_exception(packed: tuple) -> BaseException:
    """The exception a control-process reply carried (see control_process.pack_exception)."""
    from vertip.server.control_process import unpack_exception as unpack

    return unpack(packed)


class RigInfo:
    """What the API needs to know of the rig in the other process."""

    def __init__(self, mode: str, has_endoscope: bool = True, has_field: bool = False):
        self.mode = mode
        self.endoscope = None  # the camera lives in the control process: frames come through the pipe
        self.has_endoscope = bool(has_endoscope)
        self.has_field = bool(has_field)  # the simulated surgical field (lives in the control process)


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
        # status polls read these percentiles: recomputed at most every 0.25 s (server/rolling_stats.py)
        self._arrival_pct = CachedPercentiles(self._arrival_ms)
        self._outbox_pct = CachedPercentiles(self._outbox_ms)
        self._ids = itertools.count(1)
        self._pending: dict[int, concurrent.futures.Future] = {}
        self._send_lock = threading.Lock()
        self._aloop: asyncio.AbstractEventLoop | None = None
        self._proc: Any = None  # the child Process, from start()
        self._conn: Any = None  # our end of the Pipe, from start()
        self._dead: str | None = None
        self._stopping = False
        self._ready = threading.Event()
        self._gen = 0  # one per control process: threads of an earlier one end
        self._last_tick_at = time.monotonic()
        self._beat = None  # shared with the child from start(): its own last-tick stamp
        self.shutdown_errors: list[str] = []

    # ---------------------------------------------------------------- reads
    @property
    def state(self) -> State:
        """The state in the newest snapshot from the control process."""
        return State(self.snapshot["state"])

    @property
    def pid(self) -> int | None:
        """The control process's pid, None before start()."""
        return None if self._proc is None else self._proc.pid

    def loop_stats(self) -> dict[str, Any]:
        """The child's loop stats plus tick-to-API and outbox latency percentiles (ms) measured here."""
        a, o = self._arrival_pct, self._outbox_pct
        return {
            **self._stats,
            "control_pid": self.pid,
            "tick_to_api_ms_p50": a.get(50.0),
            "tick_to_api_ms_p99": a.get(99.0),
            "tick_to_sent_ms_p50": o.get(50.0),
            "tick_to_sent_ms_p99": o.get(99.0),
        }

    def run_info(self, run_id: str) -> dict[str, Any] | None:
        """A run's info as last mirrored from the control process, or None."""
        return self.run_infos.get(run_id)

    def reference_tip(self) -> np.ndarray:
        """Where a relative jog starts ((3,) mm, RCM), as last reported; DeviceError before the first report."""
        ref = self.snapshot.get("reference_tip_mm")
        if ref is None:
            raise DeviceError("the control process has not reported the tip yet; retry in a second")
        return np.asarray(ref, float)

    # ---------------------------------------------------------------- requests
    def submit(self, request: Request, payload: Any = None) -> concurrent.futures.Future:
        """Any thread: send ``request`` to the control process; the future gets its snapshot once applied."""
        h = self.lease.holder() if self.lease is not None else None
        return self._send_for_reply(
            "req",
            Request(request).value,
            payload,
            current_arrival(),
            None if h is None else h["client_id"],
            float("inf") if h is None else float(h["last_seen_s_ago"]),
        )

    async def request(self, request: Request, payload: Any = None, timeout_s: float = 5.0) -> dict[str, Any]:
        """Like ControlLoop.request; a RESET after the control process died restarts it."""
        if Request(request) == Request.RESET and self._dead is not None and not self._stopping:
            return await self.restart(timeout_s=max(timeout_s, 60.0))
        return await request_checked(self, request, payload, timeout_s)

    async def restart(self, timeout_s: float = 60.0) -> dict[str, Any]:
        """Reset after the control process died or was killed: a fresh process (devices
        re-opened), enabled, holding its pose; READY needs a re-home. Same API process and token."""
        if self._proc is not None and self._proc.is_alive():
            self._proc.kill()
        assert self._aloop is not None  # restart follows a start()
        await self._aloop.run_in_executor(None, self._proc.join, 5.0)
        why = self._dead
        self._gen += 1  # the dead process's watchdog and lease feed stop (they may still be sleeping)
        self._dead, self._ready = None, threading.Event()
        self._pending.clear()
        self.snapshot = {"state": State.DISABLED.value, "tick": 0}
        await self.start()
        if self._dead is not None:
            raise DeviceError(f"the control process could not be restarted: {self._dead}")
        self._event("warning", "restart", f"control process restarted after: {why}; home before running")
        snap = await request_checked(self, Request.ENABLE, None, timeout_s)
        return snap

    def capture_endoscope(self, timeout_s: float = 5.0) -> Any:
        """Blocking (call from an executor): the newest endoscope frame and its calibration."""
        return self.call("capture_endoscope", timeout_s=timeout_s)

    def call(self, name: str, *args: Any, timeout_s: float = 5.0) -> Any:
        """Blocking (call from an executor): a named function of the control process, off its
        control thread (``capture_endoscope``, ``field_info``, ``field_reset``)."""
        return self._send_for_reply("call", name, *args).result(timeout_s)

    def submit_input(self, m: Any) -> None:
        """Any thread: a typed, timestamped measurement for the step (``BloodInput``); no reply.
        Dropped while the control process is down (a fresh one starts with no run to take it)."""
        if self._dead is not None or self._conn is None:
            return
        try:
            self._send(("input", m))
        except Exception:
            pass

    def _send_for_reply(self, kind: str, *args: Any) -> concurrent.futures.Future:
        fut: concurrent.futures.Future = concurrent.futures.Future()
        if self._dead is not None:
            fut.set_exception(DeviceError(f"control process is not running ({self._dead}); press Reset to restart it"))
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
        """Spawn the control process and wait (60 s at most) until its devices are open."""
        self._aloop = asyncio.get_running_loop()
        from vertip.server.control_process import child_main

        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        self._conn = parent
        self._beat = ctx.Value("d", time.monotonic(), lock=False)  # the child's own last tick (monotonic)
        self._proc = ctx.Process(
            target=child_main, args=(self.cfg, child, self._beat), name="vertip-control", daemon=True
        )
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
        """Ask the control process to stop (it closes its devices), wait 10 s, then kill it."""
        self._stopping = True
        if self._proc is None:
            return
        try:
            self._send(("stop",))
        except Exception:
            pass
        assert self._aloop is not None  # set by the start() that made the process
        await self._aloop.run_in_executor(None, self._proc.join, 10.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)

    def stall_limit_s(self) -> float:
        """Seconds without a tick before the watchdog kills the control process (20 periods, >= 1 s)."""
        return max(1.0, 20.0 * self.cfg.period_s)

    def quiet_s(self) -> float:
        """Seconds since the control process last ticked: by its own stamp when there is one (the
        ticks it sent may still sit unread in the pipe when this process was the starved one)."""
        last = self._last_tick_at
        beat = self._beat
        if beat is not None:
            last = max(last, beat.value)
        return time.monotonic() - last

    def _watchdog(self) -> None:
        """A control process that is alive but stopped ticking (hung, stopped, starved) is a
        fault too: kill it, so the OS closes its ports and the devices fall back to their own
        safe behaviour (servos hold, the slide controller resets), and show why."""
        gen = self._gen
        while self._dead is None and not self._stopping and gen == self._gen:
            time.sleep(0.1)
            quiet = self.quiet_s()
            if quiet > self.stall_limit_s() and self._dead is None and not self._stopping and gen == self._gen:
                self._die(f"the control process stopped ticking ({quiet:.1f} s without a tick); it was killed")
                try:
                    self._proc.kill()
                except Exception:
                    pass
                return

    def _lease_feed(self) -> None:
        """Tell the child who holds control and how long they have been silent (10 Hz)."""
        gen = self._gen
        while self._dead is None and not self._stopping and gen == self._gen:
            h = self.lease.holder()
            try:
                self._send(
                    (
                        "lease",
                        None if h is None else h["client_id"],
                        float("inf") if h is None else float(h["last_seen_s_ago"]),
                    )
                )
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
                assert self._aloop is not None  # this thread starts in start()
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
                self.rig = RigInfo(info["mode"], bool(info.get("has_endoscope", True)), bool(info.get("has_field")))
                self.events.extend(info["events"])
                self._merge(info["snapshot"], {}, info["stats"])
                self._ready.set()
            elif kind == "failed":
                self._die(f"could not open the rig: {unpack_exception(msg[1])}")
                self._ready.set()
                return
            elif kind == "bye":
                self.shutdown_errors = list(msg[1])
        self._die(
            "the control process exited"
            if self._stopping
            else f"the control process died (exit code {self._proc.exitcode if self._proc else '?'})"
        )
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
        self._end_orphan_recording(why)
        ev = {
            "t_s": self.snapshot.get("t_s", 0.0),
            "level": "error",
            "kind": "fault.control_process",
            "message": f"FAULT (control_process): {why}",
        }
        self.events.append(ev)
        snap = dict(self.snapshot)
        snap.update(
            state=State.FAULT.value,
            fault={"kind": "control_process", "detail": why, "t_s": ev["t_s"]},
            health_issue=why,
            run=None,
            jogging=False,
            pump_on=False,
        )
        self.snapshot = snap
        for rid in list(self._pending):
            fut = self._pending.pop(rid, None)
            if fut is not None and not fut.done():
                fut.set_exception(DeviceError(f"control process is not running ({why}); press Reset to restart it"))

    def _end_orphan_recording(self, why: str) -> None:
        """The dead process's open recording gets an end line saying what happened (after a
        newline if its last line was torn: the reader then sees one truncated line, not two)."""
        rec_id = self.snapshot.get("recording_id")
        if not rec_id:
            return
        from vertip.server.recording import dumps, recording_path

        try:
            path = recording_path(self.cfg.recordings_dir, rec_id)
            with open(path, "rb+") as f:
                size = f.seek(0, 2)
                torn = False
                if size > 0:
                    f.seek(size - 1)
                    torn = f.read(1) != b"\n"
                f.seek(0, 2)
                f.write(
                    (b"\n" if torn else b"")
                    + (
                        dumps(
                            {"type": "end", "status": "fault", "reason": f"control process lost: {why}", "result": None}
                        )
                        + "\n"
                    ).encode()
                )
                f.flush()
                os.fsync(f.fileno())
            self._event("warning", "recording", f"recording {rec_id} closed: control process lost")
        except Exception as exc:
            self._event("error", "recording", f"could not close recording {rec_id}: {exc}")

    def _publish(self, text: str, tick: dict[str, Any]) -> None:
        for pub in list(self.publishers):
            try:
                pub(text, tick)
            except Exception:
                pass

    def _event(self, level: str, kind: str, message: str) -> None:
        self.events.append({"t_s": self.snapshot.get("t_s", 0.0), "level": level, "kind": kind, "message": message})
