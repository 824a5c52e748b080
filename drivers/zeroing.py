"""Pretension zeroing as a step machine, and the calibration file it produces.

Procedure, one cable at a time (the others hold): pull the cable in by ``step_mm`` per
``step()`` until its tension current reaches ``current_threshold_ma`` (the slack is gone),
then back off ``back_off_mm`` and, once there, record that position as the cable's zero.
No ``input()``/``print``: the web page or CLI calls ``start()`` then ``step()`` every tick
and shows ``ZeroingStatus``.

Calibration rule (never restored silently): ``open()`` never loads a calibration. Only an
explicit ``apply_calibration(bus, load_calibration(path))`` does, and it refuses unless
(1) the servo ids, directions and spool radii match the config channel for channel, and
(2) every servo's present position implies a cable displacement within
``±(travel_mm + margin_mm)``. A power cycle resets the multi-turn count to one turn
(4096 ticks = 2 pi r mm of cable, far beyond the travel), and a cable that slipped moves
the implied displacement: both fail (2), and the answer is to run the zeroing again.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.errors import ConfigError, DeviceError, InvalidInputError
from vertip.core.validation import check
from vertip.drivers.dxl_registers import MA_PER_CURRENT_UNIT
from vertip.drivers.dynamixel import DynamixelCables

CALIBRATION_VERSION = 1


@dataclass(frozen=True)
class ZeroingParams:
    """Tension-zeroing steps (mm of cable, mA of current); each value checked by :func:`check`."""

    step_mm: float = 0.05
    current_threshold_ma: float = 120.0
    back_off_mm: float = 0.5
    max_pull_mm: float = 30.0
    """Give up on a cable that shows no tension after this much pulling."""
    settle_tolerance_ticks: int = 6
    settle_steps_max: int = 300

    def __post_init__(self) -> None:
        for name in ("step_mm", "current_threshold_ma", "max_pull_mm"):
            check(f"zeroing.{name}", getattr(self, name), gt=0)
        check("zeroing.back_off_mm", self.back_off_mm, ge=0)
        check("zeroing.settle_tolerance_ticks", self.settle_tolerance_ticks, ge=0, integer=True)
        check("zeroing.settle_steps_max", self.settle_steps_max, ge=1, integer=True)


class Phase(str, Enum):
    """Step of the pretension zeroing: one cable at a time is tightened, then backed off."""

    IDLE = "idle"
    TIGHTEN = "tighten"
    BACK_OFF = "back_off"
    DONE = "done"
    FAILED = "failed"


@dataclass(frozen=True)
class ZeroingStatus:
    """Where the zeroing is: phase, the cable channel being worked on (0-based), a message for
    the operator, the measured tension (mA, + = pulling) and the zero ticks found so far.
    """

    phase: Phase
    channel: int | None
    message: str
    tension_ma: float = 0.0
    zero_ticks: tuple[int | None, ...] = ()


@dataclass(frozen=True)
class Calibration:
    """An explicit cable zero: per channel the servo id, zero ticks (Present Position units),
    direction (+1: positive ticks release) and spool radius (mm); when and with what params.
    """

    servo_ids: tuple[int, ...]
    zero_ticks: tuple[int, ...]
    direction: tuple[int, ...]
    spool_radius_mm: tuple[float, ...]
    created_utc: str
    params: dict[str, Any] = field(default_factory=dict)
    version: int = CALIBRATION_VERSION

    def to_json(self) -> str:
        """The calibration as indented JSON (the file format ``load_calibration`` reads)."""
        return json.dumps(asdict(self), indent=2)

    def save(self, path: str | Path) -> None:
        """Write ``to_json()`` to ``path``."""
        Path(path).write_text(self.to_json() + "\n", encoding="utf-8")


def load_calibration(path: str | Path) -> Calibration:
    """Read a calibration file strictly (unknown/missing keys are ``ConfigError``). Does not apply it."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"cannot read calibration {path}: {exc}") from None
    keys = set(Calibration.__dataclass_fields__)
    if (
        not isinstance(data, dict)
        or set(data) - keys
        or {"servo_ids", "zero_ticks", "direction", "spool_radius_mm", "created_utc"} - set(data)
    ):
        raise ConfigError(
            f"calibration {path}: keys must be {sorted(keys)}, got {sorted(data) if isinstance(data, dict) else data!r}"
        )
    if data.get("version", CALIBRATION_VERSION) != CALIBRATION_VERSION:
        raise ConfigError(f"calibration {path}: version {data['version']} not supported")
    try:
        cal = Calibration(
            servo_ids=tuple(int(v) for v in data["servo_ids"]),
            zero_ticks=tuple(int(v) for v in data["zero_ticks"]),
            direction=tuple(int(v) for v in data["direction"]),
            spool_radius_mm=tuple(float(v) for v in data["spool_radius_mm"]),
            created_utc=str(data["created_utc"]),
            params=dict(data.get("params", {})),
        )
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"calibration {path}: {exc}") from None
    n = len(cal.servo_ids)
    if not (len(cal.zero_ticks) == len(cal.direction) == len(cal.spool_radius_mm) == n):
        raise ConfigError(f"calibration {path}: per-channel lists differ in length")
    if not np.all(np.isfinite(cal.spool_radius_mm)):
        raise ConfigError(f"calibration {path}: non-finite spool radius")
    return cal


