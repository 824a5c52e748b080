"""`vertip doctor --hardware FILE`: check the real rig (or, with --emulate, emulated devices);
`vertip doctor --scan`: find the rig (ports, servos at each baud rate, GRBL boards) and print
a hardware-file snippet.

Loads and validates the hardware config, checks the ports exist, pings and reads every servo,
reads the GRBL slide state and settings, and grabs one camera frame (a virtual camera renders
one; an absent camera is reported, not failed). Nothing moves: torque stays off, no G-code
motion, the pump is not switched. Each failed check carries a ``hint`` (drivers/README.md
explains them). Exit code 0 when every check passes (``--scan``: when something was found).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from typing import Any


def register(subparsers) -> None:
    """Add ``vertip doctor`` to the CLI."""
    p = subparsers.add_parser("doctor", help="check the hardware rig (ports, servos, slide, cameras)")
    p.add_argument("--hardware", metavar="FILE", help="hardware TOML (see drivers/hardware.example.toml)")
    p.add_argument(
        "--scan",
        action="store_true",
        help="list serial ports, ping Dynamixel ids at the common baud rates, identify GRBL boards, "
        "print a hardware-file snippet",
    )
    p.add_argument(
        "--port",
        action="append",
        default=[],
        metavar="PATH",
        help="--scan: probe only these ports (ptys, /dev/serial/by-id/...; repeatable); default: every serial port",
    )
    p.add_argument(
        "--bauds",
        default=None,
        metavar="B1,B2",
        help="--scan: Dynamixel baud rates to try (default 1000000,57600,115200,2000000,3000000,4000000,9600)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument(
        "--configure",
        action="store_true",
        help="write the servo EEPROM setup (torque off) and GRBL $20/$22/$102/$132 where they differ",
    )
    p.add_argument(
        "--emulate",
        action="store_true",
        help="start the device emulators and point the config's ports at them (--scan: scan the emulators' ports, six "
        "factory-set servos and a GRBL board, to see what a found rig looks like)",
    )
    p.set_defaults(func=run)


HINTS = {
    "config": "fix the key the message names (drivers/hardware.example.toml lists every key)",
    "ports": "device not plugged in or another name: run `vertip doctor --scan`; check permissions (dialout group)",
    "dynamixel": "handshake: power (12 V), ids and baud (`--scan`); setup differs: `vertip doctor --configure`; "
    "hardware error: free the cable, then reboot the servo",
    "slide": "no banner: wrong port or not GRBL 1.1 at 115200; settings differ: `vertip doctor --configure`",
    "camera": 'RealSense not found: USB 3 port and cable; or set [camera] kind = "virtual" / "absent"',
    "endoscope": "OpenCV cannot open the device index/path; remove [endoscope] if there is none",
}


def _check(checks: list, name: str, fn: Callable[[], tuple[str, dict]]) -> bool:
    t0 = time.monotonic()
    try:
        summary, detail = fn()
        checks.append({"name": name, "ok": True, "summary": summary, "detail": detail})
        ok = True
    except Exception as exc:  # report every failure, never stop the doctor
        checks.append(
            {
                "name": name,
                "ok": False,
                "summary": f"{type(exc).__name__}: {exc}",
                "detail": {},
                "hint": HINTS.get(name, ""),
            }
        )
        ok = False
    checks[-1]["elapsed_s"] = round(time.monotonic() - t0, 3)
    return ok


def diagnose(path: str, *, emulate: bool = False, configure: bool = False) -> dict[str, Any]:
    """Check the rig in a hardware TOML (ports, servos, slide, cameras; emulated with ``emulate``); returns the report
    with ``ok`` and each check."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.hwconfig import load_hardware_config

    report: dict[str, Any] = {"config": path, "emulated": emulate, "actions": [], "checks": []}
    checks = report["checks"]
    holder: dict[str, Any] = {}

    def load():
        holder["cfg"] = cfg = load_hardware_config(path, DEFAULT_GEOMETRY)
        return (
            f"{len(cfg.dynamixel.cables)} cables, slide travel {list(cfg.slide.travel_mm)} mm",
            {"servo_ids": list(cfg.dynamixel.servo_ids)},
        )

    if not _check(checks, "config", load):
        report["ok"] = False
        return report
    rig = None
    if emulate:
        from vertip.drivers.emulators.rig import EmulatedRig

        rig = EmulatedRig(holder["cfg"]).start()
        holder["cfg"] = rig.config
        report["actions"] = list(rig.actions)
    cfg = holder["cfg"]
    try:
        _check(checks, "ports", lambda: _ports(cfg))
        _check(checks, "dynamixel", lambda: _dynamixel(cfg, DEFAULT_GEOMETRY, configure))
        _check(checks, "slide", lambda: _slide(cfg, configure))
        _check(checks, "camera", lambda: _camera(cfg, rig))
        if cfg.endoscope is not None:
            _check(checks, "endoscope", lambda: _endoscope(cfg))
    finally:
        if rig is not None:
            rig.stop()
            report["emulators_stopped"] = True
    report["ok"] = all(c["ok"] for c in checks)
    return report


