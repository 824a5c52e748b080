"""The per-tick computation chain (tracker -> estimator -> controller), built from core/.

The loop only relies on the method shapes below, so tests can pass a stand-in and the
hardware rig uses the same chain as the simulator.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from vertip.core.config import RobotGeometry


@dataclass
class Pipeline:
    tracker: Any  # .track(frame) -> Measurement
    estimator: Any  # .update(meas | None, now_s) -> TipState ; .reset(...) optional
    make_controller: Callable[[str], Any]  # mode "closed"|"open" -> obj with .reset(psi, h), .update(...)
    camera_to_rcm: np.ndarray | None = None


def default_pipeline(geometry: RobotGeometry, rig: Any) -> Pipeline:
    """Pipeline from the simulator/control engineer's core modules (see notes/CONTRACT.md)."""
    from vertip.core.control import ControllerConfig, TipController
    from vertip.core.estimation import TipEstimator
    from vertip.core.tracking import MarkerTracker

    h = np.asarray(getattr(rig, "camera_to_rcm", None) if getattr(rig, "camera_to_rcm", None) is not None
                   else np.eye(4), float)
    tracker = MarkerTracker(h, intrinsics=rig.camera.intrinsics)
    estimator = TipEstimator(geometry)

    def make_controller(mode: str):
        return TipController(geometry, ControllerConfig(mode=mode))

    return Pipeline(tracker=tracker, estimator=estimator, make_controller=make_controller, camera_to_rcm=h)
