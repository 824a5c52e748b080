"""Run one emulator in its own process, as a real device is: another process, real bytes on a pty.

    python -m vertip.drivers.emulators.dxl_bus [--hardware FILE] [--baud BPS]
    python -m vertip.drivers.emulators.grbl [--hardware FILE]

The first stdout line is the pty path to put in the hardware file. Then each stdin line is a
command, answered by one JSON line on stdout: a fault (``inject_hardware_error 1 32``,
``vanish 3``, ``silence 1``, ``jam 2``, ``corrupt_replies 5``, ``trigger_alarm 1``,
``fail_next_homing 9``, ``disconnect``, ``power_cycle``) or ``state`` (what the device holds:
torque, errors, watchdog, position; GRBL state, Z, coolant). End of stdin (the parent died or
closed the pipe) stops the emulator and the process.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TextIO

if TYPE_CHECKING:
    from vertip.drivers.emulators.dxl_bus import DynamixelBusEmulator
    from vertip.drivers.emulators.grbl import GrblEmulator
    from vertip.drivers.hwconfig import HardwareConfig

COMMANDS = {
    "dxl": ("inject_hardware_error", "vanish", "silence", "jam", "corrupt_replies", "disconnect", "power_cycle"),
    "grbl": ("trigger_alarm", "fail_next_homing", "silence", "disconnect"),
}


def _arg(text: str) -> Any:
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return {"true": True, "false": False}.get(text.lower(), text)


def _dxl_state(emu: DynamixelBusEmulator) -> dict[str, Any]:
    with emu.lock:
        return {
            str(sid): {
                "torque_on": s.torque_on,
                "hardware_error": s.hardware_error,
                "bus_watchdog": s.table[98],
                "watchdog_trips": s.watchdog_trips,
                "position_ticks": round(s.position_ticks, 1),
                "goal_current": s.get(102, 2),
            }
            for sid, s in sorted(emu.servos.items())
        }


def _grbl_state(emu: GrblEmulator) -> dict[str, Any]:
    with emu.lock:
        return {
            "state": emu.state,
            "z_mm": round(emu.z_mm, 3),
            "coolant": emu.coolant,
            "resets": emu.resets,
            "resets_discarded": emu.resets_discarded,
            "lines": len(emu.lines_received),
        }


def device_priority(priority: int = 30) -> str:
    """Best effort: SCHED_FIFO above the console's control process (which runs at FIFO 20 when
    it may). A real servo or Uno has its own CPU; an emulator sharing ours must not wait behind
    the control thread's busy-polling of the serial port, or every reply would be late."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(priority, os.sched_get_priority_max(os.SCHED_FIFO))))
        return f"SCHED_FIFO {priority}"
    except (OSError, AttributeError) as exc:
        try:
            os.nice(-5)
        except OSError:
            pass
        return f"default scheduling ({exc})"


def serve(
    kind: str,
    emu: Any,
    state: Callable[[Any], dict[str, Any]],
    stdin: TextIO | None = None,
    stdout: TextIO | None = None,
) -> None:
    """Run ``emu`` and answer one JSON line per command line on ``stdin`` (``state`` or a fault
    injection named in ``COMMANDS``); the first line written is the emulator's pty path."""
    stdin, stdout = stdin or sys.stdin, stdout or sys.stdout
    sys.stderr.write(f"{kind} emulator: {device_priority()}\n")
    emu.start()  # its thread inherits the scheduling
    try:
        stdout.write(emu.port + "\n")
        stdout.flush()
        for line in stdin:
            words = line.split()
            if not words:
                continue
            name, args = words[0], [_arg(w) for w in words[1:]]
            try:
                if name == "state":
                    reply = {"ok": True, "result": state(emu)}
                elif name in COMMANDS[kind]:
                    getattr(emu, name)(*args)
                    reply = {"ok": True}
                else:
                    reply = {
                        "ok": False,
                        "error": f"unknown command {name!r}; known: state, {', '.join(COMMANDS[kind])}",
                    }
            except Exception as exc:  # a bad argument must not kill the device
                reply = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
            stdout.write(json.dumps(reply) + "\n")
            stdout.flush()
    finally:
        emu.stop()


def _config(path: str | None) -> HardwareConfig:
    from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config

    return load_hardware_config(path or EXAMPLE_PATH)


def main(kind: str, argv: list[str] | None = None) -> int:
    """Command line of ``python -m vertip.drivers.emulators.dxl_bus`` / ``.grbl`` (``kind`` "dxl" or
    "grbl"): start the emulator for a hardware file and serve commands on stdin. Returns the exit status.
    """
    p = argparse.ArgumentParser(
        prog=f"python -m vertip.drivers.emulators.{'dxl_bus' if kind == 'dxl' else 'grbl'}",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--hardware",
        default=None,
        metavar="FILE",
        help="preset the device to match this hardware TOML (default: drivers/hardware.example.toml)",
    )
    p.add_argument("--print-path", action="store_true", help="accepted for clarity: the path is always the first line")
    p.add_argument("--baud", type=int, default=None, help="dxl: answer only at this baud rate (default: any)")
    p.add_argument("--factory", action="store_true", help="dxl: factory EEPROM (mode 3, ids as configured)")
    args = p.parse_args(argv)
    cfg = _config(args.hardware)
    if kind == "dxl":
        from vertip.drivers.emulators.rig import bus_emulator_for

        emu = bus_emulator_for(cfg.dynamixel, taut_mm=1.5, configured=not args.factory)
        emu.baud_bps = args.baud
        serve(kind, emu, _dxl_state)
    else:
        from vertip.drivers.emulators.grbl import GrblEmulator

        s = cfg.slide
        span = max(abs(s.z_from_h(s.travel_mm[0])), abs(s.z_from_h(s.travel_mm[1])))
        serve(kind, GrblEmulator(settings={102: float(s.steps_per_mm), 132: float(span)}), _grbl_state)
    return 0
