"""Hardware configuration of the real rig: one TOML file, strictly validated, frozen.

Units are in the field names. Channel order of ``dynamixel.cables`` is the order of
``RobotGeometry.cables``. Unknown keys, duplicate servo ids, wrong types and non-finite
numbers raise ``ConfigError`` naming the offending key. See ``hardware.example.toml``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from vertip.core.config import RobotGeometry
from vertip.core.errors import ConfigError
from vertip.core.validation import check, check_choice, require

MA_PER_CURRENT_UNIT = 2.69  # XM430-W350 Present/Goal Current resolution
DXL_BAUDS = (9600, 57600, 115200, 1_000_000, 2_000_000, 3_000_000, 4_000_000)


@dataclass(frozen=True)
class CableChannel:
    """One cable actuator: a Dynamixel turning a spool."""

    servo_id: int
    spool_radius_mm: float
    direction: int = 1
    """+1: positive ticks release the cable (positive displacement); -1: the opposite."""
    pretension_offset_mm: float = 0.0
    """Cable kept pulled in beyond the zero when q = 0 (>= 0), to keep the cable taut."""
    tension_limit_ma: float = 400.0
    """Goal Current in current-based position mode: the cable tension cap."""

    def __post_init__(self) -> None:
        check("servo_id", self.servo_id, ge=0, le=252, integer=True)
        check_choice("direction", self.direction, (1, -1))
        check("spool_radius_mm", self.spool_radius_mm, gt=0)
        check("pretension_offset_mm", self.pretension_offset_mm, ge=0)
        check("tension_limit_ma", self.tension_limit_ma, gt=0)


@dataclass(frozen=True)
class DynamixelConfig:
    """The cable servo bus (Protocol 2.0, XM430-W350)."""

    port: str
    cables: tuple[CableChannel, ...]
    baud_bps: int = 1_000_000
    current_limit_ma: float = 1000.0
    """Expected EEPROM Current Limit (38); every tension limit must be <= this."""
    return_delay_us: int = 0
    """Expected Return Delay Time (9), in us (register unit 2 us)."""
    travel_mm: float | None = None
    """Optional tighter |q| bound than ``RobotGeometry.cable_travel_mm``."""
    profile_velocity_rpm: float = 0.0
    """Profile Velocity written on torque enable (0 = no profile)."""
    retries: int = 2
    """Extra attempts per bus transaction before a typed error."""
    sdk_latency_timer_ms: int = 16
    """dynamixel_sdk.port_handler.LATENCY_TIMER; packet timeout is about 2x this + 2 ms."""
    bus_watchdog_ms: int = 200
    """XM430 Bus Watchdog (98), armed while torque is on: a servo that hears no instruction for
    this long stops and locks its goals (4 ticks at 20 Hz; multiple of 20 ms, 20..2540; 0 = off)."""
    reboot_timeout_s: float = 1.0
    """How long a rebooted servo may take to answer a ping again."""

    def __post_init__(self) -> None:
        require(len(self.cables) > 0, "dynamixel.cables", list(self.cables), "at least one cable")
        ids = [c.servo_id for c in self.cables]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(
                f"dynamixel.cables: duplicate servo_id {dup}",
                key="dynamixel.cables",
                value=dup,
                allowed="distinct servo ids",
            )
        check_choice("dynamixel.baud_bps", self.baud_bps, DXL_BAUDS)
        check("dynamixel.current_limit_ma", self.current_limit_ma, gt=0, le=3209)
        for i, c in enumerate(self.cables):
            check(f"dynamixel.cables[{i}].tension_limit_ma", c.tension_limit_ma, gt=0, le=self.current_limit_ma)
        check("dynamixel.return_delay_us", self.return_delay_us, ge=0, le=508, integer=True)
        require(
            self.return_delay_us % 2 == 0,
            "dynamixel.return_delay_us",
            self.return_delay_us,
            "even (register unit 2 us)",
        )
        if self.travel_mm is not None:
            check("dynamixel.travel_mm", self.travel_mm, gt=0)
        check("dynamixel.profile_velocity_rpm", self.profile_velocity_rpm, ge=0)
        check("dynamixel.retries", self.retries, ge=0, le=10, integer=True)
        check("dynamixel.sdk_latency_timer_ms", self.sdk_latency_timer_ms, ge=1, le=1000, integer=True)
        require(
            self.bus_watchdog_ms == 0 or (20 <= self.bus_watchdog_ms <= 2540 and self.bus_watchdog_ms % 20 == 0),
            "dynamixel.bus_watchdog_ms",
            self.bus_watchdog_ms,
            "0 (off) or a multiple of 20 in [20, 2540]",
        )
        check("dynamixel.reboot_timeout_s", self.reboot_timeout_s, gt=0)

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Bus id of each cable's servo, in channel order."""
        return tuple(c.servo_id for c in self.cables)


