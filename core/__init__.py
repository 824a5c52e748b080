"""Vertip's computation layer: geometry, kinematics, verticalised IK, trajectories, tracking,
estimation, control, metrics. Pure functions and frozen values on numbers and arrays; no I/O.

Units and frames everywhere: millimetres, radians, seconds; positions in the RCM frame (origin
at the remote centre of motion, +z along the shaft toward the work surface). A library user
needs only this namespace::

    from vertip.core import DEFAULT_GEOMETRY, ik_vertical, forward, make_trajectory

The names are imported on first use (the tracker pulls in OpenCV), so importing one
submodule stays cheap. Suction planning lives in :mod:`vertip.core.suction`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS: dict[str, str] = {
    # geometry and configuration
    "Cable": "config",
    "RobotGeometry": "config",
    "DEFAULT_GEOMETRY": "config",
    "paper_routing": "config",
    "check": "validation",
    # errors
    "VertipError": "errors",
    "ConfigError": "errors",
    "InvalidInputError": "errors",
    "LimitError": "errors",
    "UnreachableError": "errors",
    "DeviceError": "errors",
    "CommunicationError": "errors",
    "StaleDataError": "errors",
    # kinematics and IK
    "RobotPose": "kinematics",
    "forward": "kinematics",
    "cables_from_config": "kinematics",
    "config_from_cables": "kinematics",
    "IKResult": "ik",
    "PlaneReach": "ik",
    "PointIK": "ik",
    "ik_vertical": "ik",
    "plane_reach_mm": "ik",
    "vertical_psi": "ik",
    # trajectories and metrics
    "TRAJECTORY_NAMES": "trajectories",
    "Trajectory": "trajectories",
    "make_trajectory": "trajectories",
    "trajectory_from_csv": "trajectories",
    "percentile": "metrics",
    "rmse_table": "metrics",
    # the values along one control tick
    "Intrinsics": "types",
    "Frame": "types",
    "Measurement": "types",
    "TipState": "types",
    "Command": "types",
    "MarkerTracker": "tracking",
    "TipEstimator": "estimation",
    "ControllerConfig": "control",
    "TipController": "control",
    # simulated plant and the rigid-tool baseline
    "PlantParams": "plant",
    "PcPlant": "plant",
    "scenario_params": "plant",
    "RigidTool": "rigid",
    "rigid_ik": "rigid",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'vertip.core' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


if TYPE_CHECKING:
    from .config import DEFAULT_GEOMETRY, Cable, RobotGeometry, paper_routing
    from .control import ControllerConfig, TipController
    from .errors import (
        CommunicationError,
        ConfigError,
        DeviceError,
        InvalidInputError,
        LimitError,
        StaleDataError,
        UnreachableError,
        VertipError,
    )
    from .estimation import TipEstimator
    from .ik import IKResult, PlaneReach, PointIK, ik_vertical, plane_reach_mm, vertical_psi
    from .kinematics import RobotPose, cables_from_config, config_from_cables, forward
    from .metrics import percentile, rmse_table
    from .plant import PcPlant, PlantParams, scenario_params
    from .rigid import RigidTool, rigid_ik
    from .tracking import MarkerTracker
    from .trajectories import TRAJECTORY_NAMES, Trajectory, make_trajectory, trajectory_from_csv
    from .types import Command, Frame, Intrinsics, Measurement, TipState
    from .validation import check
