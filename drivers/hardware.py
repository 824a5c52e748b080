"""Build the real rig's ``Rig`` from a hardware config. Nothing is opened here."""
from __future__ import annotations

from typing import Callable

from vertip.core.config import RobotGeometry
from vertip.core.errors import DeviceError
from vertip.drivers.cameras import OpenCVCamera, RealSenseCamera
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.grbl import GrblSlide
from vertip.drivers.hwconfig import HardwareConfig
from vertip.drivers.interfaces import Rig


class DisabledPump:
    """``Pump`` for a rig without a pump relay (``[pump] enabled = false``): refuses to switch on."""

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def set(self, on: bool) -> None:
        if on:
            raise DeviceError("the pump is disabled in the hardware config")

    def is_on(self) -> bool:
        return False


def make_hardware_rig(config: HardwareConfig, geometry: RobotGeometry, *,
                      camera_source_factory: Callable | None = None) -> Rig:
    """Cable servos, GRBL slide (+ pump on its coolant pin), RealSense and optional endoscope.

    Open order for callers: actuators (handshake; torque stays off), slide, pump, cameras.
    ``Rig.devices()`` lists them in that order; close in reverse.
    """
    config.check_geometry(geometry)
    slide = GrblSlide(config.slide)
    pump = slide.pump() if config.pump.enabled else DisabledPump()
    return Rig(
        mode="hardware",
        actuators=DynamixelCables(config.dynamixel, geometry),
        slide=slide,
        pump=pump,
        camera=RealSenseCamera(config.camera, source_factory=camera_source_factory),
        endoscope=OpenCVCamera(config.endoscope) if config.endoscope is not None else None,
    )