@dataclass(frozen=True)
class SlideConfig:
    """GRBL 1.1 insertion slide (Z axis, 1 mm lead screw). h = home_h_mm + h_direction * MPos_z."""

    port: str
    baud_bps: int = 115200
    steps_per_mm: float = 800.0
    """Expected $102."""
    travel_mm: tuple[float, float] = (0.0, 80.0)
    """Allowed insertion range [h_min, h_max]; moves are clamped into it."""
    home_h_mm: float = 0.0
    h_direction: int = -1
    """-1: GRBL's negative machine space (Z from 0 down to -$132 inserts)."""
    max_feed_mm_s: float = 10.0
    banner_timeout_s: float = 3.0
    command_timeout_s: float = 1.0
    homing_timeout_s: float = 30.0
    status_poll_hz: float = 20.0
    status_timeout_s: float = 0.5
    """A status report older than this is a communication error (``state()`` raises)."""
    call_budget_s: float = 0.02
    """Longest a per-tick call (``state``, ``move_to``, pump ``set``) waits for GRBL; an answer
    that comes later completes in the reader thread (a late error surfaces on the next call)."""
    reset_retry_s: float = 0.6
    """A soft reset not answered by a banner within this is sent again (GRBL 1.1h drops a reset
    that arrives in the ~500 ms after a limit alarm), until ``banner_timeout_s``."""
    reset_window_s: float = 1.0
    """After ALARM:1/2, wait at most this for "[MSG:Reset to continue]" before resetting."""

    def __post_init__(self) -> None:
        check("slide.baud_bps", self.baud_bps, gt=0, integer=True)
        check("slide.steps_per_mm", self.steps_per_mm, gt=0)
        require(
            len(self.travel_mm) == 2 and self.travel_mm[0] < self.travel_mm[1],
            "slide.travel_mm",
            list(self.travel_mm),
            "[min, max] with min < max",
        )
        check_choice("slide.h_direction", self.h_direction, (1, -1))
        for name in (
            "max_feed_mm_s",
            "banner_timeout_s",
            "command_timeout_s",
            "homing_timeout_s",
            "status_poll_hz",
            "status_timeout_s",
            "call_budget_s",
            "reset_retry_s",
        ):
            check(f"slide.{name}", getattr(self, name), gt=0)
        check("slide.reset_window_s", self.reset_window_s, ge=0)

    def z_from_h(self, h_mm: float) -> float:
        """GRBL machine Z (mm) of insertion ``h_mm`` (Z = h_direction * (h - home_h_mm))."""
        return self.h_direction * (h_mm - self.home_h_mm)

    def h_from_z(self, z_mm: float) -> float:
        """Insertion h (mm) of GRBL machine Z ``z_mm`` (inverse of ``z_from_h``)."""
        return self.home_h_mm + self.h_direction * z_mm


@dataclass(frozen=True)
class PumpConfig:
    """Suction pump relay on GRBL's flood-coolant output (M8 on / M9 off), same serial link."""

    enabled: bool = True


CAMERA_KINDS = ("realsense", "virtual", "absent")


@dataclass(frozen=True)
class RealSenseConfig:
    """The tracking camera (``[camera]``): kind, device, image size (px) and rate (Hz), frame timeout."""

    kind: str = "realsense"
    """"realsense": the D435; "virtual": frames rendered from the measured cable state (no
    camera needed, closed loop over the model; see drivers/virtual_camera.py); "absent": no
    frames, the console runs open loop."""
    serial: str = ""
    """Device serial number; "" = the first device found."""
    width_px: int = 640
    height_px: int = 480
    fps_hz: int = 30
    frame_timeout_s: float = 1.0
    reference_marker: bool = False
    """The mount carries the layout's reference marker (where and what colour: geometry.markers.reference),
    whose offset corrects the camera calibration's bias (core/reference.py); false: tracked as before,
    the status reads "no reference marker"."""

    def __post_init__(self) -> None:
        check_choice("camera.kind", self.kind, CAMERA_KINDS)
        check("camera.width_px", self.width_px, gt=0, integer=True)
        check("camera.height_px", self.height_px, gt=0, integer=True)
        check("camera.fps_hz", self.fps_hz, gt=0, integer=True)
        check("camera.frame_timeout_s", self.frame_timeout_s, gt=0)


