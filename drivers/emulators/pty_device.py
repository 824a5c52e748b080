"""A pseudo-terminal owned by an emulator thread."""

from __future__ import annotations

import os
import select
import termios
import threading
import time
import tty
from typing import Self


class PtyDevice:
    """Master side of a pty served by ``on_bytes``/``on_idle`` in a daemon thread.

    The slave fd stays open for the emulator's lifetime so that a client opening and
    closing the path never hangs up the pty. ``disconnect()`` closes both ends: the
    client then sees I/O errors, like an unplugged USB adapter.
    """

    def __init__(self, name: str, *, idle_period_s: float = 0.002, baud_bps: int | None = None) -> None:
        self._name = name
        self._idle_period_s = idle_period_s
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self._master)
        self.port = os.ttyname(self._slave)
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._io_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._connected = True
        self.baud_bps = baud_bps
        """If set, bytes written while the client's line speed differs are dropped (a UART at the
        wrong baud rate reads garbage), so a baud scan finds the device at its own rate only."""
        self.wrong_baud_bytes = 0

    def client_baud_ok(self) -> bool:
        """Whether the client set the pty to ``baud_bps`` (termios speed of the slave side)."""
        if self.baud_bps is None:
            return True
        want = getattr(termios, f"B{self.baud_bps}", None)
        try:
            speed = termios.tcgetattr(self._slave)[5]
        except (termios.error, OSError):
            return False
        return want is None or speed == want

    # subclasses implement these
    def on_bytes(self, data: bytes, now_s: float) -> None:  # pragma: no cover - abstract
        """Bytes the client wrote, received at ``now_s`` (monotonic seconds). Subclasses implement it."""
        raise NotImplementedError

    def on_idle(self, now_s: float) -> None:
        """Called about every ``idle_period_s`` with the monotonic time (motion, timers)."""

    def start(self) -> Self:
        """Start the emulator thread (idempotent); returns self."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name=self._name, daemon=True)
            self._thread.start()
        return self

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def send(self, data: bytes) -> None:
        """Write ``data`` to the client (dropped while disconnected or at the wrong baud rate)."""
        with self._io_lock:
            if not self._connected:
                return
            view = memoryview(data)
            while view:
                try:
                    n = os.write(self._master, view)
                except BlockingIOError:
                    time.sleep(0.0005)
                    continue
                except OSError:
                    return
                view = view[n:]

    def disconnect(self) -> None:
        """The port disappears: close both pty ends (client I/O fails from now on)."""
        with self._io_lock:
            if not self._connected:
                return
            self._connected = False
            for fd in (self._master, self._slave):
                try:
                    os.close(fd)
                except OSError:
                    pass
        os.write(self._wake_w, b"x")

    def stop(self) -> None:
        """Stop the thread and close the pty (idempotent)."""
        self._stop.set()
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self.disconnect()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1

    def _run(self) -> None:
        while not self._stop.is_set():
            fds = [self._wake_r] + ([self._master] if self._connected else [])
            try:
                ready, _, _ = select.select(fds, [], [], self._idle_period_s)
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                time.sleep(self._idle_period_s)
                continue
            now = time.monotonic()
            if self._wake_r in ready:
                try:
                    os.read(self._wake_r, 64)
                except OSError:
                    return
            if self._connected and self._master in ready:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    data = b""
                if data and not self.client_baud_ok():
                    self.wrong_baud_bytes += len(data)
                elif data:
                    self.on_bytes(data, now)
            if self._connected:
                self.on_idle(now)