def _ports(cfg):
    missing = [p for p in (cfg.dynamixel.port, cfg.slide.port) if not os.path.exists(p)]
    if missing:
        raise FileNotFoundError(f"port(s) not found: {missing}")
    return f"{cfg.dynamixel.port}, {cfg.slide.port} exist", {}


def _dynamixel(cfg, geometry, configure=False):
    from vertip.drivers.dynamixel import DynamixelCables

    bus = DynamixelCables(cfg.dynamixel, geometry)
    bus.open(check_setup=False)  # handshake, torque off, watchdog error cleared
    configured = []
    with bus:
        if configure and bus.setup_problems:
            configured = [f"servo {s}: {t}" for s, t in bus.setup_problems]
            bus.configure()  # EEPROM: mode 5, current limit, return delay, shutdown mask (torque off)
        raw = bus.read_raw(raise_on_fault=False)
        servos = []
        for i, info in enumerate(bus.servo_info):
            servos.append(
                {
                    "id": info.servo_id,
                    "model": info.model_number,
                    "firmware": info.firmware,
                    "position_ticks": int(raw.position_ticks[i]),
                    "current_ma": round(float(raw.current_units[i]) * 2.69, 1),
                    "temperature_c": float(raw.temperature_c[i]),
                    "voltage_v": round(float(raw.voltage_v[i]), 1),
                    "hardware_error": raw.hardware_error[i],
                }
            )
        problems = [f"servo {s}: {t}" for s, t in bus.setup_problems]
        faults = [s["id"] for s in servos if s["hardware_error"]]
    if problems or faults:
        raise RuntimeError("; ".join(problems + [f"hardware error on servo {f}" for f in faults]))
    note = f", configured ({len(configured)} setting(s) written)" if configured else ""
    return (
        f"{len(servos)}/{len(cfg.dynamixel.cables)} servos XM430-W350 answer, setup ok{note}, torque off",
        {"servos": servos, "configured": configured, "watchdog_recovered": list(bus.watchdog_recovered)},
    )


def _slide(cfg, configure=False):
    from vertip.drivers.grbl import GrblSlide

    slide = GrblSlide(cfg.slide)
    slide.open(check_setup=False)
    try:
        if configure and slide.setup_problems:
            slide.configure()
        st = slide.state()
        pump = slide.pump()
        pump_on = pump.is_on()
        problems = list(slide.setup_problems)
        detail = {
            "status": st.status,
            "grbl_state": slide.raw_status().state,
            "h_mm": st.position_mm,
            "alarm": st.alarm,
            "pump_on": pump_on,
            "settings_problems": problems,
            "banners": slide.link.stats["banners"],
        }
    finally:
        slide.close()
    if problems:
        raise RuntimeError("; ".join(problems))
    return (
        f"GRBL answers: {detail['grbl_state']}, h = {st.position_mm:.3f} mm, pump {'on' if pump_on else 'off'}",
        detail,
    )


def _wait_frame(cam, timeout_s: float):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        f = cam.latest()
        if f is not None:
            return f
        time.sleep(0.02)
    raise TimeoutError(f"no frame within {timeout_s:.1f} s ({cam.error or 'no error reported'})")


def _camera(cfg, rig):
    from vertip.drivers.cameras import RealSenseCamera

    if cfg.camera.kind == "absent":
        return "absent: the console runs open loop (no tracking, no closed-loop runs)", {"kind": "absent"}
    if cfg.camera.kind == "virtual":
        return _virtual_camera(cfg)

    cam = RealSenseCamera(cfg.camera, source_factory=rig.camera_factory if rig is not None else None)
    cam.open()
    try:
        f = _wait_frame(cam, 3.0 * cfg.camera.frame_timeout_s + 2.0)
    finally:
        cam.close()
    valid = f.depth_mm[f.depth_mm > 0]
    med = float(valid.mean()) if valid.size else 0.0
    # said explicitly: without the bead the camera calibration's bias stays in every measurement
    ref = "reference marker on the mount" if cfg.camera.reference_marker else "no reference marker"
    return (
        f"frame {f.color_rgb.shape[1]}x{f.color_rgb.shape[0]}, depth mean {med:.0f} mm, "
        f"fx {f.intrinsics.fx:.1f}, {ref}",
        {
            "seq": f.seq,
            "depth_valid_fraction": round(valid.size / f.depth_mm.size, 3),
            "depth_mean_mm": med,
            "reference_marker": cfg.camera.reference_marker,
        },
    )


