"""Rigid vs soft tool: per trajectory reach and tip angle from vertical (paper Fig. 13, in numbers).

The soft robot follows each path with its verticalised IK (forward kinematics of the solution
gives Θ); a straight rigid tool through the same RCM on the same insertion slide follows it with
its own pivot + insertion IK (core.rigid). The rigid tool's pivot-cone half-angle is an
assumption about the site (``--max-tilt-deg``); its reach at other cone angles is reported too.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.ik import ik_vertical, plane_reach_mm
from vertip.core.rigid import (
    DEFAULT_MAX_TILT_DEG,
    RigidTool,
    field_reach_fraction,
    rigid_ik,
    rigid_tool_summary,
    soft_tool_summary,
)
from vertip.core.trajectories import TRAJECTORY_NAMES, make_trajectory

TILT_SWEEP_DEG = (10.0, 15.0, 20.0, 30.0)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    parser.add_argument(
        "--max-tilt-deg",
        type=float,
        default=DEFAULT_MAX_TILT_DEG,
        help="rigid tool's pivot-cone half-angle about the shaft axis at the RCM",
    )
    parser.add_argument("--trajectories", nargs="*", default=list(TRAJECTORY_NAMES), choices=list(TRAJECTORY_NAMES))


def compare(
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    *,
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
    trajectories=TRAJECTORY_NAMES,
) -> dict:
    """Soft robot vs a rigid tool pivoting at the RCM (cone half-angle ``max_tilt_deg``, deg) on each trajectory: reach,
    and rigid reach over a tilt sweep."""
    tool = RigidTool.like(geometry, max_tilt_deg=max_tilt_deg)
    rows = []
    for name in trajectories:
        pts = make_trajectory(name, geometry).points_mm
        rows.append(
            {
                "trajectory": name,
                "n_points": int(len(pts)),
                "soft": soft_tool_summary(geometry, pts),
                "rigid": rigid_tool_summary(tool, pts),
                "rigid_reach_vs_max_tilt": {
                    f"{t:g}": float(np.mean(rigid_ik(RigidTool.like(geometry, max_tilt_deg=t), pts).reachable))
                    for t in TILT_SWEEP_DEG
                },
            }
        )
    z = geometry.work_plane_z_mm
    disk = plane_reach_mm(geometry, z).rho_max_mm  # the soft robot's verticalised field on the work plane
    field = {
        "z_mm": z,
        "radius_mm": float(disk),
        "soft_reachable_fraction": field_reach_fraction(
            lambda p: ik_vertical(geometry, p, project=True).reachable, disk, z
        ),
        "rigid_reachable_fraction": field_reach_fraction(lambda p: rigid_ik(tool, p).reachable, disk, z),
        "rigid_field_radius_mm": float(z * math.tan(tool.max_tilt_rad)),
        "what": "fraction of the soft robot's verticalised disk on the work plane each tool reaches",
    }
    return {
        "rigid_tool": {
            "length_mm": tool.length_mm,
            "max_tilt_deg": max_tilt_deg,
            "insertion_mm": [tool.reach_min_mm, tool.reach_max_mm],
            "model": "straight shaft pivoting about the RCM + the same insertion slide; tip angle "
            "from vertical = shaft tilt",
        },
        "rows": rows,
        "field": field,
        "summary": {
            "soft_min_reachable_fraction": min(r["soft"]["reachable_fraction"] for r in rows),
            "soft_max_theta_rms_deg": max(r["soft"]["theta_rms_deg"] for r in rows),
            "rigid_min_reachable_fraction": min(r["rigid"]["reachable_fraction"] for r in rows),
            "rigid_max_theta_rms_deg": max(r["rigid"]["theta_rms_deg"] for r in rows),
        },
    }


def run(args) -> dict:
    """The ``compare`` report for the command-line options."""
    return compare(
        max_tilt_deg=float(getattr(args, "max_tilt_deg", DEFAULT_MAX_TILT_DEG)),
        trajectories=tuple(getattr(args, "trajectories", TRAJECTORY_NAMES)),
    )