@dataclass(frozen=True)
class EndoscopeConfig:
    """Colour-only OpenCV camera. ``device`` is an index ("0") or a path/URL."""

    device: str
    width_px: int = 640
    height_px: int = 480
    fps_hz: int = 30
    fx_px: float = 0.0
    """Intrinsics; 0 = rough guess from the width (uncalibrated)."""
    fy_px: float = 0.0
    cx_px: float = 0.0
    cy_px: float = 0.0
    frame_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        check("endoscope.width_px", self.width_px, gt=0, integer=True)
        check("endoscope.height_px", self.height_px, gt=0, integer=True)
        check("endoscope.fps_hz", self.fps_hz, gt=0, integer=True)
        check("endoscope.frame_timeout_s", self.frame_timeout_s, gt=0)
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            check(f"endoscope.{name}", getattr(self, name), ge=0)


@dataclass(frozen=True)
class HardwareConfig:
    """The whole hardware file: servo bus, slide, tracking camera, pump, optional endoscope."""

    dynamixel: DynamixelConfig
    slide: SlideConfig
    camera: RealSenseConfig = field(default_factory=RealSenseConfig)
    pump: PumpConfig = field(default_factory=PumpConfig)
    endoscope: EndoscopeConfig | None = None

    def check_geometry(self, geometry: RobotGeometry) -> None:
        """Cross-check against the robot geometry (channel count, travel limits)."""
        if len(self.dynamixel.cables) != geometry.n_cables:
            raise ConfigError(
                f"dynamixel.cables has {len(self.dynamixel.cables)} entries, geometry has "
                f"{geometry.n_cables} cables (channel order = RobotGeometry.cables)"
            )
        lo, hi = self.slide.travel_mm
        if lo < geometry.slide_min_mm or hi > geometry.slide_max_mm:
            raise ConfigError(
                f"slide.travel_mm {list(self.slide.travel_mm)} leaves the geometry's slide range "
                f"[{geometry.slide_min_mm}, {geometry.slide_max_mm}]"
            )

    def with_ports(self, *, dynamixel_port: str | None = None, slide_port: str | None = None) -> HardwareConfig:
        """The same config with the servo and/or slide serial ports replaced (emulators, CLI flags)."""
        dxl = self.dynamixel if dynamixel_port is None else dataclasses.replace(self.dynamixel, port=dynamixel_port)
        slide = self.slide if slide_port is None else dataclasses.replace(self.slide, port=slide_port)
        return dataclasses.replace(self, dynamixel=dxl, slide=slide)


# ---- parsing ---------------------------------------------------------------------------


_T = TypeVar("_T")


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, where)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        return build(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported field type {tp!r}")  # pragma: no cover - programming error


def build(cls: type[_T], data: Any, where: str) -> _T:
    """Build frozen dataclass ``cls`` from a mapping, rejecting unknown and missing keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields_ = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]  # cls is a dataclass
    for key in data:
        if key not in fields_:
            raise ConfigError(f"{where}: unknown key {key!r} ({where}.{key}); allowed: {sorted(fields_)}")
    kwargs: dict[str, Any] = {}
    for name, f in fields_.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{where}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key {name!r}")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        if exc.key is not None:  # a field's own check: name it by its full path
            head, _, last = where.rpartition(".")
            first, _, rest = exc.key.partition(".")
            key = f"{head}.{exc.key}" if rest and first == last else f"{where}.{exc.key}"
            raise ConfigError(key=key, value=exc.value, allowed=exc.allowed) from None
        raise ConfigError(f"{where}: {exc}") from None


def parse_hardware_config(data: Mapping[str, Any], geometry: RobotGeometry | None = None) -> HardwareConfig:
    """Validate a parsed hardware TOML table (see ``hardware.example.toml``); ``geometry`` adds
    the cross-checks (cable count, slide range). Raises ``ConfigError`` naming the key."""
    cfg = build(HardwareConfig, data, "hardware")
    if geometry is not None:
        cfg.check_geometry(geometry)
    return cfg


def load_hardware_config(path: str | Path, geometry: RobotGeometry | None = None) -> HardwareConfig:
    """Read and validate a hardware TOML file. ``geometry`` adds the cross-checks."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read hardware config {p}: {exc}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    return parse_hardware_config(data, geometry)


EXAMPLE_PATH = Path(__file__).with_name("hardware.example.toml")