def _virtual_camera(cfg):
    import json

    import numpy as np

    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.tracking import MarkerTracker
    from vertip.drivers.virtual_camera import VIRTUAL_CALIBRATION_PATH, VirtualCamera

    pose = np.asarray(json.loads(VIRTUAL_CALIBRATION_PATH.read_text())["camera_to_rcm"], float)
    cam = VirtualCamera(
        cfg.camera, DEFAULT_GEOMETRY, lambda: (np.zeros(DEFAULT_GEOMETRY.n_cables), 0.0), pose_source=lambda: pose
    )
    cam.open()
    try:
        f = _wait_frame(cam, 3.0)
    finally:
        cam.close()
    seen = sorted(MarkerTracker(pose, intrinsics=cam.intrinsics).track(f).points_mm)
    if len(seen) < 4:
        raise RuntimeError(f"virtual camera rendered a frame but the tracker saw only {seen}")
    return (
        f"virtual: renders from the measured cables, tracker sees {len(seen)} markers "
        f"(pass --camera-calibration {VIRTUAL_CALIBRATION_PATH.name})",
        {"kind": "virtual", "markers": seen},
    )


def _endoscope(cfg):
    from vertip.drivers.cameras import OpenCVCamera

    cam = OpenCVCamera(cfg.endoscope)
    cam.open()
    try:
        f = _wait_frame(cam, 3.0 * cfg.endoscope.frame_timeout_s + 2.0)
    finally:
        cam.close()
    return f"colour frame {f.color_rgb.shape[1]}x{f.color_rgb.shape[0]}", {"seq": f.seq}


def _print_text(report: dict, out) -> None:
    out.write(f"vertip doctor: {report['config']}{' (emulated)' if report['emulated'] else ''}\n")
    for a in report["actions"]:
        out.write(f"  emulate: {a}\n")
    for c in report["checks"]:
        out.write(f"[{' OK ' if c['ok'] else 'FAIL'}] {c['name']:<10} {c['summary']}\n")
        if not c["ok"] and c.get("hint"):
            out.write(f"         hint: {c['hint']}\n")
        for s in c["detail"].get("servos", []):
            out.write(
                f"         servo {s['id']:>3}: fw {s['firmware']}, pos {s['position_ticks']} ticks, "
                f"{s['current_ma']} mA, {s['temperature_c']:.0f} C, {s['voltage_v']} V, hw error {s['hardware_error']}\n"  # noqa: E501
            )
    if report.get("emulators_stopped"):
        out.write("  emulate: stopped the emulators\n")
    out.write("all checks passed\n" if report["ok"] else "some checks FAILED\n")


def _print_scan(report: dict, out) -> None:
    out.write(f"serial ports ({len(report['ports'])}):\n")
    for p in report["ports"]:
        out.write(f"  {p['device']:<28} {p['description']} {p['hwid']}\n".rstrip() + "\n")
    for b in report["buses"]:
        ids = ", ".join(f"{s['servo_id']} ({s['model']} fw {s['firmware']})" for s in b["servos"])
        out.write(f"dynamixel on {b['port']} at {b['baud_bps']} bps: {len(b['servos'])} servo(s): {ids}\n")
    for g in report["grbl"]:
        out.write(
            f"GRBL {g['version']} on {g['port']} ($102={g['settings'].get(102)}, $132={g['settings'].get(132)})\n"
        )
    if not report["buses"] and not report["grbl"]:
        out.write("no servo or GRBL board found\n")
    out.write("\nhardware-file snippet:\n" + report["snippet"])


def run_scan(args: argparse.Namespace) -> int:
    """Scan serial ports for Dynamixel buses and GRBL boards and print them; exit code 0 when something was found, else
    1."""
    from vertip.drivers.scan import SCAN_BAUDS, scan

    bauds = SCAN_BAUDS if not args.bauds else tuple(int(b) for b in args.bauds.split(","))
    if getattr(args, "emulate", False):
        from vertip.drivers.emulators import DynamixelBusEmulator, GrblEmulator

        # factory-set servos (57600 bps) and a GRBL Uno on ptys: the scan finds them as it would the rig
        with (
            DynamixelBusEmulator([1, 2, 3, 4, 5, 6], configured=False, baud_bps=57_600) as bus,
            GrblEmulator(baud_bps=115_200) as grbl,
        ):
            report = scan([bus.port, grbl.port, *(args.port or [])], bauds=bauds).to_dict()
    else:
        report = scan(args.port, bauds=bauds).to_dict()
    if args.json:
        json.dump(report, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        _print_scan(report, sys.stdout)
    return 0 if report["buses"] or report["grbl"] else 1


def run(args: argparse.Namespace) -> int:
    """``vertip doctor``: scan or diagnose and print the report; exit code 0 when ok, 1 when a check failed, 2 without
    --hardware/--scan."""
    if args.scan:
        return run_scan(args)
    if not args.hardware:
        print("vertip doctor: give --hardware FILE (check a rig) or --scan (find one)", file=sys.stderr)
        return 2
    report = diagnose(args.hardware, emulate=args.emulate, configure=args.configure)
    if args.json:
        json.dump(report, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        _print_text(report, sys.stdout)
    return 0 if report["ok"] else 1
