"""One GRBL 1.1 serial link (pyserial), shared by the slide and the pump.

A reader thread owns the port's input: it polls ``?`` at ``status_poll_hz``, parses status
reports, answers (``ok``/``error:N``), pushed ``ALARM:N``/``[MSG:..]`` and the startup banner.
Callers never block beyond ``command_timeout_s``. A vanished port fails every pending and
later call with ``GrblCommunicationError``.
"""
from __future__ import annotations

import dataclasses
import logging
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable

from vertip.core.errors import CommunicationError, DeviceError
from vertip.drivers.grbl_codes import (CRITICAL_ALARMS, GRBL_ALARMS, GRBL_ERRORS, POSITION_KEPT_ALARMS,  # noqa: F401
                                       GrblAlarm, GrblError)
from vertip.drivers.hwconfig import SlideConfig

log = logging.getLogger(__name__)

_STATUS = re.compile(r"^<([^|>]+)((?:\|[^|>]*)*)>$")


class GrblCommunicationError(CommunicationError):
    """No answer in time, no banner, or the port vanished."""


@dataclass(frozen=True)
class GrblStatus:
    t_s: float
    state: str  # GRBL's name: Idle, Run, Hold:0, Hold:1, Jog, Alarm, Door:n, Check, Home, Sleep
    mpos_z_mm: float
    feed_mm_min: float
    flood_on: bool | None  # None until a report with accessory state (Ov field) arrived


def parse_status(line: str, t_s: float, previous_flood: bool | None = None) -> GrblStatus:
    """Parse ``<Idle|MPos:x,y,z|FS:f,s|Ov:..|A:F>``; raises ``GrblCommunicationError`` on garbage."""
    m = _STATUS.match(line.strip())
    if not m:
        raise GrblCommunicationError(f"malformed GRBL status report {line!r}")
    fields = dict(f.split(":", 1) if ":" in f else (f, "") for f in m.group(2).split("|")[1:])
    pos = fields.get("MPos") or fields.get("WPos")
    try:
        z = float(pos.split(",")[2]) if pos else float("nan")
        feed = float((fields.get("FS") or fields.get("F") or "0").split(",")[0])
    except (ValueError, IndexError):
        raise GrblCommunicationError(f"malformed GRBL status report {line!r}") from None
    if "A" in fields:
        flood = "F" in fields["A"]
    elif "Ov" in fields:
        flood = False  # accessory field omitted in an override report = all off
    else:
        flood = previous_flood
    return GrblStatus(t_s, m.group(1), z, feed, flood)


@dataclass
class _Pending:
    line: str
    deadline_s: float
    on_done: Callable[["_Pending"], None] | None = None
    lines: list[str] = field(default_factory=list)
    error: Exception | None = None
    done: threading.Event = field(default_factory=threading.Event)


