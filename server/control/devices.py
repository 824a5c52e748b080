"""Each device read and written in its own guarded call, with a time budget.

A failure names its device and the other devices are still read (one failing servo bus must not
blind the camera). Blocking hardware calls run on the device's own worker thread and the tick
waits at most ``budget_s`` for them: a late answer leaves the tick with no new value from that
device (it goes on, on time); a device that stays silent for ``late_ticks_fault`` ticks is failed
(the tick turns that into a FAULT), never a stalled loop. Simulated devices are in-memory and
are called inline (no thread hand-off).
"""

from __future__ import annotations

import concurrent.futures
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

from vertip.core.errors import DeviceAlarm, DeviceError
from vertip.core.types import Frame
from vertip.drivers.interfaces import CableReading, SlideState

DEVICES = ("actuators", "slide", "pump", "camera")


class DeviceLate(DeviceError):
    """The device has not answered within its budget this tick (not yet a fault)."""


class DeviceSilent(DeviceError):
    """The device has not answered for too many ticks: a fault."""


class DeviceChannel:
    """Calls into one device. ``budget_s=None``: inline (simulated devices)."""

    def __init__(self, name: str, *, budget_s: float | None = None, late_ticks_fault: int = 2):
        self.name = name
        self.budget_s = budget_s
        self.late_ticks_fault = max(1, int(late_ticks_fault))
        self._ex = (
            concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix=f"vertip-{name}")
            if budget_s is not None
            else None
        )
        self._pending: concurrent.futures.Future | None = None
        self.tick = 0  # set by DeviceIO each tick: lateness counts once per tick (a read and a write)
        self._late_at = -1
        self.late_ticks = 0
        self.calls = 0
        self.late_total = 0

    def call(self, fn: Callable[..., Any], *args: Any) -> Any:
        """Call ``fn(*args)`` within the budget: its answer, or DeviceLate (not yet a fault) / DeviceSilent
        (late for ``late_ticks_fault`` ticks); inline when there is no budget."""
        self.calls += 1
        if self._ex is None:
            return fn(*args)
        budget_s = cast(float, self.budget_s)  # an executor exists only with a budget
        if self._pending is not None:
            if not self._pending.done():  # the previous call is still out: do not queue another
                if self._late_at != self.tick:
                    self._late_at = self.tick
                    self.late_ticks += 1
                    self.late_total += 1
                if self.late_ticks >= self.late_ticks_fault:
                    raise DeviceSilent(
                        f"{self.name}: no answer for {self.late_ticks} ticks (budget {1e3 * budget_s:.0f} ms per call)"
                    )
                raise DeviceLate(self.name)
            self._pending = None  # its late result is dropped: a fresh call gives a fresher one
        fut = self._ex.submit(fn, *args)
        try:
            out = fut.result(timeout=budget_s)
        except concurrent.futures.TimeoutError:
            self._pending = fut
            if self._late_at != self.tick:
                self._late_at = self.tick
                self.late_ticks += 1
                self.late_total += 1
            if self.late_ticks >= self.late_ticks_fault:
                raise DeviceSilent(f"{self.name}: no answer within {1e3 * budget_s:.0f} ms") from None
            raise DeviceLate(self.name) from None
        self.late_ticks = 0
        return out

    def action(self, fn: Callable[..., Any], *args: Any, budget_s: float) -> Any:
        """An operator's one-off device action (torque on, reset, reboot): its own, longer bound.
        Waits for a call still out, then runs; a late answer is a DeviceError (HTTP 503) that says
        so, never a dropped connection. Inline channels just call."""
        if self._ex is None:
            return fn(*args)
        if self._pending is not None:
            try:
                self._pending.result(timeout=budget_s)
            except concurrent.futures.TimeoutError:
                raise DeviceError(
                    f"{self.name} is still busy with its previous call after {1e3 * budget_s:.0f} ms; retry in a moment"
                ) from None
            except Exception:
                pass
            self._pending = None
        fut = self._ex.submit(fn, *args)
        try:
            out = fut.result(timeout=budget_s)
        except concurrent.futures.TimeoutError:
            self._pending = fut
            raise DeviceError(
                f"{self.name} did not answer within {1e3 * budget_s:.0f} ms; check the device and retry"
            ) from None
        self.late_ticks = 0
        return out

    def close(self) -> None:
        """Drop the worker thread (a call still out is abandoned)."""
        if self._ex is not None:
            self._ex.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True)
class DeviceReadings:
    """One tick's reads. A None value: that device gave nothing new this tick (see ``errors``)."""

    cables: CableReading | None
    slide: SlideState | None
    frame: Frame | None
    errors: dict[str, str] = field(default_factory=dict)  # device -> why it failed (named)
    late: tuple[str, ...] = ()  # devices that did not answer in budget this tick
    alarms: tuple[str, ...] = ()  # devices among ``errors`` that locked themselves (DeviceAlarm: reset, then home)


class DeviceIO:
    """The rig's devices behind one channel each."""

    def __init__(self, rig: Any, *, budget_s: float | None, late_ticks_fault: int = 2, action_budget_s: float = 2.0):
        self.rig = rig
        self.action_budget_s = action_budget_s
        self.ch = {n: DeviceChannel(n, budget_s=budget_s, late_ticks_fault=late_ticks_fault) for n in DEVICES}

    def _guarded(self, name: str, fn, *args, errors: dict[str, str], late: list[str], alarms: list[str]):
        try:
            return self.ch[name].call(fn, *args)
        except DeviceLate:
            late.append(name)
        except DeviceAlarm as exc:
            errors[name] = f"{name} alarm: {exc}"
            alarms.append(name)
        except Exception as exc:
            errors[name] = f"{name}: {type(exc).__name__}: {exc}"
        return None

    def read(self) -> DeviceReadings:
        """The tick's reads (first thing in a tick: it also starts the tick's lateness count)."""
        for c in self.ch.values():
            c.tick += 1
        errors: dict[str, str] = {}
        late: list[str] = []
        alarms: list[str] = []
        rig = self.rig
        cables = self._guarded("actuators", rig.actuators.read, errors=errors, late=late, alarms=alarms)
        slide = self._guarded("slide", rig.slide.state, errors=errors, late=late, alarms=alarms)
        frame = self._guarded("camera", rig.camera.latest, errors=errors, late=late, alarms=alarms)
        return DeviceReadings(cables, slide, frame, errors, tuple(late), tuple(alarms))

    def call(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """A guarded write: returns the device's answer; DeviceLate / DeviceSilent / its error."""
        return self.ch[name].call(fn, *args)

    def action(self, name: str, fn: Callable[..., Any], *args: Any) -> Any:
        """An operator's request (enable, reset, reboot, home): bounded by ``action_budget_s``."""
        return self.ch[name].action(fn, *args, budget_s=self.action_budget_s)

    def close(self) -> None:
        """Close every channel."""
        for c in self.ch.values():
            c.close()
