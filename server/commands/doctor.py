"""`vertip doctor --hardware FILE`: check the real rig (or, with --emulate, emulated devices).

Loads and validates the hardware config, checks the ports exist, pings and reads every servo,
reads the GRBL slide state and settings, and grabs one camera frame. Nothing moves: torque
stays off, no G-code motion, the pump is not switched. Exit code 0 when every check passes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any, Callable


def register(subparsers) -> None:
    p = subparsers.add_parser("doctor", help="check the hardware rig (ports, servos, slide, cameras)")
    p.add_argument("--hardware", required=True, metavar="FILE", help="hardware TOML (see drivers/hardware.example.toml)")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.add_argument("--emulate", action="store_true",
                   help="start the device emulators and point the config's ports at them")
    p.set_defaults(func=run)


def _check(checks: list, name: str, fn: Callable[[], tuple[str, dict]]) -> bool:
    t0 = time.monotonic()
    try:
        summary, detail = fn()
        checks.append({"name": name, "ok": True, "summary": summary, "detail": detail})
        ok = True
    except Exception as exc:  # report every failure, never stop the doctor
        checks.append({"name": name, "ok": False, "summary": f"{type(exc).__name__}: {exc}", "detail": {}})
        ok = False
    checks[-1]["elapsed_s"] = round(time.monotonic() - t0, 3)
    return ok


def diagnose(path: str, *, emulate: bool = False) -> dict[str, Any]:
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.hwconfig import load_hardware_config

    report: dict[str, Any] = {"config": path, "emulated": emulate, "actions": [], "checks": []}
    checks = report["checks"]
    holder: dict[str, Any] = {}

    def load():
        holder["cfg"] = cfg = load_hardware_config(path, DEFAULT_GEOMETRY)
        return (f"{len(cfg.dynamixel.cables)} cables, slide travel {list(cfg.slide.travel_mm)} mm",
                {"servo_ids": list(cfg.dynamixel.servo_ids)})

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
        _check(checks, "dynamixel", lambda: _dynamixel(cfg, DEFAULT_GEOMETRY))
        _check(checks, "slide", lambda: _slide(cfg))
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


def _dynamixel(cfg, geometry):
    from vertip.drivers.dynamixel import DynamixelCables

    with DynamixelCables(cfg.dynamixel, geometry) as bus:  # open(): handshake, torque off
        raw = bus.read_raw(raise_on_fault=False)
        servos = []
        for i, info in enumerate(bus.servo_info):
            servos.append({"id": info.servo_id, "model": info.model_number, "firmware": info.firmware,
                           "position_ticks": int(raw.position_ticks[i]),
                           "current_ma": round(float(raw.current_units[i]) * 2.69, 1),
                           "temperature_c": float(raw.temperature_c[i]), "voltage_v": round(float(raw.voltage_v[i]), 1),
                           "hardware_error": raw.hardware_error[i]})
        problems = [f"servo {s}: {t}" for s, t in bus.setup_problems]
        faults = [s["id"] for s in servos if s["hardware_error"]]
    if problems or faults:
        raise RuntimeError("; ".join(problems + [f"hardware error on servo {f}" for f in faults]))
    return (f"{len(servos)}/{len(cfg.dynamixel.cables)} servos XM430-W350 answer, setup ok, torque off",
            {"servos": servos})


def _slide(cfg):
    from vertip.drivers.grbl import GrblSlide

    slide = GrblSlide(cfg.slide)
    slide.open(check_setup=False)
    try:
        st = slide.state()
        pump = slide.pump()
        pump_on = pump.is_on()
        problems = list(slide.setup_problems)
        detail = {"status": st.status, "grbl_state": slide.raw_status().state, "h_mm": st.position_mm,
                  "alarm": st.alarm, "pump_on": pump_on, "settings_problems": problems,
                  "banners": slide.link.stats["banners"]}
    finally:
        slide.close()
    if problems:
        raise RuntimeError("; ".join(problems))
    return f"GRBL answers: {detail['grbl_state']}, h = {st.position_mm:.3f} mm, pump {'on' if pump_on else 'off'}", detail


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

    cam = RealSenseCamera(cfg.camera, source_factory=rig.camera_factory if rig is not None else None)
    cam.open()
    try:
        f = _wait_frame(cam, 3.0 * cfg.camera.frame_timeout_s + 2.0)
    finally:
        cam.close()
    valid = f.depth_mm[f.depth_mm > 0]
    med = float(valid.mean()) if valid.size else 0.0
    return (f"frame {f.color_rgb.shape[1]}x{f.color_rgb.shape[0]}, depth mean {med:.0f} mm, fx {f.intrinsics.fx:.1f}",
            {"seq": f.seq, "depth_valid_fraction": round(valid.size / f.depth_mm.size, 3), "depth_mean_mm": med})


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
        for s in c["detail"].get("servos", []):
            out.write(f"         servo {s['id']:>3}: fw {s['firmware']}, pos {s['position_ticks']} ticks, "
                      f"{s['current_ma']} mA, {s['temperature_c']:.0f} C, {s['voltage_v']} V, hw error {s['hardware_error']}\n")
    if report.get("emulators_stopped"):
        out.write("  emulate: stopped the emulators\n")
    out.write("all checks passed\n" if report["ok"] else "some checks FAILED\n")


def run(args: argparse.Namespace) -> int:
    report = diagnose(args.hardware, emulate=args.emulate)
    if args.json:
        json.dump(report, sys.stdout, indent=2, default=str)
        sys.stdout.write("\n")
    else:
        _print_text(report, sys.stdout)
    return 0 if report["ok"] else 1
