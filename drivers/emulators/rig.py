"""The whole rig emulated from one hardware config: servo bus, GRBL board, RealSense, endoscope.

``EmulatedRig(config)`` starts emulators preset to match the config (servo ids, mode 5,
current limit, return delay; GRBL $20/$22/$102/$132) and exposes ``config``: the same
config with its ports rewritten to the emulators' ptys, ``camera_factory`` for
``RealSenseCamera(source_factory=...)`` and a short video file for the endoscope.
"""

from __future__ import annotations

import dataclasses
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from vertip.drivers.dxl_registers import MA_PER_CURRENT_UNIT
from vertip.drivers.hwconfig import DynamixelConfig, HardwareConfig

from .dxl_bus import DynamixelBusEmulator, ServoModel
from .grbl import GrblEmulator

EMULATOR_LATENCY_TIMER_MS = 60
EMULATOR_RETRIES = 3


def bus_emulator_for(
    dxl: DynamixelConfig, *, taut_mm: float | None = 1.5, configured: bool = True, **servo_kw: Any
) -> DynamixelBusEmulator:
    """A servo bus matching ``dxl``; each cable's slack ends ``taut_mm`` of pulling from tick 0."""
    servos = []
    for c in dxl.cables:
        tpm = 4096.0 / (2.0 * np.pi * c.spool_radius_mm)
        taut = None if taut_mm is None else -c.direction * taut_mm * tpm
        servos.append(ServoModel(c.servo_id, taut_ticks=taut, pull_sign=-c.direction, **servo_kw))
    return DynamixelBusEmulator(
        servos,
        configured=configured,
        current_limit_units=int(round(dxl.current_limit_ma / MA_PER_CURRENT_UNIT)),
        return_delay_units=dxl.return_delay_us // 2,
    )


class EmulatedRig:
    """A whole rig on emulators: servo bus and GRBL on ptys, software RealSense, generated
    endoscope video. ``config`` is ``config`` with the ports and devices replaced; ``actions``
    says what was replaced. Use as a context manager.
    """

    def __init__(self, config: HardwareConfig, *, taut_mm: float = 1.5) -> None:
        self.actions: list[str] = []
        dxl = config.dynamixel
        self.bus = bus_emulator_for(dxl, taut_mm=taut_mm)
        s = config.slide
        span = max(abs(s.z_from_h(s.travel_mm[0])), abs(s.z_from_h(s.travel_mm[1])))
        self.grbl = GrblEmulator(settings={102: float(s.steps_per_mm), 132: float(span)})
        self._tmp = Path(tempfile.mkdtemp(prefix="vertip-emu-"))
        self.config = config.with_ports(dynamixel_port=self.bus.port, slide_port=self.grbl.port)
        if dxl.sdk_latency_timer_ms < EMULATOR_LATENCY_TIMER_MS or dxl.retries < EMULATOR_RETRIES:
            # the emulator shares our CPU and GIL: allow for scheduling delays
            self.config = dataclasses.replace(
                self.config,
                dynamixel=dataclasses.replace(
                    self.config.dynamixel,
                    sdk_latency_timer_ms=max(dxl.sdk_latency_timer_ms, EMULATOR_LATENCY_TIMER_MS),
                    retries=max(dxl.retries, EMULATOR_RETRIES),
                ),
            )
            self.actions.append(
                f"dynamixel.sdk_latency_timer_ms {dxl.sdk_latency_timer_ms} -> "
                f"{self.config.dynamixel.sdk_latency_timer_ms}, retries {dxl.retries} -> "
                f"{self.config.dynamixel.retries} (the emulator runs in this process)"
            )
        self.actions.append(
            f"started Dynamixel Protocol 2.0 bus emulator on {self.bus.port} "
            f"(servo ids {list(dxl.servo_ids)}, XM430-W350, mode 5); dynamixel.port "
            f"{dxl.port} -> {self.bus.port}"
        )
        self.actions.append(f"started GRBL 1.1h emulator on {self.grbl.port}; slide.port {s.port} -> {self.grbl.port}")
        self.actions.append("camera: RealSense replaced by a pyrealsense2 software_device (64x48, plane at 400 mm)")
        if config.endoscope is not None:
            video = self._write_video(config.endoscope.width_px, config.endoscope.height_px)
            self.config = dataclasses.replace(
                self.config, endoscope=dataclasses.replace(config.endoscope, device=str(video))
            )
            self.actions.append(f"endoscope: device {config.endoscope.device!r} -> generated video {video}")

    def camera_factory(self, rs: Any) -> Any:
        """``RealSenseCamera(source_factory=...)``: a software RealSense at 30 fps."""
        from .realsense import SoftwareRealSense

        return SoftwareRealSense(rs, fps_hz=30)

    def _write_video(self, width: int, height: int) -> Path:
        import cv2

        path = self._tmp / "endoscope.avi"
        w, h = min(width, 160), min(height, 120)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), 30, (w, h))
        for k in range(30):
            img = np.full((h, w, 3), 60, np.uint8)
            img[:, (k * 4) % w] = (40, 200, 40)
            writer.write(img)
        writer.release()
        return path

    def start(self) -> EmulatedRig:
        """Start the servo-bus and GRBL emulators (their ptys are in ``config``)."""
        self.bus.start()
        self.grbl.start()
        return self

    def stop(self) -> None:
        """Stop both emulators and delete the generated files (idempotent)."""
        self.bus.stop()
        self.grbl.stop()
        shutil.rmtree(self._tmp, ignore_errors=True)

    def __enter__(self) -> EmulatedRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
