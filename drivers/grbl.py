"""Insertion slide (Z axis) and suction pump (flood coolant M8/M9) on one GRBL 1.1 board.

``open()`` soft-resets, waits for the banner and checks $20 (soft limits), $22 (homing),
$102 (steps/mm) and $132 (Z travel) against the config, without rewriting them;
``configure()`` writes them explicitly. The slide counts as homed only after a ``$H`` in
this session; alarms that lose position (1, 3, 6-9) clear it. Moves are absolute
``G90 G1 Z.. F..`` clamped to ``travel_mm``; insertion h = home_h_mm + h_direction * MPos_z.

Per-tick calls never block beyond ``call_budget_s``: ``state()`` reads the status the link's
reader thread polled (``SlideState.age_s`` says how old it is; older than ``status_timeout_s``
raises), ``move_to()`` queues its line (a newer target replaces one not yet sent) and waits
at most the budget for the ``ok``; a later ``error:N`` is raised by the next call. ``reset()``
returns within the budget too (its sequence runs on a thread: status "resetting"); ``open()``
is bounded by ``banner_timeout_s``.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from vertip.core.errors import DeviceError, InvalidInputError
from vertip.drivers.grbl_codes import GRBL_ALARMS, POSITION_KEPT_ALARMS, GrblAlarm, GrblError
from vertip.drivers.grbl_link import (
    GrblCommunicationError,
    GrblLink,
    GrblResetError,
    GrblStatus,
    _Pending,
)
from vertip.drivers.hwconfig import SlideConfig
from vertip.drivers.interfaces import SlideState

__all__ = ["GrblSlide", "GrblPump", "GrblError", "GrblAlarm", "GrblCommunicationError", "GrblSetupError"]


class GrblSetupError(DeviceError):
    """GRBL settings differ from the config; ``problems`` lists them (run ``configure()``)."""

    def __init__(self, problems: list[str]) -> None:
        self.problems = tuple(problems)
        super().__init__("GRBL settings differ from config (run configure()): " + "; ".join(problems))


class GrblSlide:
    """``Slide`` over GRBL. ``pump()`` returns the ``Pump`` sharing this board's link."""

    def __init__(
        self, config: SlideConfig, *, link: GrblLink | None = None, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.config = config
        lo, hi = config.travel_mm
        self.travel_mm = (float(lo), float(hi))
        self.link = link or GrblLink(config, clock=clock)
        self._homed = False
        self._homing = False
        self._homing_error: Exception | None = None
        self._late_error: Exception | None = None
        self._resetting: threading.Thread | None = None
        self._opened = False
        self.setup_problems: tuple[str, ...] = ()
        self.link.on_alarm.append(self._on_alarm)

    def pump(self) -> GrblPump:
        """The pump relay on this board's flood-coolant output (M8/M9), sharing the link."""
        return GrblPump(self.link)

    # ---- life cycle ---------------------------------------------------------------------
    def __enter__(self) -> GrblSlide:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self, *, check_setup: bool = True) -> None:
        """Open the link and read the settings; with ``check_setup``, wrong settings (homing or
        soft limits off, wrong steps/mm or travel) raise ``GrblSetupError`` naming each.
        """
        if self._opened:
            return
        self.link.open()
        self._opened = True
        self._homed = False
        self.setup_problems = tuple(self._check_setup())
        if check_setup and self.setup_problems:
            self.close()
            raise GrblSetupError(list(self.setup_problems))

    def configure(self) -> None:
        """Write $20=1, $22=1, $102 and $132 (needs Idle or Alarm state)."""
        lo, hi = self.config.travel_mm
        span = max(abs(self.config.z_from_h(lo)), abs(self.config.z_from_h(hi)))
        for line in ("$22=1", "$20=1", f"$102={self.config.steps_per_mm:.3f}", f"$132={span:.3f}"):
            self.link.command(line)
        self.link.settings = self.link.read_settings()
        self.setup_problems = tuple(self._check_setup())
        if self.setup_problems:
            raise GrblSetupError(list(self.setup_problems))

    def close(self) -> None:
        """Feed hold if moving, then release the link. Idempotent."""
        if not self._opened:
            return
        self._opened = False
        try:
            if self.link.is_open and self.link.broken is None:
                st = self.link.status()
                if st.state in ("Run", "Jog", "Home"):
                    self.link.realtime(b"!")
        except DeviceError:
            pass
        finally:
            self.link.close()

    # ---- commands -----------------------------------------------------------------------
    def home(self) -> None:
        """Send ``$H``; returns once sent. ``state().status`` is "homing" until it completes."""
        if self._homing:
            return
        if self.resetting:
            raise DeviceError("slide is resetting: home once state().status is no longer 'resetting'")
        self._homing_error = None
        self._homing, self._homed = True, False
        try:
            self.link.send_line("$H", timeout_s=self.config.homing_timeout_s, on_done=self._homing_done)
        except BaseException:
            self._homing = False
            raise

    def _homing_done(self, p: _Pending) -> None:
        self._homing = False
        self._homing_error = p.error
        self._homed = p.error is None
        if p.error is None:
            self.link.alarm = None

    def move_to(self, h_mm: float, feed_mm_s: float) -> float:
        """Absolute move to h (clamped to travel), feed clamped to (0, max_feed_mm_s]."""
        h, f = float(h_mm), float(feed_mm_s)
        if not (math.isfinite(h) and math.isfinite(f)) or f <= 0:
            raise InvalidInputError(f"move_to needs finite h and feed > 0, got h={h_mm!r} feed={feed_mm_s!r}")
        if self._homing:
            raise DeviceError("slide is homing")
        if self.resetting:
            raise DeviceError("slide is resetting")
        if self.link.alarm is not None:  # the alarm itself, not its consequence ("not homed")
            raise GrblAlarm(self.link.alarm)
        if not self._homed:
            raise DeviceError("slide is not homed: call home() first")
        lo, hi = self.travel_mm
        h = min(max(h, lo), hi)
        f = min(f, self.config.max_feed_mm_s)
        z = self.config.z_from_h(h)
        self._raise_late()
        p = self.link.enqueue(f"G90 G1 Z{z:.3f} F{f * 60.0:.1f}", key="motion", on_done=self._move_done)
        if p.done.wait(self.config.call_budget_s) and p.error is not None:
            self._late_error = None
            raise p.error
        return h

    def _move_done(self, p: _Pending) -> None:
        if p.error is not None and not isinstance(p.error, (GrblAlarm, GrblResetError)):  # shown by state()
            self._late_error = p.error

    def _raise_late(self) -> None:
        err, self._late_error = self._late_error, None
        if err is not None:
            raise err

    def feed_hold(self) -> None:
        """Realtime ``!``: decelerate and hold (position kept; ``reset`` continues)."""
        self.link.realtime(b"!")

    def resume(self) -> None:
        """Cycle start ``~`` after a feed hold."""
        self.link.realtime(b"~")

    def abort(self) -> None:
        """Soft reset 0x18: motion stops now (GRBL raises ALARM:3 if it was moving)."""
        self._homing = False
        self.link.soft_reset()
        self._late_error = None

    def reset(self, *, wait: bool = False) -> None:
        """Soft reset, then unlock ($X) if locked; clears the alarm and a homing error. Homed
        is kept only if position survived.

        The sequence (wait for GRBL's "[MSG:Reset to continue]" after a limit alarm, 0x18
        resent until a banner answers, $X) takes up to ~0.6 s after an alarm and at most
        ``banner_timeout_s``: it runs on its own thread and this call returns within
        ``call_budget_s``; ``state().status`` is "resetting" until it ends, and a failure is
        raised by the next ``state()``. ``wait=True`` (CLI, tests) blocks and raises directly."""
        if self._resetting is not None and self._resetting.is_alive():
            if wait:
                self._resetting.join(self.config.banner_timeout_s + 2 * self.config.status_timeout_s + 1.0)
                self._raise_late()
            return
        was_alarm = self.link.alarm
        st = self.link.last_status
        moving = (
            st is None
            or self.link.status_age_s() > self.config.status_timeout_s
            or st.state in ("Run", "Jog", "Home")
            or st.state.startswith("Hold")
        )
        self._homing = False
        if moving or (was_alarm is not None and was_alarm not in POSITION_KEPT_ALARMS):
            self._homed = False
        self._late_error = None
        self._resetting = threading.Thread(target=self._reset_sequence, name="grbl-reset", daemon=True)
        self._resetting.start()
        self._resetting.join(None if wait else self.config.call_budget_s)
        if wait:
            self._raise_late()

    def _reset_sequence(self) -> None:
        try:
            self.link.soft_reset()
            self._homing_error = None  # the reset failed the pending $H / move
            # reports that arrive after the banner / after the 'ok' describe the new state
            if self.link.wait_status(after_s=self.link.now()).state == "Alarm":
                self.link.command("$X")
                self.link.wait_status(after_s=self.link.now())
            self.link.alarm = None
            self._late_error = None
        except Exception as exc:  # shown by the next state() / move_to()
            self._late_error = exc

    @property
    def resetting(self) -> bool:
        """A soft reset started by ``reset`` is still waiting for GRBL's banner."""
        return self._resetting is not None and self._resetting.is_alive()

    def state(self) -> SlideState:
        """Never waits: the last polled status (``age_s``); stale or a late move error raises."""
        self._raise_late()
        st = self.link.status()
        h = self.config.h_from_z(st.mpos_z_mm)
        alarm = None
        if self.resetting:
            status = "resetting"
        elif self._homing or st.state == "Home":
            status = "homing"
        elif st.state == "Alarm":
            status = "alarm"
            code = self.link.alarm
            alarm = (
                f"ALARM:{code} {GRBL_ALARMS.get(code, '')}".strip() if code is not None else "locked (home or unlock)"
            )
        elif st.state.startswith("Hold") or st.state.startswith("Door"):
            status = "hold"
        elif st.state in ("Run", "Jog"):
            status = "moving"
        else:
            status = "idle" if self._homed else "unhomed"
        if self._homing_error is not None and status != "alarm":
            alarm = str(self._homing_error)
        return SlideState(
            t_s=st.t_s,
            position_mm=h,
            status=status,
            homed=self._homed,
            alarm=alarm,
            age_s=max(0.0, self.link.now() - st.t_s),
        )

    def last_position_mm(self) -> float | None:
        """h from the last status report, however old (None before the first); no side effects."""
        st = self.link.last_status
        return None if st is None else self.config.h_from_z(st.mpos_z_mm)

    def raw_status(self) -> GrblStatus:
        """The latest parsed ``?`` report (Z in GRBL machine mm, not insertion h)."""
        return self.link.status()

    # ---- internals ------------------------------------------------------------------------
    def _on_alarm(self, code: int) -> None:
        if code not in POSITION_KEPT_ALARMS:
            self._homed = False

    def _check_setup(self) -> list[str]:
        s = self.link.settings
        problems = []
        if s.get(22) != 1:
            problems.append(f"$22 (homing) = {s.get(22)}, expected 1")
        if s.get(20) != 1:
            problems.append(f"$20 (soft limits) = {s.get(20)}, expected 1")
        if s.get(102) is None or abs(s[102] - self.config.steps_per_mm) > 1e-3:
            problems.append(f"$102 (Z steps/mm) = {s.get(102)}, expected {self.config.steps_per_mm}")
        lo, hi = self.config.travel_mm
        span = max(abs(self.config.z_from_h(lo)), abs(self.config.z_from_h(hi)))
        zs = (self.config.z_from_h(lo), self.config.z_from_h(hi))
        if max(zs) > 1e-9:
            problems.append(f"travel_mm maps to Z up to {max(zs):.3f} > 0: GRBL's homed space is Z <= 0")
        if s.get(132) is None or s[132] + 1e-6 < span:
            problems.append(f"$132 (Z max travel) = {s.get(132)} mm, config needs >= {span:.3f}")
        return problems


