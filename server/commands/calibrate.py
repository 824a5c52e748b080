"""`vertip calibrate`: produce the two files `vertip serve --hardware` reads.

    vertip calibrate camera --images DIR --board-pose BOARD.json --out CAM.json
    vertip calibrate camera --from-sim --out CAM.json          # no hardware: rendered board images
    vertip calibrate cables --hardware FILE --out CAB.json --yes [--emulate]
    vertip calibrate dynamics --from-sim [--scenario S] --out DYN.json   # see calibrate_dynamics.py

camera: ChArUco images -> core/calibration.py -> {"camera_to_rcm": 4x4, ...} (the format
server/app.py `_load_camera_to_rcm` reads; the extra keys are the timestamp and the report).
cables: drivers/zeroing.py step machine on the servo bus -> `Calibration.save` (the format
`load_calibration` reads). Torque goes off on every exit path; nothing moves without --yes.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import signal
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.errors import ConfigError, InvalidInputError, VertipError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
SIM_MAX_ERROR_MM = 2.0
SIM_MAX_ERROR_DEG = 0.5


def register(subparsers) -> None:
    """Add ``vertip calibrate camera`` and ``vertip calibrate cables`` (and ``dynamics``) to the CLI."""
    p = subparsers.add_parser(
        "calibrate",
        help="calibrate the real rig: camera pose (ChArUco) and cable zeros",
        description="Write the --camera-calibration and --cable-calibration files for `vertip serve`.",
    )
    sub = p.add_subparsers(dest="calibrate_what", required=True)

    c = sub.add_parser(
        "camera",
        help="camera-to-RCM pose from ChArUco board images",
        description="Pool the ChArUco corners of still images of the board (fixed at a surveyed "
        "pose in the RCM frame) into one PnP and write camera_to_rcm.",
    )
    src = c.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", nargs="+", metavar="DIR_OR_FILE", help="PNG/JPEG images or folders of them")
    src.add_argument(
        "--from-sim",
        action="store_true",
        help="render the board with the simulated camera and check the pose against the sim's truth",
    )
    c.add_argument(
        "--board",
        default=None,
        metavar="COLSxROWS,SQUARE_MM,MARKER_MM[,DICT]",
        help="ChArUco board (default 5x7,20,15,DICT_4X4_50, the sim's board)",
    )
    c.add_argument(
        "--board-pose",
        default=None,
        metavar="FILE",
        help='JSON {"board_to_rcm": 4x4} (p_rcm = H @ p_board), the surveyed board pose; required with --images',
    )
    c.add_argument(
        "--intrinsics",
        default=None,
        metavar="FX,FY,CX,CY",
        help="colour intrinsics in px (default the D435 640x480 nominal 615,615,320,240)",
    )
    c.add_argument("--min-images", type=int, default=3, help="images in which the board must be found (default 3)")
    c.add_argument("--max-rms-px", type=float, default=1.0, help="refuse above this reprojection RMS (default 1.0 px)")
    c.add_argument("--force", action="store_true", help="write the file even if the reprojection error is too high")
    c.add_argument("--sim-images", type=int, default=4, help="--from-sim: number of frames (default 4)")
    c.add_argument("--sim-scenario", default="paper", help="--from-sim: simulator scenario (default paper)")
    c.add_argument("--seed", type=int, default=0, help="--from-sim: simulator seed")
    c.add_argument(
        "--save-images",
        default=None,
        metavar="DIR",
        help="--from-sim: also save the rendered PNGs and board_pose.json there",
    )
    c.add_argument("--out", required=True, metavar="CAM.json", help="camera calibration file to write")
    c.add_argument("--json", action="store_true", help="print the report as JSON")
    c.set_defaults(func=run_camera)

    k = sub.add_parser(
        "cables",
        help="pretension zeroing of the six cables (moves the servos: needs --yes)",
        description="Pull each cable in until its current shows tension, back off, record the zero.",
    )
    k.add_argument(
        "--hardware", required=True, metavar="FILE", help="hardware TOML (see drivers/hardware.example.toml)"
    )
    k.add_argument("--out", required=True, metavar="CAB.json", help="cable calibration file to write")
    k.add_argument(
        "--emulate", action="store_true", help="run on the device emulators (ports rewritten, as doctor does)"
    )
    k.add_argument("--yes", action="store_true", help="really move the servos (without it: print the plan, exit 2)")
    k.add_argument("--step-mm", type=float, default=None, help="pull per step (default drivers' ZeroingParams)")
    k.add_argument("--threshold-ma", type=float, default=None, help="tension current that means taut")
    k.add_argument("--back-off-mm", type=float, default=None, help="slack given back after the taut point")
    k.add_argument("--max-pull-mm", type=float, default=None, help="give up on a cable after pulling this much")
    k.add_argument("--rate-hz", type=float, default=50.0, help="zeroing steps per second (default 50)")
    k.add_argument("--timeout-s", type=float, default=120.0, help="give up after this long (default 120 s)")
    k.add_argument("--json", action="store_true", help="print the report as JSON")
    k.set_defaults(func=run_cables)

    from .calibrate_dynamics import add_parser as add_dynamics

    add_dynamics(sub)


def _now_utc() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _emit(args, text: str) -> None:
    # with --json the only stdout is the JSON document; progress goes to stderr
    print(text, file=sys.stderr if args.json else sys.stdout, flush=True)


def _refuse(message: str) -> int:
    print(f"vertip calibrate: error: {message}", file=sys.stderr)
    return 2


def _finish(args, report: dict, code: int) -> int:
    if args.json:
        json.dump(report, sys.stdout, indent=2, default=float)
        sys.stdout.write("\n")
    return code


# ---- camera ---------------------------------------------------------------------------------


def parse_board(text: str | None):
    """``--board COLSxROWS,SQUARE_MM,MARKER_MM[,DICT]`` -> BoardSpec (mm); the default board for None. Raises
    InvalidInputError for a bad spec."""
    import cv2

    from vertip.core.calibration import DEFAULT_BOARD, BoardSpec

    if text is None:
        return DEFAULT_BOARD
    parts = [s.strip() for s in text.split(",")]
    try:
        cols, rows = (int(v) for v in parts[0].lower().split("x"))
        square, marker = float(parts[1]), float(parts[2])
    except (ValueError, IndexError):
        raise InvalidInputError(f"--board {text!r}: expected COLSxROWS,SQUARE_MM,MARKER_MM[,DICT]") from None
    dictionary = DEFAULT_BOARD.dictionary
    if len(parts) > 3:
        name = parts[3].upper()
        if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
            raise InvalidInputError(f"--board: unknown ArUco dictionary {parts[3]!r} (e.g. DICT_4X4_50)")
        dictionary = getattr(cv2.aruco, name)
    if cols < 2 or rows < 2 or not (0 < marker < square) or not np.isfinite(square):
        raise InvalidInputError(f"--board {text!r}: need >= 2x2 squares and 0 < marker_mm < square_mm")
    return BoardSpec(squares=(cols, rows), square_mm=square, marker_mm=marker, dictionary=dictionary)


def parse_intrinsics(text: str | None, width: int, height: int):
    """``--intrinsics FX,FY,CX,CY`` (px) for images of ``width`` x ``height`` px; the D435 640x480 default for None.
    Raises InvalidInputError for bad values or a size the default does not match."""
    from vertip.core.types import D435_640x480, Intrinsics

    if text is None:
        k = D435_640x480
        if (k.width, k.height) != (width, height):
            raise InvalidInputError(
                f"images are {width}x{height}, the default intrinsics are for {k.width}x{k.height}: "
                "pass --intrinsics FX,FY,CX,CY"
            )
        return k
    try:
        fx, fy, cx, cy = (float(v) for v in text.split(","))
    except ValueError:
        raise InvalidInputError(f"--intrinsics {text!r}: expected FX,FY,CX,CY in pixels") from None
    if not all(np.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
        raise InvalidInputError("--intrinsics: fx, fy must be finite and > 0")
    return Intrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy)


def load_board_pose(path: str) -> np.ndarray:
    """The surveyed ``board_to_rcm`` (4x4, mm, board frame -> RCM frame) from JSON. Raises ConfigError unless it is a
    finite rigid transform."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
        h = np.asarray(data["board_to_rcm"] if isinstance(data, dict) else data, float)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(f'board pose {path}: {exc}; expected JSON {{"board_to_rcm": 4x4}}') from None
    if (
        h.shape != (4, 4)
        or not np.all(np.isfinite(h))
        or not np.allclose(h[3], (0, 0, 0, 1))
        or not np.allclose(h[:3, :3].T @ h[:3, :3], np.eye(3), atol=1e-6)
    ):
        raise ConfigError(f"board pose {path}: board_to_rcm must be a finite rigid 4x4 transform")
    return h