def apply_calibration(bus: DynamixelCables, cal: Calibration, *, margin_mm: float = 2.0) -> None:
    """Explicitly install ``cal`` as the bus zero after checking it fits the servos now (see module doc)."""
    cfg = bus.config
    mismatch = []
    if tuple(cal.servo_ids) != cfg.servo_ids:
        mismatch.append(f"servo ids {list(cal.servo_ids)} != config {list(cfg.servo_ids)}")
    if tuple(cal.direction) != tuple(c.direction for c in cfg.cables):
        mismatch.append("cable directions differ from config")
    if not np.allclose(cal.spool_radius_mm, [c.spool_radius_mm for c in cfg.cables]):
        mismatch.append("spool radii differ from config")
    if mismatch:
        raise ConfigError("calibration does not match this rig: " + "; ".join(mismatch))
    present = bus.read_raw().position_ticks
    dirs = np.array(cal.direction, float)
    tpm = 4096.0 / (2.0 * np.pi * np.array(cal.spool_radius_mm))
    q = dirs * (present - np.array(cal.zero_ticks)) / tpm
    bad = [(sid, float(v)) for sid, v in zip(cal.servo_ids, q, strict=True) if abs(v) > bus.travel_mm + margin_mm]
    if bad:
        raise DeviceError(
            "calibration rejected, servos are not where it expects them (power cycle or slipped "
            "cable?) - run zeroing again: " + ", ".join(f"servo {s}: q={v:+.1f} mm" for s, v in bad)
        )
    bus.set_zero_ticks(cal.zero_ticks)


