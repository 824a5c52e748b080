"""Build the real rig's ``Rig`` from a hardware config. Nothing is opened here."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import DeviceError
from vertip.drivers.cameras import OpenCVCamera, RealSenseCamera
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.grbl import GrblSlide
from vertip.drivers.hwconfig import HardwareConfig
from vertip.drivers.interfaces import Camera, Rig
from vertip.drivers.virtual_camera import AbsentCamera, VirtualCamera, rig_state_source


class DisabledPump:
    """``Pump`` for a rig without a pump relay (``[pump] enabled = false``): refuses to switch on."""

    def open(self) -> None:
        """Nothing to open."""

    def close(self) -> None:
        """Nothing to close."""

    def set(self, on: bool) -> None:
        """Off is accepted; on raises ``DeviceError``."""
        if on:
            raise DeviceError("the pump is disabled in the hardware config")

    def is_on(self) -> bool:
        """Always False."""
        return False


@dataclass
class HardwareRig(Rig):
    """The real rig: ``Rig`` with the Dynamixel bus typed as such, plus what the server attaches.

    ``camera_to_rcm`` is the tracking camera's pose, a 4x4 homogeneous transform with
    p_RCM = H p_camera (mm), from the camera calibration file; None until the server sets it.
    ``after_open`` runs once every device is open (e.g. installing an explicit cable calibration).
    """

    actuators: DynamixelCables
    reference_marker: bool = False  # [camera] reference_marker: today's rigs have none
    camera_to_rcm: np.ndarray | None = None
    after_open: Callable[[], None] | None = None


def make_hardware_rig(
    config: HardwareConfig,
    geometry: RobotGeometry,
    *,
    camera_source_factory: Callable[[Any], Any] | None = None,
) -> HardwareRig:
    """Cable servos, GRBL slide (+ pump on its coolant pin), camera by ``camera.kind``
    (RealSense, virtual or absent) and optional endoscope.

    Open order for callers: actuators (handshake; torque stays off), slide, pump, cameras.
    ``Rig.devices()`` lists them in that order; close in reverse.
    """
    config.check_geometry(geometry)
    slide = GrblSlide(config.slide)
    pump = slide.pump() if config.pump.enabled else DisabledPump()
    actuators = DynamixelCables(config.dynamixel, geometry)
    camera: Camera
    kind = config.camera.kind
    if kind == "virtual":  # renders from the same pose the tracker is given (rig.camera_to_rcm)
        camera = VirtualCamera(
            config.camera,
            geometry,
            rig_state_source(actuators, slide),
            pose_source=lambda: rig.camera_to_rcm,
        )
    elif kind == "absent":
        camera = AbsentCamera(config.camera)
    else:
        camera = RealSenseCamera(config.camera, source_factory=camera_source_factory)
    rig = HardwareRig(
        mode="hardware",
        actuators=actuators,
        slide=slide,
        pump=pump,
        camera=camera,
        endoscope=OpenCVCamera(config.endoscope) if config.endoscope is not None else None,
        reference_marker=config.camera.reference_marker,
    )
    return rig