def image_paths(items: list[str]) -> list[Path]:
    """PNG/JPEG files named or inside the named folders, in order. Raises InvalidInputError for a missing path or no
    images."""
    paths: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            paths += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            paths.append(p)
        else:
            raise InvalidInputError(f"--images: {item} does not exist")
    if not paths:
        raise InvalidInputError(f"--images: no PNG/JPEG files in {', '.join(items)}")
    return paths


def read_images(paths: list[Path]) -> list[np.ndarray]:
    """Images as RGB arrays. Raises InvalidInputError for unreadable files or mixed sizes."""
    import cv2

    out, bad = [], []
    for p in paths:
        bgr = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if bgr is None:
            bad.append(str(p))
        else:
            out.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    if bad:
        raise InvalidInputError(f"cannot read image(s): {', '.join(bad)}")
    sizes = {im.shape[:2] for im in out}
    if len(sizes) > 1:
        raise InvalidInputError(f"images differ in size {sorted(sizes)}: use one camera stream")
    return out


def sim_images(n: int, scenario: str, seed: int):
    """Frames of the simulated camera (robot at rest, board in view) and the sim's ground truth."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.sim import make_sim_rig
    from vertip.drivers.sim.render import default_board_to_rcm

    t = [0.0]
    rig = make_sim_rig(DEFAULT_GEOMETRY, scenario=scenario, seed=seed, clock=lambda: t[0], with_endoscope=False)
    rig.camera.open()
    images = []
    try:
        for i in range(n):
            t[0] = 1.0 + 0.1 * i  # new frame each time: fresh per-frame render noise
            f = rig.camera.latest()
            if f is not None:
                images.append(f.color_rgb.copy())
        intr = rig.camera.intrinsics
    finally:
        rig.camera.close()
    return images, intr, default_board_to_rcm(), rig.true_camera_to_rcm


def _board_json(spec) -> dict:
    import cv2

    names = {getattr(cv2.aruco, n): n for n in dir(cv2.aruco) if n.startswith("DICT_")}
    return {
        "squares": list(spec.squares),
        "square_mm": spec.square_mm,
        "marker_mm": spec.marker_mm,
        "dictionary": names.get(spec.dictionary, str(spec.dictionary)),
    }


def run_camera(args: argparse.Namespace) -> int:
    """Fit camera_to_rcm (4x4, mm) from ChArUco images and write it; exit code 0, or 2 (nothing written) for bad
    options, a failed fit or reprojection RMS above ``--max-rms-px`` (px)."""
    import cv2

    from vertip.core.calibration import calibrate_camera_to_rcm, detect_corners, pose_error

    spec = parse_board(args.board)
    if args.min_images < 1 or not np.isfinite(args.max_rms_px) or args.max_rms_px <= 0:
        return _refuse("--min-images must be >= 1 and --max-rms-px > 0")
    truth = None
    if args.from_sim:
        if args.board is not None or args.board_pose is not None:
            return _refuse("--from-sim uses the simulator's board and pose: drop --board/--board-pose")
        if not 1 <= args.sim_images <= 50:
            return _refuse("--sim-images must be in 1..50")
        images, intr, board_to_rcm, truth = sim_images(args.sim_images, args.sim_scenario, args.seed)
        names = [f"sim_{i:02d}.png" for i in range(len(images))]
        if args.intrinsics is not None:
            return _refuse("--from-sim uses the simulated camera's intrinsics: drop --intrinsics")
        if args.save_images:
            d = Path(args.save_images)
            d.mkdir(parents=True, exist_ok=True)
            for name, im in zip(names, images, strict=False):
                cv2.imwrite(str(d / name), cv2.cvtColor(im, cv2.COLOR_RGB2BGR))
            (d / "board_pose.json").write_text(json.dumps({"board_to_rcm": board_to_rcm.tolist()}) + "\n")
            _emit(args, f"saved {len(images)} images and board_pose.json to {d}")
    else:
        if args.save_images:
            return _refuse("--save-images only goes with --from-sim")
        paths = image_paths(args.images)
        images = read_images(paths)
        names = [str(p) for p in paths]
        if args.board_pose is None:
            return _refuse(
                '--images needs --board-pose FILE (JSON {"board_to_rcm": 4x4}, the surveyed pose of '
                "the board in the RCM frame)"
            )
        board_to_rcm = load_board_pose(args.board_pose)
        h, w = images[0].shape[:2]
        intr = parse_intrinsics(args.intrinsics, w, h)

    counts = [int(len(detect_corners(im, spec)[1])) for im in images]
    found = [n for n in counts if n >= 4]
    report: dict[str, Any] = {
        "ok": False,
        "out": args.out,
        "source": "sim" if args.from_sim else "images",
        "images": [{"image": n, "corners": c} for n, c in zip(names, counts, strict=False)],
    }
    for n, c in zip(names, counts, strict=False):
        _emit(args, f"  {n}: {c} ChArUco corners{'' if c >= 4 else ' (board not found)'}")
    if len(found) < args.min_images:
        report["error"] = (
            f"board found in {len(found)} of {len(images)} image(s), need {args.min_images} "
            f"(board {spec.squares[0]}x{spec.squares[1]}, {spec.square_mm} mm squares: right --board?)"
        )
        _refuse(report["error"])
        return _finish(args, report, 2)
    try:
        res = calibrate_camera_to_rcm(images, intr, board_to_rcm, spec=spec)
    except InvalidInputError as exc:
        report["error"] = str(exc)
        _refuse(report["error"])
        return _finish(args, report, 2)
    rep = res.report()
    report.update(
        reprojection_rms_px=res.reprojection_rms_px,
        n_images=res.n_images,
        n_corners=res.n_corners,
        camera_position_rcm_mm=rep["camera_position_rcm_mm"],
        max_rms_px=args.max_rms_px,
    )
    _emit(
        args,
        f"camera_to_rcm from {res.n_images} image(s), {res.n_corners} corners: reprojection RMS "
        f"{res.reprojection_rms_px:.3f} px; camera at {np.round(res.camera_to_rcm[:3, 3], 1).tolist()} mm (RCM)",
    )
    code = 0
    if truth is not None:
        dt_mm, dr_deg = pose_error(res.camera_to_rcm, truth)
        report["sim_check"] = {
            "error_mm": dt_mm,
            "error_deg": dr_deg,
            "max_error_mm": SIM_MAX_ERROR_MM,
            "max_error_deg": SIM_MAX_ERROR_DEG,
        }
        _emit(args, f"sim check: recovered pose is {dt_mm:.3f} mm / {dr_deg:.4f} deg from the sim's true camera_to_rcm")
        if dt_mm > SIM_MAX_ERROR_MM or dr_deg > SIM_MAX_ERROR_DEG:
            report["error"] = (
                f"sim check failed: {dt_mm:.2f} mm / {dr_deg:.3f} deg exceeds "
                f"{SIM_MAX_ERROR_MM} mm / {SIM_MAX_ERROR_DEG} deg"
            )
            code = 2
    if res.reprojection_rms_px > args.max_rms_px and not args.force:
        report["error"] = (
            f"reprojection RMS {res.reprojection_rms_px:.3f} px exceeds --max-rms-px {args.max_rms_px} "
            "(wrong intrinsics, board spec or board pose? --force writes it anyway)"
        )
        code = 2
    if code:
        _refuse(report["error"] + f"; {args.out} not written")
        return _finish(args, report, code)
    doc = {
        "camera_to_rcm": res.camera_to_rcm.tolist(),
        "created_utc": _now_utc(),
        "source": report["source"],
        "report": {
            **rep,
            "images": report["images"],
            "max_rms_px": args.max_rms_px,
            "forced": bool(res.reprojection_rms_px > args.max_rms_px),
        },
        "board": _board_json(spec),
        "board_to_rcm": np.asarray(board_to_rcm).tolist(),
        "intrinsics": {
            "width": intr.width,
            "height": intr.height,
            "fx": intr.fx,
            "fy": intr.fy,
            "cx": intr.cx,
            "cy": intr.cy,
        },
    }
    if "sim_check" in report:
        doc["sim_check"] = report["sim_check"]
    Path(args.out).write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    report["ok"] = True
    _emit(args, f"wrote {args.out}  (use: vertip serve --hardware FILE --camera-calibration {args.out})")
    return _finish(args, report, 0)


# ---- cables ---------------------------------------------------------------------------------


def _zeroing_params(args):
    from vertip.drivers.zeroing import ZeroingParams

    over = {
        k: v
        for k, v in (
            ("step_mm", args.step_mm),
            ("current_threshold_ma", args.threshold_ma),
            ("back_off_mm", args.back_off_mm),
            ("max_pull_mm", args.max_pull_mm),
        )
        if v is not None
    }
    return dataclasses.replace(ZeroingParams(), **over)


def _plan_text(cfg, params) -> list[str]:
    lines = [f"would zero {len(cfg.dynamixel.cables)} cables on {cfg.dynamixel.port}, one at a time (the others hold):"]
    for i, c in enumerate(cfg.dynamixel.cables):
        lines.append(
            f"  cable {i + 1} (servo {c.servo_id}, direction {c.direction:+d}): pull in {params.step_mm} mm "
            f"per step until {params.current_threshold_ma:.0f} mA (at most {params.max_pull_mm} mm), "
            f"back off {params.back_off_mm} mm, record the zero"
        )
    lines.append("torque goes off at the end, on any error and on Ctrl-C")
    return lines


class _Interrupted(Exception):
    pass


def run_cables(args: argparse.Namespace) -> int:
    """Find the cable pretension zeros on the rig (or its emulator) and write the zero file; returns the exit code (2
    for bad options or a failed zeroing)."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.hwconfig import load_hardware_config

    cfg = load_hardware_config(args.hardware, DEFAULT_GEOMETRY)
    params = _zeroing_params(args)
    if not (np.isfinite(args.rate_hz) and args.rate_hz > 0 and np.isfinite(args.timeout_s) and args.timeout_s > 0):
        return _refuse("--rate-hz and --timeout-s must be > 0")
    limits = [c.tension_limit_ma for c in cfg.dynamixel.cables]
    if params.current_threshold_ma >= min(limits):
        return _refuse(
            f"--threshold-ma {params.current_threshold_ma} must be below every cable's tension_limit_ma ({min(limits)})"
        )
    report: dict[str, Any] = {
        "ok": False,
        "config": args.hardware,
        "out": args.out,
        "emulated": args.emulate,
        "params": dataclasses.asdict(params),
        "actions": [],
        "cables": [],
    }
    if not args.yes:
        for line in _plan_text(cfg, params):
            _emit(args, line)
        report["error"] = "refusing to move the servos without --yes (nothing was opened or moved)"
        _refuse(report["error"])
        return _finish(args, report, 2)

    rig = None
    if args.emulate:
        from vertip.drivers.emulators.rig import EmulatedRig

        rig = EmulatedRig(cfg).start()
        cfg = rig.config
        report["actions"] = list(rig.actions)
        for a in rig.actions:
            _emit(args, f"  emulate: {a}")
    old_term = None
    if threading.current_thread() is threading.main_thread():

        def _on_term(signum, frame):
            raise _Interrupted("terminated")

        old_term = signal.signal(signal.SIGTERM, _on_term)
    try:
        code = _zero(args, cfg, params, report)
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if rig is not None:
            rig.stop()
            _emit(args, "  emulate: stopped the emulators")
    return _finish(args, report, code)


