"""Small interfaces the server depends on. Sim, fake and real backends implement them.

Nothing opens a device at import or construction: ``open()`` does. ``close()`` is idempotent
and puts the device in its safe state (torque off, pump off, feed hold). Every call may block
for I/O: the server calls them from a worker thread, never from its event loop.
"""

from __future__ import annotations

from collections.abc import Sequence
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
class Device(Protocol):
    """What every device has: ``open()`` connects, ``close()`` is idempotent and safe."""

    def open(self) -> None:
        """Connect and check the device; typed errors (``DeviceError``, ``CommunicationError``)."""

    def close(self) -> None:
        """Put the device in its safe state and release it (idempotent)."""


@runtime_checkable
class CableActuators(Protocol):
    """The cable servos: displacements in mm per channel (+ = released), one sync read a tick."""

    n_channels: int

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Bus id of each channel, in channel order (the ids ``reboot`` takes)."""

    def open(self) -> None:
        """Open the bus and handshake; torque stays off."""

    def close(self) -> None:
        """Torque off on every servo (failures collected and raised after all tries), then release."""

    def set_torque(self, on: bool) -> None:
        """Torque on or off on every channel."""

    def write_displacements(self, q_mm: np.ndarray) -> np.ndarray:
        """Command cable displacements (mm); returns what was actually sent after clamping."""

    def read(self) -> CableReading:
        """One sync read. A servo hardware error is reported in ``hardware_error``, not raised;
        only a communication failure raises (a typed error naming the servo)."""

    def reboot(self, ids: Sequence[int] | None = None) -> dict[int, int]:
        """Reboot servos (default all; ids as in ``servo_ids``) to clear latched hardware errors.
        Torque is off afterwards. Returns each rebooted servo's hardware error status (0 = clear)."""


@dataclass(frozen=True)
class SlideState:
    """The slide at ``t_s`` (monotonic s): insertion h (mm, along the shaft), status, homed,
    the alarm text if any.
    """

    t_s: float
    position_mm: float  # insertion h
    status: str  # "idle" | "moving" | "homing" | "hold" | "alarm" | "unhomed" | "resetting"
    homed: bool
    alarm: str | None = None
    age_s: float = 0.0
    """Age of the device status this state was built from (GRBL: the last ``?`` report)."""


@runtime_checkable
class Slide(Protocol):
    """The insertion slide: absolute moves in h (mm) within ``travel_mm`` (min, max)."""

    travel_mm: tuple[float, float]

    def open(self) -> None:
        """Open the link and check the device's settings."""

    def close(self) -> None:
        """Feed hold if moving, then release (idempotent)."""

    def home(self) -> None:
        """Start homing; returns once the command is accepted (watch ``state().status``)."""

    def move_to(self, h_mm: float, feed_mm_s: float) -> float:
        """Start an absolute move; returns the target actually sent (clamped to travel)."""

    def feed_hold(self) -> None:
        """Decelerate and hold now (position kept)."""

    def reset(self) -> None:
        """Clear a hold/alarm (soft reset + unlock); position is kept if the device allows.
        May return before the device is done: ``state().status`` is "resetting" meanwhile."""

    def state(self) -> SlideState:
        """The last known state; never waits for the device."""


@runtime_checkable
class Pump(Protocol):
    """The suction pump relay."""

    def open(self) -> None:
        """Connect the relay."""

    def close(self) -> None:
        """Pump off, then release (idempotent)."""

    def set(self, on: bool) -> None:
        """Switch the pump on or off."""

    def is_on(self) -> bool:
        """Whether the pump is on (as the device reports it when it can)."""


@runtime_checkable
class Camera(Protocol):
    """RGB-D (or colour-only) camera. ``latest()`` never blocks: a background grabber fills it."""

    intrinsics: Intrinsics

    def open(self) -> None:
        """Start the device and its grabber thread."""

    def close(self) -> None:
        """Stop the grabber and release the device (idempotent)."""

    def latest(self) -> Frame | None:
        """Newest frame grabbed so far (None before the first); check ``t_s`` for staleness."""


@dataclass
class Rig:
    """Everything the server drives. ``mode`` is "sim" or "hardware". ``reference_marker``: the mount
    carries the layout's fixed reference marker (geometry.markers.reference; the simulator paints it)."""

    mode: str
    actuators: CableActuators
    slide: Slide
    pump: Pump
    camera: Camera
    endoscope: Camera | None = None
    reference_marker: bool = True

    def devices(self) -> list[Device]:
        """The devices present, in open order (actuators, slide, pump, camera, endoscope)."""
        return [d for d in (self.actuators, self.slide, self.pump, self.camera, self.endoscope) if d is not None]
