"""One GRBL 1.1 serial link (pyserial), shared by the slide and the pump.

A reader thread owns the port's input: it polls ``?`` at ``status_poll_hz``, parses status
reports, answers (``ok``/``error:N``), pushed ``ALARM:N``/``[MSG:..]`` and the startup banner.
``status()`` returns the last report without waiting (with its age); ``enqueue()`` never waits;
``command()`` waits at most a few ``command_timeout_s``. A vanished port fails every pending
and later call with ``GrblCommunicationError``.
"""

from __future__ import annotations

import dataclasses
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from vertip.core.errors import CommunicationError, DeviceError
from vertip.drivers.grbl_codes import (  # noqa: F401
    CRITICAL_ALARMS,
    GRBL_ALARMS,
    GRBL_ERRORS,
    POSITION_KEPT_ALARMS,
    GrblAlarm,
    GrblError,
)
from vertip.drivers.hwconfig import SlideConfig

log = logging.getLogger(__name__)

_STATUS = re.compile(r"^<([^|>]+)((?:\|[^|>]*)*)>$")


class GrblCommunicationError(CommunicationError):
    """No answer in time, no banner, or the port vanished."""


class GrblResetError(GrblCommunicationError):
    """A line that was pending when GRBL reset (its banner arrived): it was never executed."""


@dataclass(frozen=True)
class GrblStatus:
    """One parsed ``?`` report: monotonic stamp (s), GRBL state name, machine Z (mm), feed
    (mm/min), flood coolant (pump) on.
    """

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
    fields = {k: v for k, _, v in (f.partition(":") for f in m.group(2).split("|")[1:])}
    pos = fields.get("MPos") or fields.get("WPos")
    try:
        z = float(pos.split(",")[2]) if pos else float("nan")
        feed = float((fields.get("FS") or fields.get("F") or "0").split(",")[0])
    except (ValueError, IndexError):
        raise GrblCommunicationError(f"malformed GRBL status report {line!r}") from None
    flood: bool | None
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
    timeout_s: float
    on_done: Callable[[_Pending], None] | None = None
    key: str | None = None
    deadline_s: float = float("inf")  # set when the line goes out
    lines: list[str] = field(default_factory=list)
    error: Exception | None = None
    done: threading.Event = field(default_factory=threading.Event)


MAX_QUEUED = 8


