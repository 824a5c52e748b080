"""XM430-W350 control table, Protocol 2.0 result codes and typed servo errors."""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import IntEnum, IntFlag
from typing import TYPE_CHECKING

from vertip.core.errors import CommunicationError, DeviceError

if TYPE_CHECKING:
    from vertip.drivers.dynamixel import RawReading

MODEL_XM430_W350 = 1020
TICKS_PER_REV = 4096
MA_PER_CURRENT_UNIT = 2.69
RPM_PER_VELOCITY_UNIT = 0.229
GOAL_POSITION_MAX = 1_048_575  # extended / current-based position modes
BROADCAST_ID = 0xFE
MODE_CURRENT_BASED_POSITION = 5
STATUS_ALERT_BIT = 0x80


class Reg(IntEnum):
    """XM430-W350 control table addresses (EEPROM below 64, RAM from 64)."""

    MODEL_NUMBER = 0
    FIRMWARE_VERSION = 6
    ID = 7
    BAUD_RATE = 8
    RETURN_DELAY_TIME = 9
    DRIVE_MODE = 10
    OPERATING_MODE = 11
    HOMING_OFFSET = 20
    TEMPERATURE_LIMIT = 31
    CURRENT_LIMIT = 38
    SHUTDOWN = 63
    TORQUE_ENABLE = 64
    LED = 65
    STATUS_RETURN_LEVEL = 68
    HARDWARE_ERROR_STATUS = 70
    POSITION_D_GAIN = 80
    POSITION_I_GAIN = 82
    POSITION_P_GAIN = 84
    BUS_WATCHDOG = 98
    GOAL_CURRENT = 102
    PROFILE_ACCELERATION = 108
    PROFILE_VELOCITY = 112
    GOAL_POSITION = 116
    MOVING = 122
    PRESENT_CURRENT = 126
    PRESENT_VELOCITY = 128
    PRESENT_POSITION = 132
    VELOCITY_TRAJECTORY = 136
    POSITION_TRAJECTORY = 140
    PRESENT_INPUT_VOLTAGE = 144
    PRESENT_TEMPERATURE = 146


SIZE: dict[Reg, int] = {
    Reg.MODEL_NUMBER: 2,
    Reg.FIRMWARE_VERSION: 1,
    Reg.ID: 1,
    Reg.BAUD_RATE: 1,
    Reg.RETURN_DELAY_TIME: 1,
    Reg.DRIVE_MODE: 1,
    Reg.OPERATING_MODE: 1,
    Reg.HOMING_OFFSET: 4,
    Reg.TEMPERATURE_LIMIT: 1,
    Reg.CURRENT_LIMIT: 2,
    Reg.SHUTDOWN: 1,
    Reg.TORQUE_ENABLE: 1,
    Reg.LED: 1,
    Reg.STATUS_RETURN_LEVEL: 1,
    Reg.HARDWARE_ERROR_STATUS: 1,
    Reg.POSITION_D_GAIN: 2,
    Reg.POSITION_I_GAIN: 2,
    Reg.POSITION_P_GAIN: 2,
    Reg.BUS_WATCHDOG: 1,
    Reg.GOAL_CURRENT: 2,
    Reg.PROFILE_ACCELERATION: 4,
    Reg.PROFILE_VELOCITY: 4,
    Reg.GOAL_POSITION: 4,
    Reg.MOVING: 1,
    Reg.PRESENT_CURRENT: 2,
    Reg.PRESENT_VELOCITY: 4,
    Reg.PRESENT_POSITION: 4,
    Reg.VELOCITY_TRAJECTORY: 4,
    Reg.POSITION_TRAJECTORY: 4,
    Reg.PRESENT_INPUT_VOLTAGE: 2,
    Reg.PRESENT_TEMPERATURE: 1,
}

# One sync read covers Present Current .. Present Temperature.
STATE_START = Reg.PRESENT_CURRENT
STATE_LENGTH = Reg.PRESENT_TEMPERATURE + 1 - Reg.PRESENT_CURRENT  # 21 bytes


class HardwareErrorBit(IntFlag):
    """Hardware Error Status (70) bits."""

    INPUT_VOLTAGE = 0x01
    OVERHEATING = 0x04
    MOTOR_ENCODER = 0x08
    ELECTRICAL_SHOCK = 0x10
    OVERLOAD = 0x20


def describe_hardware_error(bits: int) -> str:
    """Hardware Error Status bits in words ("overload, overheating"), or the hex value."""
    names = [str(b.name).lower().replace("_", " ") for b in HardwareErrorBit if bits & b]
    return ", ".join(names) if names else f"0x{bits:02x}"


# Protocol 2.0 status packet error numbers (low 7 bits of the error byte).
STATUS_ERRORS = {
    1: "result fail",
    2: "instruction error",
    3: "CRC error",
    4: "data range error",
    5: "data length error",
    6: "data limit error",
    7: "access error",
}

# dynamixel_sdk COMM_* result codes.
COMM_RESULTS = {
    0: "success",
    -1000: "port busy",
    -1001: "tx failed",
    -1002: "rx failed",
    -2000: "bad instruction packet",
    -3000: "rx waiting",
    -3001: "no status packet (timeout)",
    -3002: "corrupt status packet (CRC/length)",
    -9000: "not available",
}


class _ServoErrorMixin:
    servo_id: int | None
    register: int | None
    code: int | None

    def _init_fields(self, servo_id: int | None, register: int | None, code: int | None) -> None:
        self.servo_id = servo_id
        self.register = None if register is None else int(register)
        self.code = code


class ServoCommunicationError(CommunicationError, _ServoErrorMixin):
    """No, late or corrupt reply, or the port vanished. ``code`` is the SDK COMM_* result."""

    def __init__(
        self, message: str, *, servo_id: int | None = None, register: int | None = None, code: int | None = None
    ) -> None:
        super().__init__(message)
        self._init_fields(servo_id, register, code)


class ServoDeviceError(DeviceError, _ServoErrorMixin):
    """A servo reported an error. ``code``: status error number or hardware error bits."""

    def __init__(
        self,
        message: str,
        *,
        servo_id: int | None = None,
        register: int | None = None,
        code: int | None = None,
        problems: Sequence[tuple[int, str]] = (),
    ) -> None:
        super().__init__(message)
        self._init_fields(servo_id, register, code)
        self.problems = tuple(problems)
        """(servo_id, description) for aggregated errors (handshake, setup, shutdown)."""


class ServoHardwareError(ServoDeviceError):
    """Hardware Error Status (70) is non-zero (overload, overheating, ...); reboot to clear."""

    reading: RawReading | None = None
    """The sync read that reported the error (set by ``DynamixelCables.read_raw``), if any."""


class HandshakeError(ServoDeviceError):
    """Missing or wrong servos, all listed in ``problems``."""


class SetupError(ServoDeviceError):
    """EEPROM setup differs from the config (mode, limits, return delay); run ``configure()``."""


def ticks_per_mm(spool_radius_mm: float) -> float:
    """Position ticks per mm of cable on a spool of ``spool_radius_mm`` (4096 ticks a turn)."""
    return TICKS_PER_REV / (2.0 * math.pi * spool_radius_mm)


def signed(value: int, size: int) -> int:
    """Two's-complement value of a ``size``-byte register read as unsigned."""
    bits = 8 * size
    value &= (1 << bits) - 1
    return value - (1 << bits) if value >= 1 << (bits - 1) else value