class GrblPump:
    """``Pump`` on GRBL's flood-coolant pin. ``is_on()`` follows GRBL's own accessory report."""

    def __init__(self, link: GrblLink) -> None:
        self.link = link
        self._commanded = False
        self._opened = False
        self._late_error: Exception | None = None

    def __enter__(self) -> GrblPump:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Share the slide's link (idempotent)."""
        if not self._opened:
            self.link.open()
            self._opened = True

    def set(self, on: bool) -> None:
        """M8/M9, waiting at most ``call_budget_s`` for the ``ok`` (a late error raises next time)."""
        err, self._late_error = self._late_error, None
        if err is not None:
            raise err
        st = self.link.last_status
        if not on and (self.link.needs_reset or (st is not None and st.state == "Alarm" and not st.flood_on)):
            self._commanded = False  # GRBL's alarm already dropped the coolant pin and locks out M9 (error:9)
            return
        p = self.link.enqueue("M8" if on else "M9", key="coolant", on_done=self._done)
        if p.done.wait(self.link.config.call_budget_s) and p.error is not None:
            self._late_error = None
            raise p.error
        self._commanded = bool(on)

    def _done(self, p: _Pending) -> None:
        if p.error is not None and not isinstance(p.error, (GrblAlarm, GrblResetError)):
            self._late_error = p.error

    def is_on(self) -> bool:
        """The coolant pin as GRBL last reported it; what was commanded when it does not report."""
        try:
            flood = self.link.status().flood_on
        except GrblCommunicationError:
            return self._commanded
        return self._commanded if flood is None else flood

    def close(self) -> None:
        """M9; if GRBL refuses (alarm lock), a soft reset turns the coolant pin off."""
        if not self._opened:
            return
        self._opened = False
        try:
            if self.link.is_open and self.link.broken is None:
                try:
                    self.link.command("M9")
                except (GrblError, GrblAlarm, DeviceError):
                    self.link.soft_reset()
        except DeviceError:
            pass
        finally:
            self._commanded = False
            self.link.close()
