"""Small interfaces the server depends on. Sim, fake and real backends implement them.

Nothing opens a device at import or construction: ``open()`` does. ``close()`` is idempotent
and puts the device in its safe state (torque off, pump off, feed hold). Every call may block
for I/O: the server calls them from a worker thread, never from its event loop.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from vertip.core.types import Frame, Intrinsics


@dataclass(frozen=True)
class CableReading:
    """One sync read of all cable actuators (arrays are per channel, channel order = config)."""

    t_s: float
    position_mm: np.ndarray  # cable displacement from zero (pretension), + = released
    velocity_mm_s: np.ndarray
    current_ma: np.ndarray
    temperature_c: np.ndarray
    hardware_error: tuple[int, ...]  # Dynamixel Hardware Error Status per channel (0 = ok)
    torque_on: bool


@runtime_checkable
class CableActuators(Protocol):
    n_channels: int

    def open(self) -> None: ...
    def close(self) -> None: ...
    def set_torque(self, on: bool) -> None: ...
    def write_displacements(self, q_mm: np.ndarray) -> np.ndarray:
        """Command cable displacements (mm); returns what was actually sent after clamping."""
    def read(self) -> CableReading: ...


@dataclass(frozen=True)
class SlideState:
    t_s: float
    position_mm: float  # insertion h
    status: str  # "idle" | "moving" | "homing" | "hold" | "alarm" | "unhomed"
    homed: bool
    alarm: str | None = None


@runtime_checkable
class Slide(Protocol):
    travel_mm: tuple[float, float]

    def open(self) -> None: ...
    def close(self) -> None: ...
    def home(self) -> None:
        """Start homing; returns once the command is accepted (watch ``state().status``)."""
    def move_to(self, h_mm: float, feed_mm_s: float) -> float:
        """Start an absolute move; returns the target actually sent (clamped to travel)."""
    def feed_hold(self) -> None: ...
    def reset(self) -> None:
        """Clear a hold/alarm (soft reset + unlock); position is kept if the device allows."""
    def state(self) -> SlideState: ...


@runtime_checkable
class Pump(Protocol):
    def open(self) -> None: ...
    def close(self) -> None: ...
    def set(self, on: bool) -> None: ...
    def is_on(self) -> bool: ...


@runtime_checkable
class Camera(Protocol):
    """RGB-D (or colour-only) camera. ``latest()`` never blocks: a background grabber fills it."""

    intrinsics: Intrinsics

    def open(self) -> None: ...
    def close(self) -> None: ...
    def latest(self) -> Frame | None:
        """Newest frame grabbed so far (None before the first); check ``t_s`` for staleness."""


@dataclass
class Rig:
    """Everything the server drives. ``mode`` is "sim" or "hardware"."""

    mode: str
    actuators: CableActuators
    slide: Slide
    pump: Pump
    camera: Camera
    endoscope: Camera | None = None

    def devices(self) -> list:
        return [d for d in (self.actuators, self.slide, self.pump, self.camera, self.endoscope) if d is not None]