class GrblLink:
    """Reference-counted: the slide and the pump each ``open()``/``close()`` it.

    Lines go out one at a time (GRBL's send-response protocol): ``enqueue`` sends at once if
    nothing is in flight, else queues; the reader thread sends the next line on each answer. A
    queued, unsent line with the same ``key`` (``"motion"``) is replaced, so a loop streaming
    targets never builds a backlog.
    """

    def __init__(self, config: SlideConfig, *, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self._clock = clock
        self._ser: Any = None  # serial.Serial while open (pyserial has no type information here)
        self._refs = 0
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.RLock()
        self._inflight: _Pending | None = None
        self._outbox: deque[_Pending] = deque()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._banner = threading.Event()
        self._critical_msg = threading.Event()
        self._status: GrblStatus | None = None
        self._status_event = threading.Condition()
        self.broken: Exception | None = None
        self.alarm: int | None = None
        self.needs_reset = False
        """A limit alarm (1, 2): GRBL ignores lines until a soft reset."""
        self.version: str | None = None
        """From the last banner ("Grbl 1.1h ['$' for help]" -> "1.1h")."""
        self.messages: deque[str] = deque(maxlen=50)
        self.settings: dict[int, float] = {}
        self.on_alarm: list[Callable[[int], None]] = []
        self.stats = {
            "status_reports": 0,
            "timeouts": 0,
            "errors": 0,
            "alarms": 0,
            "banners": 0,
            "resets_sent": 0,
            "reset_retries": 0,
            "superseded": 0,
        }

    # ---- life cycle ---------------------------------------------------------------------
    def open(self) -> None:
        """Open the port (reference counted: slide and pump share it), wait for the banner, read the settings."""
        with self._lock:
            self._refs += 1
            if self._ser is not None:
                return
            try:
                import serial  # lazy: pyserial

                self._ser = serial.Serial(
                    self.config.port, self.config.baud_bps, timeout=0.01, write_timeout=self.config.command_timeout_s
                )
            except Exception as exc:
                self._refs -= 1
                self._ser = None
                raise GrblCommunicationError(f"cannot open GRBL port {self.config.port}: {exc}") from None
            self.broken, self._status, self.alarm, self.needs_reset = None, None, None, False
            self._stop.clear()
            self._thread = threading.Thread(target=self._reader, name="grbl-reader", daemon=True)
            self._thread.start()
            try:
                self.soft_reset(drain_boot=True)
                self.wait_status(after_s=float("-inf"))
                self.settings = self.read_settings()
            except BaseException:
                self._shutdown()
                raise

    def close(self) -> None:
        """Drop one reference; the last one stops the reader and closes the port."""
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
        """True while the serial port is open."""
        return self._ser is not None

    # ---- commands -----------------------------------------------------------------------
    def realtime(self, byte: bytes) -> None:
        """Send a realtime character (``?``, ``!``, ``~``, 0x18): acted on at once, never queued."""
        self._write(byte)

    def soft_reset(self, *, drain_boot: bool = False) -> None:
        """0x18 until a banner answers (bounded by ``banner_timeout_s``); pending lines fail.

        After a limit alarm GRBL 1.1h drops a reset sent before "[MSG:Reset to continue]"
        (~500 ms): wait for that message (at most ``reset_window_s``), and resend the reset
        every ``reset_retry_s`` without a banner. A banner clears ``alarm`` and ``needs_reset``.
        """
        cfg = self.config
        deadline = time.monotonic() + cfg.banner_timeout_s
        if self.alarm in CRITICAL_ALARMS and not self._critical_msg.is_set():
            self._critical_msg.wait(min(cfg.reset_window_s, cfg.banner_timeout_s))
        sent = 0
        while True:
            self._banner.clear()
            self._write(b"\x18")
            sent += 1
            self.stats["resets_sent"] += 1
            if sent > 1:
                self.stats["reset_retries"] += 1
            if self._banner.wait(max(0.0, min(cfg.reset_retry_s, deadline - time.monotonic()))):
                break
            self._check_broken()
            if time.monotonic() >= deadline:
                raise GrblCommunicationError(
                    f"no GRBL banner within {cfg.banner_timeout_s} s on {cfg.port} ({sent} soft resets sent)"
                )
        if drain_boot:  # opening the port also resets the Uno: a second banner (boot + ours) may follow
            while time.monotonic() < deadline:
                self._banner.clear()
                if not self._banner.wait(0.1):
                    break

    def command(self, line: str, *, timeout_s: float | None = None) -> list[str]:
        """Send one line, wait for ``ok`` (bounded); returns the lines received before it."""
        t = timeout_s or self.config.command_timeout_s
        p = self.enqueue(line, timeout_s=t)
        if not p.done.wait(t * (2 + len(self._outbox)) + 0.2):
            self._expire(p)
        if p.error is not None:
            raise p.error
        return p.lines

    def send_line(
        self, line: str, *, timeout_s: float | None = None, on_done: Callable[[_Pending], None] | None = None
    ) -> _Pending:
        """Send without waiting (``$H``); ``on_done`` runs in the reader thread."""
        return self.enqueue(line, timeout_s=timeout_s, on_done=on_done)

    def enqueue(
        self,
        line: str,
        *,
        timeout_s: float | None = None,
        key: str | None = None,
        on_done: Callable[[_Pending], None] | None = None,
    ) -> _Pending:
        """Queue one line (sent now if nothing is in flight); never waits for GRBL."""
        self._check_broken()
        if self._ser is None:
            raise GrblCommunicationError("GRBL link is not open")
        if self.needs_reset:
            raise GrblAlarm(self.alarm if self.alarm is not None else -1)
        p = _Pending(line, timeout_s or self.config.command_timeout_s, on_done, key)
        with self._cmd_lock:
            if key is not None:
                for old in [q for q in self._outbox if q.key == key]:
                    self._outbox.remove(old)
                    self.stats["superseded"] += 1
                    self._finish(old, None)
            if len(self._outbox) >= MAX_QUEUED:
                behind = None if self._inflight is None else self._inflight.line
                raise DeviceError(f"GRBL queue full ({MAX_QUEUED} lines waiting behind {behind!r})")
            if self._inflight is None:
                self._send(p)
            else:
                self._outbox.append(p)
        return p

    def read_settings(self) -> dict[int, float]:
        """``$$`` as {setting number: value}."""
        out = {}
        for ln in self.command("$$"):
            m = re.fullmatch(r"\$(\d+)=([-+]?\d*\.?\d+)", ln)
            if m:
                out[int(m.group(1))] = float(m.group(2))
        return out

    def status(self) -> GrblStatus:
        """Latest status report polled by the reader thread; never waits. Older than
        ``status_timeout_s`` (or none yet) is a ``GrblCommunicationError``."""
        self._check_broken()
        st = self._status
        if st is None:
            raise GrblCommunicationError("no GRBL status report yet")
        age = self._clock() - st.t_s
        if age > self.config.status_timeout_s:
            raise GrblCommunicationError(f"no GRBL status report for {age:.2f} s (> {self.config.status_timeout_s} s)")
        return st

    @property
    def last_status(self) -> GrblStatus | None:
        """The last report, however old (never raises)."""
        return self._status

    def status_age_s(self) -> float:
        """Seconds since the last status report (inf before the first); never raises."""
        st = self._status
        return float("inf") if st is None else self._clock() - st.t_s

    def now(self) -> float:
        """The link's clock (monotonic seconds; status stamps use it)."""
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
        """A line is in flight or queued."""
        return self._inflight is not None or bool(self._outbox)

    # ---- internals ----------------------------------------------------------------------
    def _send(self, p: _Pending) -> None:
        """Under ``_cmd_lock``: make ``p`` the line in flight and write it."""
        self._inflight = p
        p.deadline_s = self._clock() + p.timeout_s
        try:
            self._write(p.line.encode("ascii") + b"\n")
        except BaseException as exc:
            self._inflight = None
            self._finish(p, exc if isinstance(exc, Exception) else GrblCommunicationError(str(exc)))
            raise

    def _complete(self, error: Exception | None) -> None:
        """The line in flight got its answer: finish it, send the next one."""
        with self._cmd_lock:
            p, self._inflight = self._inflight, None
            if p is not None:
                self._finish(p, error)
            while self._outbox and self._inflight is None:
                nxt = self._outbox.popleft()
                try:
                    self._send(nxt)
                except Exception:
                    pass  # finished with the error by _send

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
        with self._cmd_lock:
            items = ([self._inflight] if self._inflight is not None else []) + list(self._outbox)
            self._inflight = None
            self._outbox.clear()
        for p in items:
            self._finish(p, exc)

    def _finish(self, p: _Pending, exc: Exception | None) -> None:
        if p.done.is_set():
            return
        p.error = exc
        p.done.set()
        if p.on_done is not None:
            try:
                p.on_done(p)
            except Exception:
                log.exception("GRBL completion callback failed")

    def _expire(self, p: _Pending) -> None:
        """No answer in time: GRBL's line/answer pairing is lost, so everything queued fails."""
        with self._cmd_lock:
            if p is not self._inflight and p not in self._outbox:
                return
            self.stats["timeouts"] += 1
            err = GrblCommunicationError(f"no GRBL answer to {p.line!r} within {p.timeout_s} s")
            self._fail_pending(err)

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
            p = self._inflight
            if p is not None and self._clock() > p.deadline_s:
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
            self._complete(None)
        elif line.startswith("error:"):
            self.stats["errors"] += 1
            code = _int(line[6:])
            p = self._inflight
            self._complete(GrblError(code, p.line if p is not None else "?"))
        elif line.startswith("ALARM:"):
            code = _int(line[6:])
            self.alarm = code
            self._critical_msg.clear()
            self.needs_reset = code in CRITICAL_ALARMS
            self.stats["alarms"] += 1
            for cb in list(self.on_alarm):
                cb(code)
            self._fail_pending(GrblAlarm(code))
        elif line.startswith("Grbl "):
            self.stats["banners"] += 1
            self.version = line.split()[1] if len(line.split()) > 1 else self.version
            self.needs_reset = False
            if self.alarm in CRITICAL_ALARMS:
                self.alarm = None  # GRBL comes back locked ("$H'|'$X' to unlock") but the limit event is over
            if self._status is not None:  # a reset drops the coolant output
                self._status = dataclasses.replace(self._status, flood_on=False)
            self._fail_pending(GrblResetError("GRBL was reset"))
            self._banner.set()
        elif line.startswith("[MSG:"):
            self.messages.append(line)
            if line == "[MSG:Reset to continue]":
                self.needs_reset = True
                self._critical_msg.set()
            if self._inflight is not None:
                self._inflight.lines.append(line)
        elif self._inflight is not None:
            self._inflight.lines.append(line)


def _int(text: str) -> int:
    try:
        return int(text.strip())
    except ValueError:
        return -1
