"""The per-tick computation chain (tracker -> estimator -> controller), built from core/.

The loop only relies on the method shapes below, so tests can pass a stand-in and the
hardware rig uses the same chain as the simulator.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry


@dataclass
class Pipeline:
    """The perception-estimation-control chain a loop runs: tracker, estimator, controller factory, camera-to-RCM
    transform (4x4, mm) and the dynamics shown in status."""

    tracker: Any  # .track(frame) -> Measurement (the default: marker tracker -> reference correction)
    estimator: Any  # .update(meas | None, now_s) -> TipState ; .reset(...) optional
    make_controller: Callable[[str], Any]  # mode "closed"|"open" -> obj with .reset(psi, h), .update(...)
    camera_to_rcm: np.ndarray | None = None
    dynamics: dict | None = None  # the identified dynamics the default law uses (shown in status)


def _camera_to_rcm(rig: Any) -> np.ndarray:
    h = getattr(rig, "camera_to_rcm", None)
    return np.asarray(h if h is not None else np.eye(4), float)


def make_tracker(geometry: RobotGeometry, rig: Any) -> Any:
    """What the estimator is fed on ``rig``: core's marker tracker, then the reference-marker correction when the
    layout has a reference and the rig's mount carries it (else its status reads "no reference marker"). The
    control step and the dynamics identification both measure through it (one bias, or none, for both)."""
    from vertip.core.markers import REFERENCE
    from vertip.core.reference import ReferenceCorrection, ReferencedTracker
    from vertip.core.tracking import MarkerTracker

    h, k = _camera_to_rcm(rig), rig.camera.intrinsics
    robot = MarkerTracker(h, intrinsics=k, specs=dict(geometry.markers.specs))
    # the layout says where the reference sits, the rig whether its mount carries one
    ref = geometry.markers.reference if getattr(rig, "reference_marker", False) else None
    if ref is None:
        return ReferencedTracker(robot)
    # its own region of interest, tight: the bead does not move (a full-frame search finds it if lost)
    bead = MarkerTracker(h, intrinsics=k, specs={REFERENCE: ref.spec}, roi_margin_px=8)
    return ReferencedTracker(robot, ReferenceCorrection(ref.position_mm), bead)


def default_pipeline(geometry: RobotGeometry, rig: Any, dynamics: Any = None) -> Pipeline:
    """The default pipeline: :func:`make_tracker`, tip estimator and tip controller."""
    from vertip.core.control import ControllerConfig, TipController
    from vertip.core.estimation import TipEstimator

    h = _camera_to_rcm(rig)
    tracker = make_tracker(geometry, rig)
    estimator = TipEstimator(geometry)

    if dynamics is not None:  # identified robot: the default law's model and compensation from the file
        from dataclasses import replace

        from vertip.core.identification import controller_setup

        g_c, cfg_c = controller_setup(dynamics, geometry)

        def make_controller(mode: str):
            return TipController(g_c, replace(cfg_c, mode=mode))
    else:

        def make_controller(mode: str):
            return TipController(geometry, ControllerConfig(mode=mode))

    return Pipeline(
        tracker=tracker,
        estimator=estimator,
        make_controller=make_controller,
        camera_to_rcm=h,
        dynamics=None if dynamics is None else dynamics.to_dict(),
    )
