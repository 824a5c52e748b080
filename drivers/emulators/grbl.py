"""GRBL 1.1h on an Arduino Uno driving the Z insertion slide and the pump relay, on a pty.

Banner on soft reset, ``$$``/``$N=V`` settings, ``$H`` homing (timed), ``$X`` unlock, soft limits
in GRBL's negative machine space (Z in [-$132, 0]) raising ``ALARM:2``, ``G90/G91 G0/G1 Z F``
moves with a planner queue, ``$J=`` jogs (``error:15`` beyond travel), realtime ``?`` ``!`` ``~``
0x18 0x85, M8/M9 flood coolant, ``error:N`` for locked/unknown input. Status reports carry
``Ov:..|A:F`` only every 10th report or right after a coolant change, as GRBL does.

Alarms as GRBL 1.1h raises them: a limit alarm (1 hard, 2 soft) stops motion and coolant,
pushes ``ALARM:N``; for ``critical_window_s`` (500 ms) a soft reset is discarded, then
``[MSG:Reset to continue]`` and every line is ignored until a reset. Homing failures (6-9)
reset GRBL by themselves (``ALARM:N``, banner, locked). ``resets_discarded`` counts the drops.

Faults: ``trigger_alarm(code)``, ``fail_next_homing(code)``, ``silence()``, ``disconnect()``.
"""

from __future__ import annotations

import re
import threading
import time
from collections import deque

from .pty_device import PtyDevice

BANNER = b"\r\nGrbl 1.1h ['$' for help]\r\n"
_WORD = re.compile(r"([A-Z])([-+]?(?:\d+\.?\d*|\.\d+))")
_DEFAULTS = {
    0: 10,
    1: 25,
    2: 0,
    3: 0,
    4: 0,
    5: 0,
    6: 0,
    10: 1,
    11: 0.010,
    12: 0.002,
    13: 0,
    20: 1,
    21: 0,
    22: 1,
    23: 0,
    24: 25.0,
    25: 500.0,
    26: 250,
    27: 1.0,
    30: 1000,
    31: 0,
    32: 0,
    100: 250.0,
    101: 250.0,
    102: 800.0,
    110: 500.0,
    111: 500.0,
    112: 600.0,
    120: 10.0,
    121: 10.0,
    122: 50.0,
    130: 200.0,
    131: 200.0,
    132: 80.0,
}
CRITICAL_ALARMS = {1, 2}  # hard/soft limit: "[MSG:Reset to continue]", lines ignored until reset
SELF_RESET_ALARMS = {6, 7, 8, 9}  # homing failures: GRBL aborts and re-initialises


