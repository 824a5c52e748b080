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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

from vertip.core.config import RobotGeometry
from vertip.core.errors import ConfigError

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
        if not 0 <= self.servo_id <= 252:
            raise ConfigError(f"servo_id must be in 0..252, got {self.servo_id}")
        if self.direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {self.direction}")
        _require(self.spool_radius_mm > 0, f"spool_radius_mm must be > 0, got {self.spool_radius_mm}")
        _require(self.pretension_offset_mm >= 0, f"pretension_offset_mm must be >= 0, got {self.pretension_offset_mm}")
        _require(self.tension_limit_ma > 0, f"tension_limit_ma must be > 0, got {self.tension_limit_ma}")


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

    def __post_init__(self) -> None:
        _require(len(self.cables) > 0, "dynamixel.cables: at least one cable needed")
        ids = [c.servo_id for c in self.cables]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ConfigError(f"dynamixel.cables: duplicate servo_id {dup}")
        if self.baud_bps not in DXL_BAUDS:
            raise ConfigError(f"dynamixel.baud_bps must be one of {DXL_BAUDS}, got {self.baud_bps}")
        _require(0 < self.current_limit_ma <= 3209, f"dynamixel.current_limit_ma must be in (0, 3209], got {self.current_limit_ma}")
        for i, c in enumerate(self.cables):
            if c.tension_limit_ma > self.current_limit_ma:
                raise ConfigError(f"dynamixel.cables[{i}].tension_limit_ma ({c.tension_limit_ma}) exceeds "
                                  f"dynamixel.current_limit_ma ({self.current_limit_ma})")
        _require(0 <= self.return_delay_us <= 508 and self.return_delay_us % 2 == 0,
                 f"dynamixel.return_delay_us must be even in 0..508, got {self.return_delay_us}")
        _require(self.travel_mm is None or self.travel_mm > 0, f"dynamixel.travel_mm must be > 0, got {self.travel_mm}")
        _require(self.profile_velocity_rpm >= 0, "dynamixel.profile_velocity_rpm must be >= 0")
        _require(0 <= self.retries <= 10, f"dynamixel.retries must be in 0..10, got {self.retries}")
        _require(1 <= self.sdk_latency_timer_ms <= 1000, "dynamixel.sdk_latency_timer_ms must be in 1..1000")

    @property
    def servo_ids(self) -> tuple[int, ...]:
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
    """A status report older than this is a communication error."""

    def __post_init__(self) -> None:
        _require(self.baud_bps > 0, "slide.baud_bps must be > 0")
        _require(self.steps_per_mm > 0, "slide.steps_per_mm must be > 0")
        if len(self.travel_mm) != 2 or not self.travel_mm[0] < self.travel_mm[1]:
            raise ConfigError(f"slide.travel_mm must be [min, max] with min < max, got {list(self.travel_mm)}")
        _require(self.h_direction in (1, -1), f"slide.h_direction must be +1 or -1, got {self.h_direction}")
        for name in ("max_feed_mm_s", "banner_timeout_s", "command_timeout_s", "homing_timeout_s",
                     "status_poll_hz", "status_timeout_s"):
            _require(getattr(self, name) > 0, f"slide.{name} must be > 0")

    def z_from_h(self, h_mm: float) -> float:
        return self.h_direction * (h_mm - self.home_h_mm)

    def h_from_z(self, z_mm: float) -> float:
        return self.home_h_mm + self.h_direction * z_mm


@dataclass(frozen=True)
class PumpConfig:
    """Suction pump relay on GRBL's flood-coolant output (M8 on / M9 off), same serial link."""

    enabled: bool = True


@dataclass(frozen=True)
class RealSenseConfig:
    serial: str = ""
    """Device serial number; "" = the first device found."""
    width_px: int = 640
    height_px: int = 480
    fps_hz: int = 30
    frame_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        _require(self.width_px > 0 and self.height_px > 0, "camera width_px/height_px must be > 0")
        _require(self.fps_hz > 0, "camera.fps_hz must be > 0")
        _require(self.frame_timeout_s > 0, "camera.frame_timeout_s must be > 0")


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
        _require(self.width_px > 0 and self.height_px > 0, "endoscope width_px/height_px must be > 0")
        _require(self.fps_hz > 0 and self.frame_timeout_s > 0, "endoscope fps_hz/frame_timeout_s must be > 0")


@dataclass(frozen=True)
class HardwareConfig:
    dynamixel: DynamixelConfig
    slide: SlideConfig
    camera: RealSenseConfig = field(default_factory=RealSenseConfig)
    pump: PumpConfig = field(default_factory=PumpConfig)
    endoscope: EndoscopeConfig | None = None

    def check_geometry(self, geometry: RobotGeometry) -> None:
        """Cross-check against the robot geometry (channel count, travel limits)."""
        if len(self.dynamixel.cables) != geometry.n_cables:
            raise ConfigError(f"dynamixel.cables has {len(self.dynamixel.cables)} entries, geometry has "
                              f"{geometry.n_cables} cables (channel order = RobotGeometry.cables)")
        lo, hi = self.slide.travel_mm
        if lo < geometry.slide_min_mm or hi > geometry.slide_max_mm:
            raise ConfigError(f"slide.travel_mm {list(self.slide.travel_mm)} leaves the geometry's slide range "
                              f"[{geometry.slide_min_mm}, {geometry.slide_max_mm}]")

    def with_ports(self, *, dynamixel_port: str | None = None, slide_port: str | None = None) -> "HardwareConfig":
        dxl = self.dynamixel if dynamixel_port is None else dataclasses.replace(self.dynamixel, port=dynamixel_port)
        slide = self.slide if slide_port is None else dataclasses.replace(self.slide, port=slide_port)
        return dataclasses.replace(self, dynamixel=dxl, slide=slide)


# ---- parsing ---------------------------------------------------------------------------

def _require(ok: bool, message: str) -> None:
    if not ok:
        raise ConfigError(message)


def _convert(tp: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        return _convert(inner[0], value, where)
    if dataclasses.is_dataclass(tp):
        return build(tp, value, where)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: expected {len(args)} values, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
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


def build(cls: type, data: Any, where: str):
    """Build frozen dataclass ``cls`` from a mapping, rejecting unknown and missing keys."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields_ = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields_:
            raise ConfigError(f"{where}: unknown key {key!r} ({where}.{key}); allowed: {sorted(fields_)}")
    kwargs = {}
    for name, f in fields_.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{where}.{name}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where}: missing required key {name!r}")
    try:
        return cls(**kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def parse_hardware_config(data: Mapping[str, Any], geometry: RobotGeometry | None = None) -> HardwareConfig:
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
