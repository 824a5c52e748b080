"""Cable actuators: six XM430-W350 servos on one Protocol 2.0 bus (dynamixel-sdk).

Life cycle: ``open()`` pings every id, checks model and firmware (one ``HandshakeError``
lists every missing/wrong servo), leaves torque off and verifies the EEPROM setup (mode 5,
current limit, return delay) without rewriting it; ``configure()`` is the explicit,
separate step that writes EEPROM (torque off). ``set_torque(True)`` writes Goal Current
(the tension cap) and Goal Position = Present Position before enabling torque. Each tick
is one GroupSyncWrite of goal positions and one GroupSyncRead of 126..146. ``close()``
broadcasts torque off, then confirms per servo, collects failures and raises them after.

Bus Watchdog (98): ``set_torque(True)`` clears it, enables torque, then arms it at
``bus_watchdog_ms`` (default 200 ms = 4 ticks at 20 Hz). Every instruction packet feeds it,
so the loop's per-tick sync read + sync write keep it fed; if the host dies or the USB link
drops, each servo stops where it is within that time and locks its goals (the XM430 keeps
torque on: it holds position with at most Goal Current). ``open()`` clears a watchdog error
left by a dead session (``watchdog_recovered`` lists those ids); ``read()`` checks for a
tripped watchdog every ``WATCHDOG_CHECK_TICKS`` reads and raises ``ServoCommunicationError``.

``read()`` reports a servo's Hardware Error Status in ``CableReading.hardware_error`` (it
raises only when the bus fails, naming the servo); ``reboot(ids)`` clears it.

Displacement q (mm, + = released) <-> ticks: ticks = zero + dir * (q - pretension) * 4096 / (2 pi r).
There is no zero until ``zero_here()``, ``set_zero_ticks()`` or an explicit
``zeroing.apply_calibration()``: a calibration is never restored silently.
"""

from __future__ import annotations

import atexit
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from types import ModuleType, TracebackType
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import DeviceError, InvalidInputError, VertipError
from vertip.drivers.dxl_registers import (
    COMM_RESULTS,
    GOAL_POSITION_MAX,
    MA_PER_CURRENT_UNIT,
    MODE_CURRENT_BASED_POSITION,
    MODEL_XM430_W350,
    RPM_PER_VELOCITY_UNIT,
    STATUS_ALERT_BIT,
    TICKS_PER_REV,
    HandshakeError,
    HardwareErrorBit,
    Reg,
    ServoCommunicationError,
    ServoDeviceError,
    ServoHardwareError,
    SetupError,
    describe_hardware_error,
    signed,
    ticks_per_mm,
)
from vertip.drivers.dxl_transport import DxlTransport
from vertip.drivers.hwconfig import DynamixelConfig
from vertip.drivers.interfaces import CableReading

log = logging.getLogger(__name__)

# Torque must drop on these hardware errors (Shutdown register 63; factory default 0x34).
SHUTDOWN_REQUIRED = int(HardwareErrorBit.OVERLOAD | HardwareErrorBit.OVERHEATING)
WATCHDOG_UNIT_MS = 20
WATCHDOG_ERROR = 0xFF  # Bus Watchdog reads -1 after it expired
WATCHDOG_CHECK_TICKS = 10


@dataclass(frozen=True)
class ServoInfo:
    """What the handshake found on one servo: bus id, model number, firmware version."""

    servo_id: int
    model_number: int
    firmware: int


@dataclass(frozen=True)
class RawReading:
    """One sync read in register units (per channel, channel order = config)."""

    t_s: float
    position_ticks: np.ndarray  # int64
    velocity_units: np.ndarray  # 0.229 rpm
    current_units: np.ndarray  # 2.69 mA, signed as the servo reports it
    voltage_v: np.ndarray
    temperature_c: np.ndarray
    hardware_error: tuple[int, ...]


