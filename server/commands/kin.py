"""`vertip kin fk|ik`: forward and inverse kinematics from the command line."""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def register(sub) -> None:
    """Add ``vertip kin fk`` (angles in rad, h in mm) and ``vertip kin ik`` (target in the RCM frame, mm) to the CLI."""
    kin = sub.add_parser("kin", help="forward / inverse kinematics")
    ksub = kin.add_subparsers(dest="kin_command", required=True)
    fk = ksub.add_parser("fk", help="tip pose and cable displacements from (theta, phi) per segment")
    for name in ("theta1", "phi1", "theta2", "phi2"):
        fk.add_argument(f"--{name}", type=float, required=True, help="rad")
    fk.add_argument("--h", type=float, default=0.0, help="insertion slide h (mm)")
    fk.add_argument("--model", choices=("exact", "taylor"), default="exact")
    fk.add_argument("--json", action="store_true")
    fk.set_defaults(func=_fk)
    ik = ksub.add_parser("ik", help="verticalised-tip IK for a target in the RCM frame")
    for name in ("x", "y", "z"):
        ik.add_argument(f"--{name}", type=float, required=True, help="mm, RCM frame")
    ik.add_argument("--method", choices=("exact", "paper"), default="exact")
    ik.add_argument("--json", action="store_true")
    ik.set_defaults(func=_ik)


def _emit(args: argparse.Namespace, data: dict) -> int:
    if args.json:
        json.dump(data, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        for k, v in data.items():
            print(f"{k:>22}: {v}")
    return 0


def _fk(args: argparse.Namespace) -> int:
    from vertip.core.config import DEFAULT_GEOMETRY as g
    from vertip.core.kinematics import cables_from_config, forward

    psi = np.array([args.theta1, args.phi1, args.theta2, args.phi2])
    pose = forward(g, psi, args.h, model=args.model)
    return _emit(
        args,
        {
            "tip_mm": pose.tip_mm.round(9).tolist(),
            "rotation": pose.tip_rotation.round(12).tolist(),
            "tip_angle_deg": float(pose.tip_angle_deg),
            "segment_tips_mm": pose.seg_tips_mm.round(9).tolist(),
            "cables_mm": cables_from_config(g, psi).round(9).tolist(),
            "model": args.model,
        },
    )


def _ik(args: argparse.Namespace) -> int:
    from vertip.core.config import DEFAULT_GEOMETRY as g
    from vertip.core.ik import ik_vertical
    from vertip.core.kinematics import cables_from_config, forward

    target = np.array([args.x, args.y, args.z])
    exact = ik_vertical(g, target, project=True)  # reports reachability
    reachable = bool(exact.reachable)
    if args.method == "exact":
        psi, h = exact.psi_rad, float(exact.h_mm)
    else:
        from vertip.core.ik_paper import PointCloudLibrary, algorithm1

        res = algorithm1(g, PointCloudLibrary.generate(g), target[None])
        psi, h = res.psi_rad[0], float(res.h_mm[0])
    pose = forward(g, psi, h)
    tip = pose.tip_mm
    th1, ph1, th2, ph2 = (float(v) for v in psi)
    return _emit(
        args,
        {
            "theta1": th1,
            "phi1": ph1,
            "theta2": th2,
            "phi2": ph2,
            "h": h,
            "cables_mm": cables_from_config(g, psi).round(9).tolist(),
            "reachable": reachable,
            "projected_tip_mm": np.asarray(tip).round(9).tolist(),
            "error_mm": float(np.linalg.norm(np.asarray(tip) - target)),
            "method": args.method,
            "tip_angle_deg": float(pose.tip_angle_deg),
        },
    )
