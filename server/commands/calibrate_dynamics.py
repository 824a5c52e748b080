"""`vertip calibrate dynamics`: identify the robot's lag, play, slack and model corrections.

    vertip calibrate dynamics --from-sim [--scenario random:3] [--seed 0] --out DYN.json
    vertip calibrate dynamics --hardware FILE --camera-calibration CAM.json [--cable-calibration CAB.json] \
                              --out DYN.json --yes

Both run the same ~21 s open-loop motion (core/identification.py) at 20 Hz through the rig's
drivers and the marker tracker, then fit the deviation model to the measured markers. The file
holds {"dynamics": DynamicsCalibration, ...}; `controller_setup` turns it into the default law's
geometry and compensation. From the simulator the report also gives the plant's true values.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import ConfigError, InvalidInputError
from vertip.core.identification import DynamicsCalibration, IdentificationRecord, fit_dynamics, identification_motion

SETTLE_S = 2.0
TAIL_S = 0.5


def add_parser(sub) -> None:
    """Add ``vertip calibrate dynamics`` to the ``calibrate`` sub-commands."""
    d = sub.add_parser(
        "dynamics",
        help="identify lag, cable play/slack and model corrections (moves the robot)",
        description="Run a ~21 s open-loop identification motion, track the markers and fit the "
        "robot's deviations from the nominal model; the default law uses the file.",
    )
    src = d.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-sim", action="store_true", help="run on the simulator (no hardware)")
    src.add_argument("--hardware", metavar="FILE", help="hardware TOML of the real rig")
    d.add_argument("--scenario", default="paper", help="--from-sim: plant scenario (paper, cosserat, random:SEED, ...)")
    d.add_argument("--seed", type=int, default=0, help="--from-sim: simulator seed (camera noise)")
    d.add_argument("--camera-calibration", metavar="CAM.json", help="--hardware: camera_to_rcm file")
    d.add_argument("--cable-calibration", metavar="CAB.json", help="--hardware: cable zeros file")
    d.add_argument("--scale", type=float, default=1.0, help="shrink the motion (0 < scale <= 1.5; default 1)")
    d.add_argument("--yes", action="store_true", help="--hardware: really move the robot")
    d.add_argument("--out", required=True, metavar="DYN.json", help="dynamics calibration file to write")
    d.add_argument("--json", action="store_true", help="print the report as JSON")
    d.set_defaults(func=run_dynamics)


class _ManualClock:
    def __init__(self, t0: float = 0.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t


def collect(
    rig,
    geometry: RobotGeometry,
    *,
    now: Callable[[], float],
    wait_until: Callable[[float], None],
    rate_hz: float = 20.0,
    scale: float = 1.0,
) -> IdentificationRecord:
    """Drive the identification motion through the rig's drivers (opened, torque on, slide homed)
    and track every new camera frame. Returns the goals actually sent and the measurements."""
    from vertip.server.pipeline import make_tracker

    motion = identification_motion(geometry, rate_hz=rate_hz, scale=scale)
    # the control step's tracker: the fit sees the markers as the loop will (reference-corrected or not),
    # so the model does not absorb a camera bias the loop no longer has
    tracker = make_tracker(geometry, rig)
    rig.actuators.write_displacements(motion.q_mm[0])
    rig.slide.move_to(float(motion.h_mm[0]), 50.0)
    t0 = now()
    t_start = t0 + SETTLE_S
    t_cmd, q_sent, h_sent, meas = [], [], [], []
    last_seq = -1

    def grab(keep: bool = True) -> None:
        nonlocal last_seq
        frame = rig.camera.latest()
        if frame is not None and frame.seq != last_seq:
            last_seq = frame.seq
            m = tracker.track(frame)
            if keep:
                meas.append(m)

    for k in range(int(SETTLE_S * rate_hz)):  # while it settles: the reference correction settles too
        wait_until(t0 + k / rate_hz)
        grab(keep=False)

    n = len(motion.t_s)
    n_tail = int(round(TAIL_S * rate_hz))
    for k in range(n + n_tail):
        wait_until(t_start + k / rate_hz)
        if k < n:
            sent = rig.actuators.write_displacements(motion.q_mm[k])
            h = rig.slide.move_to(float(motion.h_mm[k]), 50.0)
            t_cmd.append(now())
            q_sent.append(np.asarray(sent, float))
            h_sent.append(float(h))
        grab()
    return IdentificationRecord(np.array(t_cmd), np.array(q_sent), np.array(h_sent), tuple(meas))


def identify_sim(geometry: RobotGeometry, scenario: str, *, seed: int = 0, scale: float = 1.0):
    """Identification on the simulator with a manual clock (faster than real time).
    Returns (calibration, the plant's true parameters, the record)."""
    from vertip.drivers.sim import make_sim_rig

    clock = _ManualClock()
    rig = make_sim_rig(geometry, scenario=scenario, seed=seed, clock=clock, with_endoscope=False)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 6.0

    def wait_until(t: float) -> None:
        clock.t = max(clock.t, t)

    record = collect(rig, geometry, now=clock, wait_until=wait_until, scale=scale)
    cal = fit_dynamics(geometry, record)
    truth = None if rig.world is None else getattr(rig.world.plant, "params", None)
    return cal, truth, record


def identify_hardware(args, geometry: RobotGeometry, report: dict) -> tuple[DynamicsCalibration, IdentificationRecord]:
    """The same motion on the real rig in real time; torque off on every exit path."""
    from vertip.drivers.hardware import make_hardware_rig
    from vertip.drivers.hwconfig import load_hardware_config
    from vertip.server.app import _load_camera_to_rcm

    hw = load_hardware_config(args.hardware, geometry)
    rig = make_hardware_rig(hw, geometry)
    rig.camera_to_rcm = _load_camera_to_rcm(args.camera_calibration)
    opened = []
    try:
        for dev in rig.devices():
            dev.open()
            opened.append(dev)
        if args.cable_calibration:
            from vertip.drivers.zeroing import apply_calibration, load_calibration

            apply_calibration(rig.actuators, load_calibration(args.cable_calibration))
        rig.slide.home()
        deadline = time.monotonic() + 60.0
        while rig.slide.state().status == "homing":
            if time.monotonic() > deadline:
                raise InvalidInputError("slide homing did not finish within 60 s")
            time.sleep(0.05)
        rig.actuators.set_torque(True)
        report["actions"] = ["opened", "homed", "torque on"]

        def wait_until(t: float) -> None:
            time.sleep(max(0.0, t - time.monotonic()))

        record = collect(rig, geometry, now=time.monotonic, wait_until=wait_until, scale=args.scale)
    finally:
        errors = []
        for dev in reversed(opened):
            try:
                dev.close()  # the cable bus turns torque off on close
            except Exception as exc:  # collect, try every device
                errors.append(f"{type(dev).__name__}: {exc}")
        if errors:
            report["close_errors"] = errors
    return fit_dynamics(geometry, record), record


def load_dynamics_file(path: str) -> DynamicsCalibration:
    """Read a `vertip calibrate dynamics` file (ConfigError naming the file on any problem)."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        return DynamicsCalibration.from_dict(data["dynamics"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(
            f'dynamics calibration {path}: {exc}; expected JSON {{"dynamics": {{...}}}} '
            "written by `vertip calibrate dynamics`"
        ) from None


def truth_table(cal: DynamicsCalibration, truth) -> dict[str, dict[str, float]]:
    """Identified vs true value per parameter (sim plants of the PcPlant family only)."""
    if truth is None or not hasattr(truth, "lag_s") or not hasattr(truth, "hysteresis_mm"):
        return {}
    out = {}
    for name in (
        "radius_scale",
        "coupling",
        "slack_mm",
        "hysteresis_mm",
        "lag_s",
        "gravity_rad",
        "slide_offset_mm",
        "curvature_skew",
    ):
        out[name] = {"identified": float(getattr(cal, name)), "true": float(getattr(truth, name))}
    for i in range(2):
        out[f"length_delta_{i + 1}_mm"] = {
            "identified": float(cal.length_delta_mm[i]),
            "true": float(truth.length_delta_mm[i]),
        }
    return out


def run_dynamics(args: argparse.Namespace) -> int:
    """Run the open-loop identification motion (simulator or, with ``--yes``, the rig), fit the dynamics and write the
    file; returns 0, or 2 when refused or the fit fails."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.plants.registry import parse_scenario

    def say(text: str) -> None:
        import sys

        print(text, file=sys.stderr if args.json else sys.stdout, flush=True)

    def refuse(msg: str) -> int:
        import sys

        print(f"vertip calibrate: error: {msg}", file=sys.stderr)
        return 2

    if not (math.isfinite(args.scale) and 0 < args.scale <= 1.5):
        return refuse("--scale must be in (0, 1.5]")
    report: dict[str, Any] = {"ok": False, "out": args.out, "source": "sim" if args.from_sim else "hardware"}
    c0 = time.process_time()
    if args.from_sim:
        scen = parse_scenario(args.scenario).name
        report["scenario"] = scen
        say(f"identification motion on the simulator ({scen}), manual clock ...")
        cal, truth, record = identify_sim(DEFAULT_GEOMETRY, scen, seed=args.seed, scale=args.scale)
        report["truth"] = truth_table(cal, truth)
    else:
        if not args.camera_calibration:
            return refuse("--hardware needs --camera-calibration CAM.json (the tracker maps markers with it)")
        if not args.yes:
            say(
                "would run the 21 s identification motion open loop (slow circle, fast circle, reversals, steps; "
                f"scale {args.scale}) after homing the slide; torque goes off at the end and on any error"
            )
            return refuse("refusing to move the robot without --yes (nothing was opened or moved)")
        cal, record = identify_hardware(args, DEFAULT_GEOMETRY, report)
    report["dynamics"] = cal.to_dict()
    report["cpu_s"] = time.process_time() - c0
    say(
        f"identified: lag {cal.lag_s * 1e3:.0f} ms, play {cal.hysteresis_mm:.3f} mm, slack {cal.slack_mm:.3f} mm, "
        f"radius x{cal.radius_scale:.3f}, lengths {np.round(cal.length_delta_mm, 2).tolist()} mm, coupling "
        f"{cal.coupling:.3f}, sag {cal.gravity_rad:.3f} rad, slide offset {cal.slide_offset_mm:.2f} mm; marker fit "
        f"{cal.residual_rms_mm:.2f} mm RMS (nominal model {cal.residual_rms_nominal_mm:.2f} mm), {cal.n_frames} frames"
    )
    doc = {
        "dynamics": cal.to_dict(),
        "created_utc": datetime.now(UTC).isoformat(timespec="seconds"),
        "source": report["source"],
    }
    if args.from_sim:
        doc["scenario"] = report["scenario"]
        doc["truth"] = report["truth"]
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    load_dynamics_file(args.out)  # the file reads back the way the console will read it
    report["ok"] = True
    say(f"wrote {args.out}")
    if args.json:
        import sys

        json.dump(report, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
    return 0