class GrblLink:
    """Reference-counted: the slide and the pump each ``open()``/``close()`` it."""

    def __init__(self, config: SlideConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._ser = None
        self._refs = 0
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._pending: deque[_Pending] = deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._banner = threading.Event()
        self._status: GrblStatus | None = None
        self._status_event = threading.Condition()
        self.broken: Exception | None = None
        self.alarm: int | None = None
        self.needs_reset = False
        """A critical alarm ("[MSG:Reset to continue]"): GRBL ignores lines until a soft reset."""
        self.messages: deque[str] = deque(maxlen=50)
        self.settings: dict[int, float] = {}
        self.on_alarm: list[Callable[[int], None]] = []
        self.stats = {"status_reports": 0, "timeouts": 0, "errors": 0, "alarms": 0, "banners": 0}

    # ---- life cycle ---------------------------------------------------------------------
    def open(self) -> None:
        with self._lock:
            self._refs += 1
            if self._ser is not None:
                return
            try:
                import serial  # lazy: pyserial
                self._ser = serial.Serial(self.config.port, self.config.baud_bps, timeout=0.01,
                                          write_timeout=self.config.command_timeout_s)
            except Exception as exc:
                self._refs -= 1
                self._ser = None
                raise GrblCommunicationError(f"cannot open GRBL port {self.config.port}: {exc}") from None
            self.broken, self._status, self.alarm = None, None, None
            self._stop.clear()
            self._thread = threading.Thread(target=self._reader, name="grbl-reader", daemon=True)
            self._thread.start()
            try:
                self.soft_reset()
                self.settings = self.read_settings()
            except BaseException:
                self._shutdown()
                raise

    def close(self) -> None:
        with self._lock:
            if self._refs > 0:
                self._refs -= 1
            if self._refs == 0:
                self._shutdown()

    def _shutdown(self) -> None:
        self._refs = 0
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)
        self._thread = None
        ser, self._ser = self._ser, None
        if ser is not None:
            try:
                ser.close()
            except Exception:
                pass
        self._fail_pending(GrblCommunicationError("GRBL link closed"))

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    # ---- commands -----------------------------------------------------------------------
    def realtime(self, byte: bytes) -> None:
        self._write(byte)

    def soft_reset(self) -> None:
        """0x18, then wait for the banner (pending commands fail; GRBL drops coolant)."""
        self._banner.clear()
        self._write(b"\x18")
        deadline = time.monotonic() + self.config.banner_timeout_s
        if not self._banner.wait(self.config.banner_timeout_s):
            self._check_broken()
            raise GrblCommunicationError(f"no GRBL banner within {self.config.banner_timeout_s} s on {self.config.port}")
        # Opening the port also resets the Uno: a second banner (boot + our 0x18) may follow.
        while time.monotonic() < deadline:
            self._banner.clear()
            if not self._banner.wait(0.1):
                break

    def command(self, line: str, *, timeout_s: float | None = None) -> list[str]:
        """Send one line, wait for ``ok``; returns the lines received before it."""
        p = self.send_line(line, timeout_s=timeout_s)
        if not p.done.wait((timeout_s or self.config.command_timeout_s) + 0.2):
            self._expire(p)
        if p.error is not None:
            raise p.error
        return p.lines

    def send_line(self, line: str, *, timeout_s: float | None = None,
                  on_done: Callable[[_Pending], None] | None = None) -> _Pending:
        """Send without waiting (``$H``); ``on_done`` runs in the reader thread."""
        self._check_broken()
        if self._ser is None:
            raise GrblCommunicationError("GRBL link is not open")
        if self.needs_reset:
            raise GrblAlarm(self.alarm if self.alarm is not None else -1)
        with self._cmd_lock:
            if self._pending:
                raise DeviceError(f"GRBL busy with {self._pending[0].line!r}")
            p = _Pending(line, self._clock() + (timeout_s or self.config.command_timeout_s), on_done)
            self._pending.append(p)
            try:
                self._write(line.encode("ascii") + b"\n")
            except BaseException:
                self._pending.clear()
                raise
        return p

    def read_settings(self) -> dict[int, float]:
        out = {}
        for ln in self.command("$$"):
            m = re.fullmatch(r"\$(\d+)=([-+]?\d*\.?\d+)", ln)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        return out

    def status(self) -> GrblStatus:
        """Latest status report; stale (older than ``status_timeout_s``) is an error."""
        self._check_broken()
        st = self._status
        if st is None or self._clock() - st.t_s > self.config.status_timeout_s:
            if st is None and self._ser is not None:
                with self._status_event:
                    self._status_event.wait(self.config.status_timeout_s)
                st = self._status
                self._check_broken()
            if st is None or self._clock() - st.t_s > self.config.status_timeout_s:
                raise GrblCommunicationError(f"no GRBL status report for > {self.config.status_timeout_s} s")
        return st

    def now(self) -> float:
        return self._clock()

    def wait_status(self, *, after_s: float) -> GrblStatus:
        """First status report stamped after ``after_s`` (bounded by ``status_timeout_s``)."""
        deadline = time.monotonic() + self.config.status_timeout_s
        while True:
            self._check_broken()
            st = self._status
            if st is not None and st.t_s > after_s:
                return st
            if time.monotonic() > deadline:
                raise GrblCommunicationError(f"no GRBL status report for > {self.config.status_timeout_s} s")
            with self._status_event:
                self._status_event.wait(0.02)

    @property
    def busy(self) -> bool:
        return bool(self._pending)

    # ---- internals ----------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._check_broken()
        ser = self._ser
        if ser is None:
            raise GrblCommunicationError("GRBL link is not open")
        try:
            with self._write_lock:
                ser.write(data)
        except Exception as exc:
            self._break(exc)
            raise GrblCommunicationError(f"GRBL port {self.config.port} write failed: {exc}") from None

    def _check_broken(self) -> None:
        if self.broken is not None:
            raise GrblCommunicationError(f"GRBL port {self.config.port} is gone: {self.broken}")

    def _break(self, exc: Exception) -> None:
        if self.broken is None:
            self.broken = exc
        self._fail_pending(GrblCommunicationError(f"GRBL port {self.config.port} failed: {exc}"))

    def _fail_pending(self, exc: Exception) -> None:
        while self._pending:
            self._finish(self._pending.popleft(), exc)

    def _finish(self, p: _Pending, exc: Exception | None) -> None:
        p.error = exc
        p.done.set()
        if p.on_done is not None:
            try:
                p.on_done(p)
            except Exception:
                log.exception("GRBL completion callback failed")

    def _expire(self, p: _Pending) -> None:
        if p in self._pending:
            self._pending.remove(p)
            self.stats["timeouts"] += 1
            self._finish(p, GrblCommunicationError(f"no GRBL answer to {p.line!r} in time"))

    def _reader(self) -> None:
        buf = bytearray()
        period = 1.0 / self.config.status_poll_hz
        next_poll = 0.0
        while not self._stop.is_set():
            try:
                now = self._clock()
                if now >= next_poll:
                    with self._write_lock:
                        self._ser.write(b"?")
                    next_poll = now + period
                chunk = self._ser.read(max(1, self._ser.in_waiting))
            except Exception as exc:
                if not self._stop.is_set():
                    self._break(exc)
                return
            if chunk:
                buf.extend(chunk)
                while b"\n" in buf:
                    raw, _, rest = bytes(buf).partition(b"\n")
                    buf = bytearray(rest)
                    line = raw.decode("ascii", errors="replace").strip()
                    if line:
                        self._on_line(line)
            now = self._clock()
            for p in list(self._pending):
                if now > p.deadline_s:
                    self._expire(p)

    def _on_line(self, line: str) -> None:
        now = self._clock()
        if line.startswith("<"):
            try:
                prev = self._status.flood_on if self._status else None
                st = parse_status(line, now, prev)
            except GrblCommunicationError:
                log.warning("ignoring malformed status %r", line)
                return
            self._status = st
            self.stats["status_reports"] += 1
            with self._status_event:
                self._status_event.notify_all()
        elif line == "ok":
            if self._pending:
                self._finish(self._pending.popleft(), None)
        elif line.startswith("error:"):
            self.stats["errors"] += 1
            code = _int(line[6:])
            if self._pending:
                p = self._pending.popleft()
                self._finish(p, GrblError(code, p.line))
        elif line.startswith("ALARM:"):
            code = _int(line[6:])
            self.alarm = code
            self.needs_reset = code in CRITICAL_ALARMS
            self.stats["alarms"] += 1
            for cb in list(self.on_alarm):
                cb(code)
            self._fail_pending(GrblAlarm(code))
        elif line.startswith("Grbl "):
            self.stats["banners"] += 1
            self.needs_reset = False
            if self._status is not None:  # a reset drops the coolant output
                self._status = dataclasses.replace(self._status, flood_on=False)
            self._fail_pending(GrblCommunicationError("GRBL was reset"))
            self._banner.set()
        elif line.startswith("[MSG:"):
            self.messages.append(line)
            if line == "[MSG:Reset to continue]":
                self.needs_reset = True
            if self._pending:
                self._pending[0].lines.append(line)
        elif self._pending:
            self._pending[0].lines.append(line)


def _int(text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        return -1