def _zero(args, cfg, params, report: dict) -> int:
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.dynamixel import DynamixelCables
    from vertip.drivers.zeroing import Phase, PretensionZeroing, apply_calibration, load_calibration

    bus = DynamixelCables(cfg.dynamixel, DEFAULT_GEOMETRY)
    z = None
    try:
        bus.open()  # handshake, torque off, setup check
        bus.set_torque(True)
        _emit(
            args,
            f"torque on ({len(cfg.dynamixel.cables)} servos on {cfg.dynamixel.port}); zeroing "
            f"(threshold {params.current_threshold_ma:.0f} mA, back-off {params.back_off_mm} mm)",
        )
        z = PretensionZeroing(bus, params)
        st = z.start()
        period = 1.0 / args.rate_hz
        deadline = time.monotonic() + args.timeout_s
        reached, next_t = 0.0, time.monotonic()
        while st.phase in (Phase.TIGHTEN, Phase.BACK_OFF):
            if time.monotonic() > deadline:
                st = z.abort(f"timed out after {args.timeout_s:.0f} s")
                break
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            prev = st
            st = z.step()
            if prev.phase is Phase.TIGHTEN and st.phase is Phase.BACK_OFF:
                reached = st.tension_ma
            if prev.phase is Phase.BACK_OFF and st.channel != prev.channel or st.phase is Phase.DONE:
                ch = prev.channel
                if ch is None:  # TIGHTEN and BACK_OFF always name their channel
                    raise RuntimeError(f"zeroing left {prev.phase.name} without a channel")
                c = cfg.dynamixel.cables[ch]
                row = {
                    "cable": ch + 1,
                    "servo_id": c.servo_id,
                    "current_reached_ma": round(reached, 1),
                    "back_off_mm": params.back_off_mm,
                    "zero_ticks": st.zero_ticks[ch],
                }
                report["cables"].append(row)
                _emit(
                    args,
                    f"  cable {ch + 1} (servo {c.servo_id}): taut at {reached:.0f} mA, backed off "
                    f"{params.back_off_mm} mm, zero {row['zero_ticks']} ticks",
                )
        if st.phase is not Phase.DONE:
            report["error"] = f"zeroing failed: {st.message}"
            _refuse(report["error"] + f"; {args.out} not written")
            return 2
        cal = z.result()
        cal.save(args.out)
        report["created_utc"] = cal.created_utc
    except (KeyboardInterrupt, _Interrupted) as exc:
        if z is not None:
            z.abort("interrupted")
        report["error"] = f"interrupted ({type(exc).__name__}); torque off, {args.out} not written"
        _refuse(report["error"])
        return 130
    finally:
        bus.close()  # torque off (broadcast + confirmed per servo); idempotent
    _emit(args, "torque off")
    # Check the file the way serve will use it: a fresh bus, load, explicit apply.
    try:
        with DynamixelCables(cfg.dynamixel, DEFAULT_GEOMETRY) as check:
            apply_calibration(check, load_calibration(args.out))
    except VertipError as exc:
        report["error"] = f"{args.out} written but the drivers refuse it on this rig: {exc}"
        _refuse(report["error"])
        return 2
    report["verified"] = True
    report["ok"] = True
    _emit(args, f"wrote {args.out} (checked: load_calibration + apply_calibration accept it on this rig)")
    _emit(
        args,
        f"use: vertip serve --hardware {args.hardware} --camera-calibration CAM.json --cable-calibration {args.out}",
    )
    return 0