class GrblEmulator(PtyDevice):
    """GRBL 1.1h on a pty: one Z axis (mm) with homing, soft limits, feed hold, alarms and the
    flood-coolant pin (the pump). Faults are injected by the public methods.
    """

    def __init__(
        self,
        *,
        settings: dict[int, float] | None = None,
        homing_time_s: float = 0.15,
        hold_decel_s: float = 0.05,
        critical_window_s: float = 0.5,
        baud_bps: int | None = None,
    ) -> None:
        super().__init__("grbl-emulator", baud_bps=baud_bps)
        self.settings = dict(_DEFAULTS)
        self.settings.update(settings or {})
        self.homing_time_s = homing_time_s
        self.hold_decel_s = hold_decel_s
        self.lock = threading.RLock()
        self.lines_received: list[str] = []
        self.z_mm = 0.0
        self.coolant = False
        self.state = "Alarm" if self.settings[22] else "Idle"
        self._critical = False
        self.critical_window_s = critical_window_s
        self._window_until: float | None = None
        self.resets_discarded = 0
        self.resets = 0
        self._line = bytearray()
        self._queue: deque[tuple[float, float]] = deque()
        self._feed_mm_min = 0.0
        self._absolute = True
        self._homing_until: float | None = None
        self._hold_since: float | None = None
        self._fail_homing: int | None = None
        self._silent = False
        self._reports = 0
        self._ov_due = True
        self._last_s: float | None = None

    # ---- faults -----------------------------------------------------------------------------
    def trigger_alarm(self, code: int = 1) -> None:
        """Push ``ALARM:code`` as if a limit switch fired (motion stops, reset needed)."""
        with self.lock:
            self._alarm(code)

    def fail_next_homing(self, code: int = 9) -> None:
        """The next ``$H`` ends in ``ALARM:code`` (9: homing fail, limit switch not found)."""
        with self.lock:
            self._fail_homing = code

    def silence(self, on: bool = True) -> None:
        """Stop answering (``on``), as a board whose USB link hangs, or answer again."""
        with self.lock:
            self._silent = on

    # ---- wire ----------------------------------------------------------------------------
    def _out(self, text: str) -> None:
        if not self._silent:
            self.send(text.encode() + b"\r\n")

    def _alarm(self, code: int) -> None:
        self._queue.clear()
        self._homing_until = None
        self.state = "Alarm"
        self.coolant, self._ov_due = False, True  # GRBL's mc_reset() stops spindle and coolant
        self._out(f"ALARM:{code}")
        if code in CRITICAL_ALARMS:
            self._critical = True
            self._window_until = time.monotonic() + self.critical_window_s  # then "Reset to continue"
        elif code in SELF_RESET_ALARMS:
            self._soft_reset()

    def on_bytes(self, data: bytes, now_s: float) -> None:
        """Bytes from the driver: realtime characters act at once, lines are queued and answered."""
        with self.lock:
            self.on_idle(now_s)
            if self._silent:
                return
            for b in data:
                if b == ord("?"):
                    self._status()
                elif b == ord("!"):
                    if self.state in ("Run",):
                        self.state, self._hold_since = "Hold:0", now_s
                    elif self.state == "Jog":
                        self._queue.clear()
                        self.state = "Idle"
                elif b == ord("~"):
                    if self.state.startswith("Hold"):
                        self.state = "Run" if self._queue else "Idle"
                elif b == 0x18:
                    if self._window_until is not None:
                        self.resets_discarded += 1  # GRBL clears a pending reset when it blocks
                    else:
                        self._soft_reset()
                elif b == 0x85:
                    if self.state == "Jog":
                        self._queue.clear()
                        self.state = "Idle"
                elif b in (0x0A, 0x0D):
                    if b == 0x0A or self._line:
                        line = self._line.decode(errors="replace").strip().upper().replace(" ", "")
                        self._line.clear()
                        self._execute(line, now_s)
                elif b < 0x80:
                    self._line.append(b)

    def _soft_reset(self) -> None:
        self.resets += 1
        moving = self.state in ("Run", "Jog", "Home") or self.state.startswith("Hold")
        self._queue.clear()
        self._homing_until = None
        self._line.clear()
        self.coolant = False
        if moving:
            self._out("ALARM:3" if self.state != "Home" else "ALARM:6")
            self.state = "Alarm"
        self._critical = False
        self._ov_due = True
        self.send(BANNER)
        if self.state == "Alarm":
            self._out("[MSG:'$H'|'$X' to unlock]")

    def _status(self) -> None:
        self._reports += 1
        feed = self._queue[0][1] * 60.0 if self.state in ("Run", "Jog") and self._queue else 0.0
        parts = [self.state, f"MPos:0.000,0.000,{self.z_mm:.3f}", f"FS:{feed:.0f},0"]
        if self._reports % 10 == 0 or self._ov_due:
            parts.append("Ov:100,100,100")
            if self.coolant:
                parts.append("A:F")
            self._ov_due = False
        if self._reports % 7 == 0:
            parts.append("WCO:0.000,0.000,0.000")
        self._out("<" + "|".join(parts) + ">")

    def _execute(self, line: str, now_s: float) -> None:
        self.lines_received.append(line)
        if self._critical:
            return  # GRBL ignores input until reset after a critical alarm
        if not line:
            return self._out("ok")
        if line.startswith("$"):
            return self._system(line, now_s)
        if self.state == "Alarm" or self.state == "Home":
            return self._out("error:9")
        words = _WORD.findall(line)
        if "".join(f"{a}{b}" for a, b in words) != line:
            return self._out("error:1" if line[0].isalpha() else "error:2")
        target, motion = None, None
        for letter, value in words:
            v = float(value)
            if letter == "G":
                if v in (0, 1):
                    motion = int(v)
                elif v == 90:
                    self._absolute = True
                elif v == 91:
                    self._absolute = False
                elif v in (21, 94, 17, 54):
                    pass
                else:
                    return self._out("error:20")
            elif letter == "M":
                if v == 8:
                    self.coolant, self._ov_due = True, True
                elif v == 9:
                    self.coolant, self._ov_due = False, True
                elif v not in (3, 5):
                    return self._out("error:20")
            elif letter == "F":
                self._feed_mm_min = v
            elif letter == "Z":
                target = v
            elif letter in ("X", "Y"):
                pass
            else:
                return self._out("error:20")
        if target is not None:
            if motion == 1 and self._feed_mm_min <= 0:
                return self._out("error:22")
            base = self._queue[-1][0] if self._queue else self.z_mm
            z = target if self._absolute else base + target
            if self.settings[20] and not (-self.settings[132] <= z <= 0.0):
                return self._alarm(2)
            feed = self._feed_mm_min if motion == 1 else self.settings[112]
            self._queue.append((z, feed / 60.0))
            if self.state == "Idle":
                self.state = "Run"
        self._out("ok")

    def _system(self, line: str, now_s: float) -> None:
        if line == "$$":
            for k, v in sorted(self.settings.items()):
                self._out(f"${k}={v:.3f}" if isinstance(v, float) else f"${k}={v}")
            return self._out("ok")
        if line == "$X":
            if self.state == "Alarm":
                self.state = "Idle"
                self._out("[MSG:Caution: Unlocked]")
            return self._out("ok")
        if line == "$H":
            if not self.settings[22]:
                return self._out("error:5")
            if self.state not in ("Idle", "Alarm"):
                return self._out("error:8")
            self.state = "Home"
            self._homing_until = now_s + self.homing_time_s
            return  # 'ok' when the cycle completes
        if line.startswith("$J="):
            if self.state not in ("Idle", "Jog"):
                return self._out("error:9" if self.state == "Alarm" else "error:8")
            words = dict((a, float(b)) for a, b in _WORD.findall(line[3:]))
            if "Z" not in words or "F" not in words:
                return self._out("error:16")
            z = words["Z"] if words.get("G", 90) != 91 else self.z_mm + words["Z"]
            if self.settings[20] and not (-self.settings[132] <= z <= 0.0):
                return self._out("error:15")
            self._queue.append((z, words["F"] / 60.0))
            self.state = "Jog"
            return self._out("ok")
        m = re.fullmatch(r"\$(\d+)=([-+]?\d*\.?\d+)", line)
        if m:
            key = int(m.group(1))
            if key not in self.settings:
                return self._out("error:3")
            if self.state not in ("Idle", "Alarm"):
                return self._out("error:8")
            self.settings[key] = float(m.group(2)) if "." in m.group(2) or key >= 100 else int(m.group(2))
            return self._out("ok")
        if line in ("$G", "$#", "$I", "$N"):
            self._out("[GC:G0 G54 G17 G21 G90 G94 M5 M9 T0 F0 S0]" if line == "$G" else "[VER:1.1h.20190825:]")
            return self._out("ok")
        return self._out("error:3")

    def on_idle(self, now_s: float) -> None:
        """Advance motion and homing to ``now_s`` (monotonic seconds) and send due reports."""
        with self.lock:
            dt = 0.0 if self._last_s is None else min(now_s - self._last_s, 0.05)
            self._last_s = now_s
            if self._window_until is not None and now_s >= self._window_until:
                self._window_until = None
                self._out("[MSG:Reset to continue]")
            if self.state == "Home" and self._homing_until is not None and now_s >= self._homing_until:
                self._homing_until = None
                if self._fail_homing is not None:
                    code, self._fail_homing = self._fail_homing, None
                    return self._alarm(code)
                self.z_mm = 0.0
                self.state = "Idle"
                self._out("ok")
            elif (
                self.state == "Hold:0"
                and self._hold_since is not None
                and now_s - self._hold_since >= self.hold_decel_s
            ):
                self.state = "Hold:1"
            elif self.state in ("Run", "Jog"):
                while self._queue and dt > 0:
                    z, speed = self._queue[0]
                    step = speed * dt
                    if abs(z - self.z_mm) <= step:
                        dt -= abs(z - self.z_mm) / max(speed, 1e-9)
                        self.z_mm = z
                        self._queue.popleft()
                    else:
                        self.z_mm += step if z > self.z_mm else -step
                        dt = 0.0
                if not self._queue:
                    self.state = "Idle"


if __name__ == "__main__":  # python -m vertip.drivers.emulators.grbl: see emulators/process.py
    import sys

    from vertip.drivers.emulators.process import main

    sys.exit(main("grbl"))