class DynamixelCables:
    """``CableActuators`` over dynamixel-sdk. Not thread-safe across processes; one lock per bus."""

    def __init__(
        self,
        config: DynamixelConfig,
        geometry: RobotGeometry,
        *,
        clock: Callable[[], float] = time.monotonic,
        sdk: ModuleType | Any = None,
    ) -> None:
        self.config = config
        self.n_channels = len(config.cables)
        self._ids = config.servo_ids
        self._dir = np.array([c.direction for c in config.cables], dtype=float)
        self._tpm = np.array([ticks_per_mm(c.spool_radius_mm) for c in config.cables])
        self._pre = np.array([c.pretension_offset_mm for c in config.cables])
        self._radius = np.array([c.spool_radius_mm for c in config.cables])
        travel = (
            geometry.cable_travel_mm if config.travel_mm is None else min(config.travel_mm, geometry.cable_travel_mm)
        )
        self.travel_mm = float(travel)
        self._clock = clock
        self._sdk = sdk
        self._lock = threading.RLock()
        self._bus = DxlTransport(
            config.port, config.baud_bps, retries=config.retries, latency_timer_ms=config.sdk_latency_timer_ms
        )
        self._handshake_ok = False
        self._torque_on = False
        self._zero: np.ndarray | None = None
        self.servo_info: tuple[ServoInfo, ...] = ()
        self.setup_problems: tuple[tuple[int, str], ...] = ()
        self.last_reading: CableReading | None = None
        """The last ``read()`` (for observers such as the virtual camera: no extra bus traffic)."""
        self.watchdog_recovered: tuple[int, ...] = ()
        """Servo ids whose Bus Watchdog had expired (a previous session died) and was cleared by open()."""
        self._ticks = 0

    # ---- life cycle -------------------------------------------------------------------
    def __enter__(self) -> DynamixelCables:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        try:
            self.close()
        except VertipError:
            if exc_type is None:
                raise
            log.exception("torque-off during exception handling failed")

    @property
    def is_open(self) -> bool:
        """True while the port is open."""
        return self._bus.is_open

    @property
    def servo_ids(self) -> tuple[int, ...]:
        """Bus id of each channel, in channel order."""
        return self._ids

    @property
    def torque_on(self) -> bool:
        """Torque was enabled and the bus has not failed since."""
        return self._torque_on and self._bus.broken is None

    @property
    def stats(self) -> dict[str, int]:
        """Bus error counters (retries, timeouts, corrupt, tx_failures) and completed ticks."""
        return {**self._bus.stats, "ticks": self._ticks}

    @property
    def transport(self) -> DxlTransport:
        """Low-level register access (doctor, bench); bypasses the cable-level checks."""
        return self._bus

    def open(self, *, check_setup: bool = True) -> None:
        """Open the port, handshake, torque off, verify setup (raise ``SetupError`` if ``check_setup``)."""
        with self._lock:
            if self._bus.is_open:
                return
            if self._sdk is None:
                import dynamixel_sdk  # lazy: optional hardware dependency

                self._sdk = dynamixel_sdk
            self._bus.open(self._sdk, self._ids)
            atexit.register(self._atexit)
            try:
                self._handshake()
                self._all_torque_off(confirm=True)
                self.watchdog_recovered = self._clear_watchdog()
                self.setup_problems = self._check_setup()
            except BaseException:
                self._close_port()
                raise
            if check_setup and self.setup_problems:
                self._close_port()
                raise SetupError(
                    self._problem_text("servo setup differs from config (run configure())", self.setup_problems),
                    problems=self.setup_problems,
                )

    def configure(self) -> None:
        """Write the EEPROM setup (torque off first): mode 5, Current Limit, Return Delay, no reverse."""
        with self._lock:
            self._require_handshake()
            self._all_torque_off(confirm=True)
            limit = int(round(self.config.current_limit_ma / MA_PER_CURRENT_UNIT))
            for sid in self._ids:
                self._write(sid, Reg.OPERATING_MODE, MODE_CURRENT_BASED_POSITION)
                self._write(sid, Reg.CURRENT_LIMIT, limit)
                self._write(sid, Reg.RETURN_DELAY_TIME, self.config.return_delay_us // 2)
                drive = self._read(sid, Reg.DRIVE_MODE)
                if drive & 0x01:
                    self._write(sid, Reg.DRIVE_MODE, drive & ~0x01)
                shutdown = self._read(sid, Reg.SHUTDOWN)
                if shutdown & SHUTDOWN_REQUIRED != SHUTDOWN_REQUIRED:
                    self._write(sid, Reg.SHUTDOWN, shutdown | SHUTDOWN_REQUIRED)
            self.setup_problems = self._check_setup()
            if self.setup_problems:
                raise SetupError(
                    self._problem_text("setup still wrong after configure()", self.setup_problems),
                    problems=self.setup_problems,
                )

    def close(self) -> None:
        """Torque off every servo (broadcast, then confirmed one by one), close the port.

        Idempotent. Every servo is tried; failures are raised together afterwards.
        """
        with self._lock:
            if not self._bus.is_open:
                return
            failures: list[tuple[int, str]] = []
            try:
                failures = self._all_torque_off(confirm=True, collect=True)
            finally:
                self._close_port()
            if failures:
                raise ServoDeviceError(
                    self._problem_text("torque-off not confirmed", failures),
                    servo_id=failures[0][0],
                    register=Reg.TORQUE_ENABLE,
                    problems=failures,
                )

    def _atexit(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter is exiting: log, never raise
            log.exception("torque-off at exit failed")

    def _close_port(self) -> None:
        self._torque_on = self._handshake_ok = False
        atexit.unregister(self._atexit)
        self._bus.close()

    # ---- torque -------------------------------------------------------------------------
    def set_torque(self, on: bool) -> None:
        """Torque on or off on every servo.

        On needs a passed handshake and no setup problems (else ``SetupError``); a latched
        hardware error raises; Goal Current is set to each cable's ``tension_limit_ma`` first.
        Off is confirmed by reading Torque Enable back and tried on every servo; failures are
        collected and raised together after all attempts.
        """
        with self._lock:
            if not on:
                failures = self._all_torque_off(confirm=True, collect=True)
                if failures:
                    raise ServoDeviceError(
                        self._problem_text("torque-off not confirmed", failures),
                        servo_id=failures[0][0],
                        register=Reg.TORQUE_ENABLE,
                        problems=failures,
                    )
                return
            self._require_handshake()
            if self.setup_problems:
                raise SetupError(
                    self._problem_text("refusing torque: setup differs (run configure())", self.setup_problems),
                    problems=self.setup_problems,
                )
            raw = self.read_raw()  # raises on hardware errors
            try:
                self._clear_watchdog()
                for i, sid in enumerate(self._ids):
                    units = int(round(self.config.cables[i].tension_limit_ma / MA_PER_CURRENT_UNIT))
                    self._write(sid, Reg.GOAL_CURRENT, units)
                    pv = int(round(self.config.profile_velocity_rpm / RPM_PER_VELOCITY_UNIT))
                    self._write(sid, Reg.PROFILE_VELOCITY, pv)
                    self._write(sid, Reg.GOAL_POSITION, int(raw.position_ticks[i]))  # hold where it is
                for sid in self._ids:
                    self._write(sid, Reg.TORQUE_ENABLE, 1)
                if self.config.bus_watchdog_ms:  # armed last: it only runs with torque on
                    for sid in self._ids:
                        self._write(sid, Reg.BUS_WATCHDOG, self.config.bus_watchdog_ms // WATCHDOG_UNIT_MS)
            except BaseException:
                self._all_torque_off(confirm=False, collect=True)
                raise
            self._torque_on = True

    def _all_torque_off(self, *, confirm: bool, collect: bool = False) -> list[tuple[int, str]]:
        failures: list[tuple[int, str]] = []
        if not self._bus.is_open:
            return failures
        if self._bus.broken is None:
            try:  # one broadcast relaxes everyone at once, even a servo that no longer answers
                self._bus.broadcast_write1(Reg.TORQUE_ENABLE, 0)
            except VertipError:
                pass  # the port is gone: the per-servo attempts below report it
        if confirm:
            for sid in self._ids:
                try:
                    self._write(sid, Reg.TORQUE_ENABLE, 0)
                except VertipError as exc:
                    if not collect:
                        raise
                    failures.append((sid, str(exc)))
        self._torque_on = False
        return failures

    # ---- zero -----------------------------------------------------------------------------
    @property
    def zero_ticks(self) -> np.ndarray | None:
        """Goal-position ticks of q = 0 per channel (int64), None before zeroing."""
        return None if self._zero is None else self._zero.copy()

    def set_zero_ticks(self, ticks: Sequence[float] | np.ndarray) -> None:
        """Install ``ticks`` (one per channel, raw Present Position units) as q = 0."""
        z = np.asarray(ticks, dtype=float)
        if z.shape != (self.n_channels,) or not np.all(np.isfinite(z)) or np.any(np.abs(z) > GOAL_POSITION_MAX):
            raise InvalidInputError(f"zero ticks must be {self.n_channels} finite values within ±{GOAL_POSITION_MAX}")
        self._zero = np.round(z).astype(np.int64)

    def zero_here(self) -> np.ndarray:
        """Declare the present positions to be q = 0 (explicit; bench, tests, manual setups)."""
        raw = self.read_raw()
        zero: np.ndarray = raw.position_ticks + np.round(self._dir * self._pre * self._tpm).astype(np.int64)
        self.set_zero_ticks(zero)
        return zero.astype(np.int64)

    def mm_to_ticks(self, q_mm: np.ndarray) -> np.ndarray:
        """Cable displacement (mm, + = released, per channel) to goal ticks (int64)."""
        zero = self._require_zero()
        ticks: np.ndarray = zero + np.round(self._dir * (q_mm - self._pre) * self._tpm).astype(np.int64)
        return ticks

    def ticks_to_mm(self, ticks: np.ndarray) -> np.ndarray:
        """Position ticks (per channel) to cable displacement (mm, + = released)."""
        zero = self._require_zero()
        q: np.ndarray = self._dir * (np.asarray(ticks, dtype=float) - zero) / self._tpm + self._pre
        return q

    # ---- tick I/O -------------------------------------------------------------------------
    def write_displacements(self, q_mm: Sequence[float] | np.ndarray) -> np.ndarray:
        """Clamp q to ±travel_mm, send one GroupSyncWrite; return the mm actually sent."""
        q = np.asarray(q_mm, dtype=float)
        if q.shape != (self.n_channels,):
            raise InvalidInputError(f"q_mm must have shape ({self.n_channels},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InvalidInputError(f"q_mm must be finite, got {q.tolist()}")
        with self._lock:
            ticks = self.mm_to_ticks(np.clip(q, -self.travel_mm, self.travel_mm))
            self.write_goal_ticks(ticks)
            return self.ticks_to_mm(ticks)

    def write_goal_ticks(self, ticks: Sequence[float] | np.ndarray) -> np.ndarray:
        """Raw goal positions (one GroupSyncWrite), clamped to the mode-5 goal range.

        Used by zeroing and tests; ``write_displacements`` is the clamped control path.
        """
        t = np.asarray(ticks, dtype=float)
        if t.shape != (self.n_channels,) or not np.all(np.isfinite(t)):
            raise InvalidInputError(f"goal ticks must be {self.n_channels} finite values")
        goals: np.ndarray = np.clip(np.round(t), -GOAL_POSITION_MAX, GOAL_POSITION_MAX).astype(np.int64)
        with self._lock:
            self._require_open()
            self._bus.sync_write_goals(self._ids, goals.tolist())
            return goals

    def read_raw(self, *, raise_on_fault: bool = True) -> RawReading:
        """One GroupSyncRead of 126..146; an alert bit triggers a read of Hardware Error Status."""
        with self._lock:
            self._require_open()
            data, errors = self._bus.sync_read_state(self._ids)
            t = self._clock()
            n = self.n_channels
            pos, vel, cur = np.zeros(n, np.int64), np.zeros(n), np.zeros(n)
            volt, temp = np.zeros(n), np.zeros(n)
            hw = [0] * n
            for i, sid in enumerate(self._ids):
                d = data[sid]
                cur[i] = signed(int.from_bytes(d[0:2], "little"), 2)
                vel[i] = signed(int.from_bytes(d[2:6], "little"), 4)
                pos[i] = signed(int.from_bytes(d[6:10], "little"), 4)
                volt[i] = int.from_bytes(d[18:20], "little") * 0.1
                temp[i] = d[20]
                if errors[sid] & STATUS_ALERT_BIT:
                    hw[i] = self._read(sid, Reg.HARDWARE_ERROR_STATUS, check_alert=False)
            self._ticks += 1
            raw = RawReading(t, pos, vel, cur, volt, temp, tuple(hw))
            if raise_on_fault and any(hw):
                bad = [
                    (sid, f"hardware error 0x{e:02x} ({describe_hardware_error(e)})")
                    for sid, e in zip(self._ids, hw, strict=True)
                    if e
                ]
                self._torque_on = False  # the servo's Shutdown already dropped torque
                err = ServoHardwareError(
                    self._problem_text("servo hardware error (reboot to clear)", bad),
                    servo_id=bad[0][0],
                    register=Reg.HARDWARE_ERROR_STATUS,
                    code=hw[self._ids.index(bad[0][0])],
                    problems=bad,
                )
                err.reading = raw
                raise err
            return raw

    def read(self, *, raise_on_fault: bool = False) -> CableReading:
        """One sync read. A servo hardware error is reported in ``hardware_error`` (and drops
        ``torque_on``), not raised; a bus failure or a tripped watchdog raises, naming the servo."""
        raw = self.read_raw(raise_on_fault=raise_on_fault)
        if any(raw.hardware_error):
            self._torque_on = False  # the servo's Shutdown dropped its torque
        if self._torque_on and self.config.bus_watchdog_ms and self._ticks % WATCHDOG_CHECK_TICKS == 0:
            self._check_watchdog()
        rpm = raw.velocity_units * RPM_PER_VELOCITY_UNIT
        self.last_reading = reading = CableReading(
            t_s=raw.t_s,
            position_mm=self.ticks_to_mm(raw.position_ticks),
            velocity_mm_s=self._dir * rpm / 60.0 * 2.0 * np.pi * self._radius,
            current_ma=-self._dir * raw.current_units * MA_PER_CURRENT_UNIT,  # + = pulling (tension)
            temperature_c=raw.temperature_c,
            hardware_error=raw.hardware_error,
            torque_on=self._torque_on,
        )
        return reading

    def reboot(self, ids: Sequence[int] | None = None) -> dict[int, int]:
        """Reboot servos (default: all) with instruction 0x08, wait for each to answer a ping,
        re-read Hardware Error Status; returns {servo_id: status} (0 = cleared).

        Torque is off afterwards on every servo. A reboot loses the multi-turn count (position
        comes back within one turn): the zero is shifted by the whole turns lost, so q keeps
        its meaning as long as a spool turns less than half a turn during the reboot."""
        ids = self._ids if ids is None else tuple(int(i) for i in ids)
        unknown = [i for i in ids if i not in self._ids]
        if unknown:
            raise InvalidInputError(f"reboot: servo id(s) {unknown} are not on this bus (ids {list(self._ids)})")
        with self._lock:
            self._require_open()
            self._all_torque_off(confirm=False, collect=True)
            before = {sid: self._read(sid, Reg.PRESENT_POSITION, check_alert=False) for sid in ids}
            for sid in ids:
                self._bus.reboot(sid)
            out = {}
            for sid in ids:
                self._wait_back(sid)
                after = signed(self._read(sid, Reg.PRESENT_POSITION, check_alert=False), 4)
                turns = round((after - signed(before[sid], 4)) / TICKS_PER_REV)
                if self._zero is not None and turns:
                    self._zero[self._ids.index(sid)] += turns * TICKS_PER_REV
                out[sid] = self._read(sid, Reg.HARDWARE_ERROR_STATUS, check_alert=False)
            self._torque_on = False
            return out

    def _wait_back(self, sid: int) -> None:
        deadline = time.monotonic() + self.config.reboot_timeout_s
        while True:
            try:
                self._ping(sid)
                return
            except ServoCommunicationError:
                if time.monotonic() > deadline:
                    raise ServoCommunicationError(
                        f"servo {sid} did not answer within {self.config.reboot_timeout_s} s of its reboot",
                        servo_id=sid,
                        register=Reg.MODEL_NUMBER,
                    ) from None
                time.sleep(0.02)

    def _clear_watchdog(self) -> tuple[int, ...]:
        """Write Bus Watchdog 0 on every servo (disarms it, clears an expired one); returns the expired ids."""
        expired = []
        for sid in self._ids:
            if self._read(sid, Reg.BUS_WATCHDOG, check_alert=False) == WATCHDOG_ERROR:
                expired.append(sid)
                log.warning("servo %d: bus watchdog had expired (host silent); clearing it", sid)
            self._write(sid, Reg.BUS_WATCHDOG, 0)
        return tuple(expired)

    def _check_watchdog(self) -> None:
        values = self._bus.sync_read_byte(self._ids, Reg.BUS_WATCHDOG)
        tripped = [sid for sid, v in values.items() if v == WATCHDOG_ERROR]
        if tripped:
            raise ServoCommunicationError(
                f"bus watchdog expired on servo(s) {tripped}: the bus was silent > {self.config.bus_watchdog_ms} ms, "
                f"the servos stopped and lock their goals (torque off and on again re-arms it)",
                servo_id=tripped[0],
                register=Reg.BUS_WATCHDOG,
                code=WATCHDOG_ERROR,
            )

    # ---- low level ----------------------------------------------------------------------
    def _handshake(self) -> None:
        problems: list[tuple[int, str]] = []
        infos: list[ServoInfo] = []
        for sid in self._ids:
            try:
                model = self._ping(sid)
            except ServoCommunicationError as exc:
                what = exc.code if exc.code is None else COMM_RESULTS.get(exc.code, exc.code)
                problems.append((sid, f"no reply ({what})"))
                continue
            if model != MODEL_XM430_W350:
                problems.append((sid, f"model {model}, expected {MODEL_XM430_W350} (XM430-W350)"))
                continue
            infos.append(ServoInfo(sid, model, self._read(sid, Reg.FIRMWARE_VERSION, check_alert=False)))
        if problems:
            raise HandshakeError(
                self._problem_text("servo handshake failed", problems),
                servo_id=problems[0][0],
                register=Reg.MODEL_NUMBER,
                problems=problems,
            )
        self.servo_info = tuple(infos)
        self._handshake_ok = True

    def _check_setup(self) -> tuple[tuple[int, str], ...]:
        want_limit = int(round(self.config.current_limit_ma / MA_PER_CURRENT_UNIT))
        want_delay = self.config.return_delay_us // 2
        problems = []
        for sid in self._ids:
            mode = self._read(sid, Reg.OPERATING_MODE, check_alert=False)
            if mode != MODE_CURRENT_BASED_POSITION:
                problems.append((sid, f"operating mode {mode}, expected {MODE_CURRENT_BASED_POSITION}"))
            limit = self._read(sid, Reg.CURRENT_LIMIT, check_alert=False)
            if abs(limit - want_limit) > 1:
                problems.append((sid, f"current limit {limit} units, expected {want_limit}"))
            delay = self._read(sid, Reg.RETURN_DELAY_TIME, check_alert=False)
            if delay != want_delay:
                problems.append((sid, f"return delay {2 * delay} us, expected {self.config.return_delay_us}"))
            if self._read(sid, Reg.DRIVE_MODE, check_alert=False) & 0x01:
                problems.append((sid, "drive mode reverse bit set (direction belongs in the config)"))
            shutdown = self._read(sid, Reg.SHUTDOWN, check_alert=False)
            if shutdown & SHUTDOWN_REQUIRED != SHUTDOWN_REQUIRED:
                problems.append(
                    (sid, f"shutdown mask 0x{shutdown:02x} lacks overload/overheating (0x{SHUTDOWN_REQUIRED:02x})")
                )
            hw = self._read(sid, Reg.HARDWARE_ERROR_STATUS, check_alert=False)
            if hw:
                problems.append((sid, f"hardware error 0x{hw:02x} latched ({describe_hardware_error(hw)}); reboot"))
        return tuple(problems)

    def _read(self, sid: int, reg: Reg, *, check_alert: bool = True) -> int:
        return self._bus.read(sid, reg, check_alert=check_alert)

    def _write(self, sid: int, reg: Reg, value: int) -> None:
        # a torque-off write must succeed even on a servo with a latched hardware error
        self._bus.write(sid, reg, value, check_alert=reg != Reg.TORQUE_ENABLE or value != 0)

    def _ping(self, sid: int) -> int:
        return self._bus.ping(sid)

    def _require_open(self) -> None:
        if not self._bus.is_open:
            raise DeviceError("servo bus is not open")

    def _require_handshake(self) -> None:
        self._require_open()
        if not self._handshake_ok:
            raise DeviceError("servo handshake has not passed")

    def _require_zero(self) -> np.ndarray:
        if self._zero is None:
            raise DeviceError("cables are not zeroed: run the zeroing procedure or apply a calibration explicitly")
        return self._zero

    @staticmethod
    def _problem_text(head: str, problems: Sequence[tuple[int, str]]) -> str:
        return head + ": " + "; ".join(f"servo {sid}: {text}" for sid, text in problems)
