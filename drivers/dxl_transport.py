"""Reliable register access on one Protocol 2.0 bus over dynamixel-sdk.

Every transaction gets ``retries`` extra attempts; timeouts, corrupt replies and tx failures
are counted in ``stats``; the final failure is a ``ServoCommunicationError`` carrying servo id,
register and the SDK result code. A status error (access, data limit, ...) is a
``ServoDeviceError``; the alert bit (0x80) triggers a read of Hardware Error Status (70) and a
``ServoHardwareError``. A vanished port marks the transport ``broken``: later calls fail at once.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from typing import Any

from vertip.core.errors import DeviceError
from vertip.drivers.dxl_registers import (
    BROADCAST_ID,
    COMM_RESULTS,
    SIZE,
    STATE_LENGTH,
    STATE_START,
    STATUS_ALERT_BIT,
    STATUS_ERRORS,
    Reg,
    ServoCommunicationError,
    ServoDeviceError,
    ServoHardwareError,
    describe_hardware_error,
)


class DxlTransport:
    """One Protocol 2.0 bus (a serial port at ``baud_bps``) with bounded retries per transaction.

    ``stats`` counts retries, timeouts, corrupt replies and tx failures since construction.
    Register values are raw device units (ticks, mA steps, ...; see ``dxl_registers``).
    """

    def __init__(self, port_name: str, baud_bps: int, *, retries: int, latency_timer_ms: int) -> None:
        self.port_name = port_name
        self.baud_bps = baud_bps
        self.retries = retries
        self.latency_timer_ms = latency_timer_ms
        self.broken: Exception | None = None
        self.stats = {"retries": 0, "timeouts": 0, "corrupt": 0, "tx_failures": 0}
        # dynamixel_sdk objects (the SDK is untyped): PortHandler, PacketHandler, the module
        self.port: Any = None
        self.ph: Any = None
        self._sdk: Any = None

    @property
    def is_open(self) -> bool:
        """True between a successful ``open`` and ``close``."""
        return self.port is not None

    def open(self, sdk: Any, ids: Sequence[int]) -> None:
        """Open the port through ``sdk`` (the ``dynamixel_sdk`` module or a fake of it) and
        prepare the sync write of goals and the sync read of the state block for ``ids``."""
        # module-level in the SDK: the packet timeout is about 2 x this + 2 ms
        sdk.port_handler.LATENCY_TIMER = self.latency_timer_ms
        port = sdk.PortHandler(self.port_name)
        try:
            ok = port.openPort() and port.setBaudRate(self.baud_bps)
        except Exception as exc:  # serial.SerialException, OSError
            raise ServoCommunicationError(f"cannot open servo port {self.port_name}: {exc}") from None
        if not ok:
            raise ServoCommunicationError(f"cannot open servo port {self.port_name} at {self.baud_bps} bps")
        self.port, self.ph, self.broken, self._sdk = port, sdk.PacketHandler(2.0), None, sdk
        self._sync_write = sdk.GroupSyncWrite(port, self.ph, Reg.GOAL_POSITION, 4)
        self._sync_read = sdk.GroupSyncRead(port, self.ph, STATE_START, STATE_LENGTH)
        for sid in ids:
            self._sync_read.addParam(sid)

    def close(self) -> None:
        """Close the port (idempotent; a failing close is ignored: the port is gone either way)."""
        port, self.port = self.port, None
        if port is not None:
            try:
                port.closePort()
            except Exception:
                pass

    # ---- transactions -------------------------------------------------------------------
    def ping(self, sid: int) -> int:
        """Model number of servo ``sid``; raises ``ServoCommunicationError`` after the retries."""
        result = 0
        for _attempt in range(self.retries + 1):
            model, result, _ = self._guard(lambda: self.ph.ping(self.port, sid), sid, Reg.MODEL_NUMBER)
            if result == 0:
                return int(model)
            self._count(result)
        raise ServoCommunicationError(
            f"servo {sid}: no ping reply", servo_id=sid, register=Reg.MODEL_NUMBER, code=result
        )

    def read(self, sid: int, reg: Reg, *, check_alert: bool = True) -> int:
        """Read register ``reg`` of servo ``sid`` (raw unsigned value); status errors raise."""
        size = SIZE[reg]
        fn = {1: self.ph.read1ByteTxRx, 2: self.ph.read2ByteTxRx, 4: self.ph.read4ByteTxRx}[size]
        value, err = self._transact(lambda: fn(self.port, sid, reg), sid, reg, returns_value=True)
        self._check_status(sid, reg, err, check_alert)
        return int(value)

    def write(self, sid: int, reg: Reg, value: int, *, check_alert: bool = True) -> None:
        """Write ``value`` (raw, masked to the register's size) to ``reg`` of servo ``sid``."""
        size = SIZE[reg]
        fn = {1: self.ph.write1ByteTxRx, 2: self.ph.write2ByteTxRx, 4: self.ph.write4ByteTxRx}[size]
        _, err = self._transact(lambda: fn(self.port, sid, reg, int(value) & ((1 << (8 * size)) - 1)), sid, reg)
        self._check_status(sid, reg, err, check_alert)

    def broadcast_write1(self, reg: Reg, value: int) -> None:
        """No status reply exists for broadcasts: best effort, never raises for a missing servo."""
        self._guard(lambda: self.ph.write1ByteTxOnly(self.port, BROADCAST_ID, reg, value), None, reg)

    def sync_write_goals(self, ids: Sequence[int], ticks: Sequence[int]) -> None:
        """One sync write of Goal Position (ticks) to ``ids``; retried, then a typed error."""
        gsw = self._sync_write
        gsw.clearParam()
        for sid, v in zip(ids, ticks, strict=True):
            gsw.addParam(sid, list(int(v & 0xFFFFFFFF).to_bytes(4, "little")))
        result = 0
        for _attempt in range(self.retries + 1):
            result = self._guard(gsw.txPacket, None, Reg.GOAL_POSITION)
            if result == 0:
                return
            self.stats["tx_failures"] += 1
        raise ServoCommunicationError(
            f"goal sync write failed: {COMM_RESULTS.get(result, result)}", register=Reg.GOAL_POSITION, code=result
        )

    def sync_read_state(self, ids: Sequence[int]) -> tuple[dict[int, bytes], dict[int, int]]:
        """One sync read of 126..146; returns data and status error byte per id.

        GroupSyncRead drops the status error byte, so its instruction is sent with the
        group's ``txPacket`` and each reply collected with ``readRx`` (same SDK code path).
        """
        result, failed = 0, None
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
            result = self._guard(self._sync_read.txPacket, None, STATE_START)
            if result != 0:
                self.stats["tx_failures"] += 1
                continue
            data: dict[int, bytes] = {}
            errors: dict[int, int] = {}
            for sid in ids:
                d, result, err = self._guard(
                    functools.partial(self.ph.readRx, self.port, sid, STATE_LENGTH), sid, STATE_START
                )
                if result != 0 or len(d) != STATE_LENGTH:
                    failed = sid
                    self._count(result)
                    break
                data[sid], errors[sid] = bytes(d), int(err)
            else:
                return data, errors
        raise ServoCommunicationError(
            f"sync read of servo {failed} failed after {self.retries + 1} attempts: {COMM_RESULTS.get(result, result)}",
            servo_id=failed,
            register=STATE_START,
            code=result,
        )

    def sync_read_byte(self, ids: Sequence[int], reg: Reg) -> dict[int, int]:
        """One sync read of a 1-byte register (Bus Watchdog...); bounded retries like the state read."""
        group = self._sdk.GroupSyncRead(self.port, self.ph, reg, 1)
        for sid in ids:
            group.addParam(sid)
        result, failed = 0, None
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
            result = self._guard(group.txRxPacket, None, reg)
            if result == 0:
                failed = next((sid for sid in ids if not group.isAvailable(sid, reg, 1)), None)
                if failed is None:
                    return {sid: int(group.getData(sid, reg, 1)) for sid in ids}
            self._count(result)
        raise ServoCommunicationError(
            f"sync read of {reg.name} failed: {COMM_RESULTS.get(result, result)}",
            servo_id=failed,
            register=reg,
            code=result,
        )

    def reboot(self, sid: int) -> None:
        """Reboot servo ``sid`` (clears a latched hardware error; torque is off afterwards)."""
        result, _ = self._guard(lambda: self.ph.reboot(self.port, sid), sid, None)
        if result != 0:
            raise ServoCommunicationError(
                f"reboot of servo {sid} failed: {COMM_RESULTS.get(result, result)}", servo_id=sid, code=result
            )

    # ---- internals ----------------------------------------------------------------------
    def _transact(self, call: Callable[[], Any], sid: int, reg: Reg, returns_value: bool = False) -> tuple[Any, int]:
        result = 0
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
            out = self._guard(call, sid, reg)
            value: Any = None
            if returns_value:
                value, result, err = out
            else:
                result, err = out
            if result == 0:
                return value, int(err)
            self._count(result)
        raise ServoCommunicationError(
            f"servo {sid} register {reg.name}({int(reg)}): {COMM_RESULTS.get(result, result)} after "
            f"{self.retries + 1} attempts",
            servo_id=sid,
            register=reg,
            code=result,
        )

    def _check_status(self, sid: int, reg: Reg, err: int, check_alert: bool) -> None:
        if err & 0x7F:
            raise ServoDeviceError(
                f"servo {sid} register {reg.name}({int(reg)}): {STATUS_ERRORS.get(err & 0x7F, err & 0x7F)}",
                servo_id=sid,
                register=reg,
                code=err & 0x7F,
            )
        if check_alert and err & STATUS_ALERT_BIT:
            bits = self.read(sid, Reg.HARDWARE_ERROR_STATUS, check_alert=False)
            raise ServoHardwareError(
                f"servo {sid}: hardware error 0x{bits:02x} ({describe_hardware_error(bits)})",
                servo_id=sid,
                register=Reg.HARDWARE_ERROR_STATUS,
                code=bits,
                problems=((sid, describe_hardware_error(bits)),),
            )

    def _guard(self, call: Callable[[], Any], sid: int | None, reg: Reg | None) -> Any:
        """Run one SDK call; a vanished port becomes a typed error (no retry can help)."""
        if self.port is None:
            raise DeviceError("servo bus is not open")
        if self.broken is not None:
            raise ServoCommunicationError(
                f"servo port {self.port_name} is gone: {self.broken}", servo_id=sid, register=reg
            )
        try:
            return call()
        except Exception as exc:  # serial.SerialException / OSError from a vanished device
            self.broken = exc
            raise ServoCommunicationError(
                f"servo port {self.port_name} failed: {exc}", servo_id=sid, register=reg
            ) from None
        finally:
            if self.port is not None:
                self.port.is_using = False  # an exception inside the SDK leaves it set

    def _count(self, result: int) -> None:
        key = {-3001: "timeouts", -3002: "corrupt"}.get(result, "tx_failures")
        self.stats[key] += 1