class PretensionZeroing:
    """Drive with ``start()`` then ``step()`` once per tick until ``phase`` is DONE or FAILED."""

    def __init__(
        self,
        bus: DynamixelCables,
        params: ZeroingParams = ZeroingParams(),
        *,
        now_utc: Callable[[], datetime] = lambda: datetime.now(UTC),
    ) -> None:
        self.bus = bus
        self.params = params
        self._now_utc = now_utc
        cfg = bus.config
        self._dir = np.array([c.direction for c in cfg.cables], dtype=np.int64)
        self._tpm = np.array([4096.0 / (2.0 * np.pi * c.spool_radius_mm) for c in cfg.cables])
        self._status = ZeroingStatus(Phase.IDLE, None, "not started")
        self._zero: list[int | None] = [None] * bus.n_channels
        self._goal: np.ndarray | None = None
        self._start_ticks: np.ndarray | None = None
        self._settle = 0

    @property
    def status(self) -> ZeroingStatus:
        """The last status returned by ``start``/``step``/``abort``."""
        return self._status

    def start(self) -> ZeroingStatus:
        """Begin with cable 1 (needs torque on; the threshold must be below every tension limit)."""
        if not self.bus.torque_on:
            raise DeviceError("zeroing needs torque on (set_torque(True) after the handshake)")
        limits = [c.tension_limit_ma for c in self.bus.config.cables]
        if self.params.current_threshold_ma >= min(limits):
            raise InvalidInputError(
                f"current_threshold_ma ({self.params.current_threshold_ma}) must be below every "
                f"cable's tension_limit_ma ({min(limits)})"
            )
        raw = self.bus.read_raw()
        self._settle = 0
        self._start_ticks = raw.position_ticks.copy()
        self._goal = raw.position_ticks.copy()
        self._zero = [None] * self.bus.n_channels
        return self._set(Phase.TIGHTEN, 0, "tightening cable 1")

    def abort(self, reason: str = "aborted") -> ZeroingStatus:
        """Stop a running zeroing (FAILED with ``reason``); the servos keep their goals."""
        if self._status.phase in (Phase.TIGHTEN, Phase.BACK_OFF):
            return self._set(Phase.FAILED, self._status.channel, reason)
        return self._status

    def step(self) -> ZeroingStatus:
        """One control step (call at a steady rate): read the bus, pull or back off one tick step,
        move to the next cable or finish. Returns the new status.
        """
        st = self._status
        if st.phase not in (Phase.TIGHTEN, Phase.BACK_OFF):
            return st
        ch, goal, start = st.channel, self._goal, self._start_ticks
        if ch is None or goal is None or start is None:  # start() sets all three before TIGHTEN
            raise DeviceError("zeroing is in a moving phase without a channel (step before start)")
        raw = self.bus.read_raw()
        tension = float(-self._dir[ch] * raw.current_units[ch] * MA_PER_CURRENT_UNIT)
        pos = int(raw.position_ticks[ch])
        p = self.params
        if st.phase is Phase.TIGHTEN:
            if tension >= p.current_threshold_ma:
                goal[ch] = pos + self._dir[ch] * int(round(p.back_off_mm * self._tpm[ch]))
                self._settle = 0
                self.bus.write_goal_ticks(goal)
                return self._set(Phase.BACK_OFF, ch, f"cable {ch + 1} taut at {pos} ticks; backing off", tension)
            if abs(pos - int(goal[ch])) > p.settle_tolerance_ticks:  # pull slowly: let the servo follow
                self._settle += 1
                if self._settle > p.settle_steps_max:
                    return self._set(
                        Phase.FAILED,
                        ch,
                        f"cable {ch + 1}: servo stalled below the threshold "
                        "(threshold above the tension limit, or jammed?)",
                        tension,
                    )
                return self._set(Phase.TIGHTEN, ch, f"tightening cable {ch + 1}", tension)
            self._settle = 0
            pulled_mm = float(-self._dir[ch] * (goal[ch] - start[ch]) / self._tpm[ch])
            if pulled_mm >= p.max_pull_mm:
                return self._set(
                    Phase.FAILED,
                    ch,
                    f"cable {ch + 1}: no tension after {pulled_mm:.1f} mm (cable loose or broken?)",
                    tension,
                )
            goal[ch] -= self._dir[ch] * max(1, int(round(p.step_mm * self._tpm[ch])))
            self.bus.write_goal_ticks(goal)
            return self._set(Phase.TIGHTEN, ch, f"tightening cable {ch + 1}", tension)
        # BACK_OFF: wait until the servo reaches the backed-off goal
        self._settle += 1
        if abs(pos - int(goal[ch])) <= p.settle_tolerance_ticks:
            self._zero[ch] = int(goal[ch])
            if ch + 1 < self.bus.n_channels:
                self._settle = 0
                return self._set(Phase.TIGHTEN, ch + 1, f"tightening cable {ch + 2}", tension)
            self.bus.set_zero_ticks(self._zero_ticks())
            return self._set(Phase.DONE, None, "all cables zeroed", tension)
        if self._settle > p.settle_steps_max:
            return self._set(Phase.FAILED, ch, f"cable {ch + 1}: did not reach the back-off position", tension)
        return self._set(Phase.BACK_OFF, ch, f"backing off cable {ch + 1}", tension)

    def _zero_ticks(self) -> list[int]:
        zero = [z for z in self._zero if z is not None]
        if len(zero) != len(self._zero):
            raise DeviceError("zeroing not finished: a cable has no zero yet")
        return zero

    def result(self) -> Calibration:
        """The calibration found (raises ``DeviceError`` unless the phase is DONE)."""
        if self._status.phase is not Phase.DONE:
            raise DeviceError(f"zeroing not finished (phase {self._status.phase.value})")
        cfg = self.bus.config
        return Calibration(
            servo_ids=cfg.servo_ids,
            zero_ticks=tuple(self._zero_ticks()),
            direction=tuple(c.direction for c in cfg.cables),
            spool_radius_mm=tuple(c.spool_radius_mm for c in cfg.cables),
            created_utc=self._now_utc().isoformat(),
            params=asdict(self.params),
        )

    def _set(self, phase: Phase, channel: int | None, message: str, tension: float = 0.0) -> ZeroingStatus:
        self._status = ZeroingStatus(phase, channel, message, tension, tuple(self._zero))
        return self._status
