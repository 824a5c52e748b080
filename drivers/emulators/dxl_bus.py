"""Dynamixel Protocol 2.0 bus of XM430-W350 servos on a pseudo-terminal.

Implements ping, read, write, sync read, sync write, reboot, CRC-16 and byte stuffing over
the XM430 control table, with a first-order motion model in which a cable tension spring
(a "wall" past the slack point) loads the motor and Goal Current caps the current (mode 5):
pulling into the wall stops where the spring force equals Goal Current.

Faults on demand: ``silence`` (no reply), ``corrupt_replies`` (bad CRC), ``inject_hardware_error``
(overload/overheating: alert bit + torque off), ``vanish`` (servo leaves the bus), ``jam``
(motor blocked: current saturates at Goal Current), ``disconnect`` (port disappears).

Bus Watchdog (98) as the XM430 e-manual describes it: with torque on and 98 = 1..127 (x 20 ms),
a servo that receives no instruction packet addressed to it (its id, broadcast, or a sync
packet listing it) for longer stops (Goal Position := Present Position), 98 reads -1 (0xFF)
and the goal registers (100, 102, 104, 116) refuse writes with a data range error until 98
is written 0. Torque stays on: the e-manual documents a stop, not a torque release.
"""

from __future__ import annotations

import math
import struct
import threading
from dataclasses import dataclass

from .pty_device import PtyDevice

MODEL_XM430_W350 = 1020
TICKS_PER_REV = 4096
RPM_PER_VEL_UNIT = 0.229

INST_PING, INST_READ, INST_WRITE, INST_REBOOT = 0x01, 0x02, 0x03, 0x08
INST_STATUS, INST_SYNC_READ, INST_SYNC_WRITE = 0x55, 0x82, 0x83
BROADCAST = 0xFE
ERR_CRC, ERR_INSTRUCTION, ERR_DATA_RANGE, ERR_DATA_LIMIT, ERR_ACCESS = 3, 2, 4, 6, 7
WATCHDOG_UNIT_S = 0.020
WATCHDOG_ERROR = 0xFF
_GOAL_ADDRS = set(range(100, 108)) | set(range(116, 120))
ALERT = 0x80

# addr: (size, default); EEPROM below 64; read-only set below.
_TABLE = {
    0: (2, MODEL_XM430_W350),
    2: (4, 0),
    6: (1, 48),
    7: (1, 1),
    8: (1, 1),
    9: (1, 250),
    10: (1, 0),
    11: (1, 3),
    12: (1, 255),
    13: (1, 2),
    20: (4, 0),
    24: (4, 10),
    31: (1, 80),
    32: (2, 160),
    34: (2, 95),
    36: (2, 885),
    38: (2, 1193),
    44: (4, 200),
    48: (4, 4095),
    52: (4, 0),
    63: (1, 52),
    64: (1, 0),
    65: (1, 0),
    68: (1, 2),
    69: (1, 0),
    70: (1, 0),
    76: (2, 1920),
    78: (2, 100),
    80: (2, 0),
    82: (2, 0),
    84: (2, 800),
    88: (2, 0),
    90: (2, 0),
    98: (1, 0),
    100: (2, 885),
    102: (2, 1193),
    104: (4, 0),
    108: (4, 0),
    112: (4, 0),
    116: (4, 0),
    120: (2, 0),
    122: (1, 0),
    123: (1, 0),
    124: (2, 0),
    126: (2, 0),
    128: (4, 0),
    132: (4, 0),
    136: (4, 0),
    140: (4, 0),
    144: (2, 120),
    146: (1, 35),
}
_READ_ONLY = set(range(7)) | {69, 70} | set(range(120, 148))
_CRC_TABLE: list[int] = []


def _crc_table() -> list[int]:
    if not _CRC_TABLE:
        for i in range(256):
            crc = i << 8
            for _ in range(8):
                crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
            _CRC_TABLE.append(crc & 0xFFFF)
    return _CRC_TABLE


def crc16(data: bytes | bytearray) -> int:
    """Protocol 2.0 CRC-16 (polynomial 0x8005, MSB first, init 0)."""
    table = _crc_table()
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ table[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD inside instruction/params (header excluded)."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Remove Protocol 2.0 byte stuffing (0xFF 0xFF 0xFD 0xFD -> 0xFF 0xFF 0xFD) from a packet body."""
    out = bytearray()
    i = 0
    while i < len(body):
        out.append(body[i])
        if (
            body[i] == 0xFD
            and len(out) >= 3
            and out[-3] == 0xFF
            and out[-2] == 0xFF
            and i + 1 < len(body)
            and body[i + 1] == 0xFD
        ):
            i += 1
        i += 1
    return bytes(out)


def make_packet(dxl_id: int, instruction: int, params: bytes, *, error: int | None = None) -> bytes:
    """A complete Protocol 2.0 packet (header, id, length, instruction, stuffed params, CRC);
    ``error`` makes it a status packet.
    """
    payload = bytes([instruction]) + (bytes([error]) if error is not None else b"") + params
    stuffed = stuff(payload)
    length = len(stuffed) + 2
    head = bytes([0xFF, 0xFF, 0xFD, 0x00, dxl_id, length & 0xFF, length >> 8])
    pkt = head + stuffed
    crc = crc16(pkt)
    return pkt + bytes([crc & 0xFF, crc >> 8])


@dataclass
class ServoModel:
    """One XM430 with a cable on its spool. Positions in ticks, current in register units."""

    servo_id: int
    position_ticks: float = 0.0
    taut_ticks: float | None = None
    """Where the cable's slack ends (None: no load). Pulling past it stretches a spring."""
    pull_sign: int = -1
    """Tick direction that pulls the cable in (= -direction in the hardware config)."""
    stiffness_units_per_tick: float = 0.5
    time_constant_s: float = 0.02
    max_speed_ticks_s: float = 3000.0
    model_number: int = MODEL_XM430_W350
    firmware: int = 48

    def __post_init__(self) -> None:
        self.table = bytearray(256)
        for addr, (size, value) in _TABLE.items():
            self._put(addr, size, value)
        self._put(0, 2, self.model_number)
        self._put(6, 1, self.firmware)
        self._put(7, 1, self.servo_id)
        self.velocity_ticks_s = 0.0
        self.current_units = 0.0
        self.silent = False
        self.vanished = False
        self.jammed = False
        self.last_instruction_s: float | None = None
        self.watchdog_trips = 0
        self.present_override: dict[int, tuple[int, int]] = {}
        """addr -> (size, value) forced into the present-value registers (wire-format tests)."""
        self._sync_present()

    # raw table access
    def _put(self, addr: int, size: int, value: int) -> None:
        fmt = {1: "<B", 2: "<H", 4: "<I"}[size]
        self.table[addr : addr + size] = struct.pack(fmt, int(value) & ((1 << (8 * size)) - 1))

    def get(self, addr: int, size: int, signed: bool = False) -> int:
        """Control-table value at ``addr`` (``size`` bytes, little-endian; ``signed`` as two's complement)."""
        fmt = {1: "<b", 2: "<h", 4: "<i"}[size] if signed else {1: "<B", 2: "<H", 4: "<I"}[size]
        return int(struct.unpack(fmt, bytes(self.table[addr : addr + size]))[0])

    @property
    def torque_on(self) -> bool:
        """Torque Enable (64) is 1."""
        return self.table[64] == 1

    @property
    def hardware_error(self) -> int:
        """Hardware Error Status (70) bits."""
        return self.table[70]

    def status_error(self) -> int:
        """The error byte of this servo's status packets: the alert bit while a hardware error is latched."""
        return ALERT if self.table[70] else 0

    def _sync_present(self) -> None:
        self._put(126, 2, int(round(self.current_units)))
        vel_units = self.velocity_ticks_s * 60.0 / TICKS_PER_REV / RPM_PER_VEL_UNIT
        self._put(128, 4, int(round(vel_units)))
        self._put(132, 4, int(round(self.position_ticks)))
        self._put(140, 4, int(round(self.position_ticks)))
        self._put(122, 1, 1 if abs(self.velocity_ticks_s) > 1.0 else 0)
        for addr, (size, value) in getattr(self, "present_override", {}).items():
            self._put(addr, size, value)

    def write(self, addr: int, data: bytes) -> int:
        """Apply a write; returns the status error code (0 = ok)."""
        end = addr + len(data)
        if end > 148 or any(a in _READ_ONLY for a in range(addr, end)):
            return ERR_ACCESS
        if addr < 64 and self.torque_on:
            return ERR_ACCESS  # EEPROM is locked while torque is on
        if self.table[98] == WATCHDOG_ERROR and any(a in _GOAL_ADDRS for a in range(addr, end)):
            return ERR_DATA_RANGE  # goals are read-only after a bus watchdog error
        new = bytearray(self.table)
        new[addr:end] = data
        limit = struct.unpack("<H", new[38:40])[0]
        if addr <= 102 < end or addr <= 103 < end:
            if struct.unpack("<H", new[102:104])[0] > limit:
                return ERR_DATA_LIMIT
        if addr <= 116 < end:
            goal = struct.unpack("<i", new[116:120])[0]
            if new[11] in (4, 5) and abs(goal) > 1_048_575:
                return ERR_DATA_LIMIT
            if new[11] == 3 and not (struct.unpack("<i", new[52:56])[0] <= goal <= struct.unpack("<i", new[48:52])[0]):
                return ERR_DATA_LIMIT
        if addr <= 64 < end and new[64] == 1 and self.table[70]:
            return ERR_ACCESS  # torque cannot be enabled while a hardware error is latched
        self.table[:] = new
        return 0

    def watchdog(self, now_s: float) -> None:
        """Trip the Bus Watchdog if armed, torque on, and no instruction for longer than 98 x 20 ms."""
        period = self.table[98]
        if not self.torque_on or not 1 <= period <= 127:
            return
        if self.last_instruction_s is None:
            self.last_instruction_s = now_s
        elif now_s - self.last_instruction_s > period * WATCHDOG_UNIT_S:
            self.table[98] = WATCHDOG_ERROR
            self._put(116, 4, int(round(self.position_ticks)))  # stop where it is
            self.watchdog_trips += 1

    def reboot(self) -> None:
        """Reboot / power cycle: RAM to defaults, hardware error cleared, turn count lost."""
        eeprom = bytes(self.table[:64])
        self.__post_init__()
        self.table[:64] = eeprom
        self.position_ticks = float(int(round(self.position_ticks)) % TICKS_PER_REV)
        self._put(116, 4, int(self.position_ticks))
        self._sync_present()

    def step(self, dt_s: float) -> None:
        """Advance by ``dt_s`` seconds: with torque on in modes 3-5 the position moves toward Goal
        Position (first order, capped by the profile velocity); past the taut point the cable
        spring limits the pull to what the current limit holds; a jammed servo stalls at its cap.
        """
        mode = self.table[11]
        if not self.torque_on or mode not in (3, 4, 5) or dt_s <= 0:
            self.velocity_ticks_s = 0.0
            self.current_units = self._load(self.position_ticks) * self.pull_sign
            self._sync_present()
            return
        cap = min(self.get(102, 2), self.get(38, 2)) if mode == 5 else self.get(38, 2)
        goal = float(self.get(116, 4, signed=True))
        err = goal - self.position_ticks
        vmax = self.max_speed_ticks_s
        pv = self.get(112, 4)
        if pv:
            vmax = min(vmax, pv * RPM_PER_VEL_UNIT * TICKS_PER_REV / 60.0)
        v_des = max(-vmax, min(vmax, err / self.time_constant_s))
        new = self.position_ticks + v_des * dt_s
        if (goal - new) * err < 0:
            new = goal
        if self.jammed:
            new = self.position_ticks
            drive = cap if abs(err) > 2 else abs(err) / 2 * cap
            current = math.copysign(drive, err) if err else 0.0
        else:
            if self.taut_ticks is not None and self.stiffness_units_per_tick > 0:
                # furthest pull the capped current can hold against the cable spring
                eq = self.taut_ticks + self.pull_sign * cap / self.stiffness_units_per_tick
                if (new - eq) * self.pull_sign > 0:
                    new = eq
            current = self.pull_sign * min(cap, self._load(new))
        self.velocity_ticks_s = (new - self.position_ticks) / dt_s
        self.position_ticks = new
        self.current_units = current
        self._sync_present()

    def _load(self, pos: float) -> float:
        if self.taut_ticks is None:
            return 0.0
        return self.stiffness_units_per_tick * max(0.0, (pos - self.taut_ticks) * self.pull_sign)


class DynamixelBusEmulator(PtyDevice):
    """A Protocol 2.0 bus with servos ``ServoModel``; open ``emulator.port`` with the SDK.

    ``configured=True`` presets the EEPROM as ``DynamixelCables.configure`` would (mode 5,
    return delay 0, current limit); ``False`` leaves factory defaults.
    """

    def __init__(
        self,
        servos: list[ServoModel] | tuple[int, ...],
        *,
        configured: bool = True,
        current_limit_units: int = 372,
        return_delay_units: int = 0,
        baud_bps: int | None = None,
    ) -> None:
        super().__init__("dxl-bus-emulator", baud_bps=baud_bps)
        models = [s if isinstance(s, ServoModel) else ServoModel(servo_id=int(s)) for s in servos]
        self.servos: dict[int, ServoModel] = {m.servo_id: m for m in models}
        if configured:
            for m in models:
                m.table[11] = 5
                m.table[9] = return_delay_units
                m._put(38, 2, current_limit_units)
                m._put(102, 2, current_limit_units)
        self.lock = threading.RLock()
        self.events: list[tuple[str, int, int | None, bytes]] = []
        """(instruction, servo_id, address, data) for every write/reboot the bus applied, in order."""
        self._buf = bytearray()
        self._corrupt = 0
        self._silent_all = False
        self._last_s: float | None = None

    # ---- faults ---------------------------------------------------------------------------
    def silence(self, on: bool = True, servo_id: int | None = None) -> None:
        """No reply from one servo (or from all): the request is still executed."""
        with self.lock:
            if servo_id is None:
                self._silent_all = on
            else:
                self.servos[servo_id].silent = on

    def corrupt_replies(self, count: int = 1_000_000) -> None:
        """The next ``count`` status packets carry a wrong CRC."""
        with self.lock:
            self._corrupt = count

    def inject_hardware_error(self, servo_id: int, bits: int) -> None:
        """Latch Hardware Error Status bits (0x20 overload, 0x04 overheating); torque drops."""
        with self.lock:
            s = self.servos[servo_id]
            s.table[70] |= bits
            if bits & 0x04:
                s.table[146] = 82
            if bits & s.table[63]:
                s.table[64] = 0

    def vanish(self, servo_id: int) -> None:
        """The servo leaves the bus (cable cut, power lost): it neither acts nor replies."""
        with self.lock:
            self.servos[servo_id].vanished = True

    def jam(self, servo_id: int, on: bool = True) -> None:
        """Servo ``servo_id`` stops following its goal (``on``) or moves again."""
        with self.lock:
            self.servos[servo_id].jammed = on

    def power_cycle(self) -> None:
        """Every servo reboots (torque off, hardware errors cleared, multi-turn count lost)."""
        with self.lock:
            for s in self.servos.values():
                s.reboot()

    def servo(self, servo_id: int) -> ServoModel:
        """The model of servo ``servo_id`` (tests read and change its state)."""
        return self.servos[servo_id]

    # ---- wire ---------------------------------------------------------------------------
    def on_idle(self, now_s: float) -> None:
        """Advance every present servo to ``now_s`` (monotonic seconds): watchdog and motion."""
        with self.lock:
            dt = 0.0 if self._last_s is None else min(now_s - self._last_s, 0.05)
            self._last_s = now_s
            for s in self.servos.values():
                if not s.vanished:
                    s.watchdog(now_s)
                    s.step(dt)

    def on_bytes(self, data: bytes, now_s: float) -> None:
        """Bytes from the driver: parse complete packets and answer each as an XM430 would."""
        self.on_idle(now_s)
        self._now_s = now_s
        self._buf.extend(data)
        while True:
            i = self._buf.find(b"\xff\xff\xfd\x00")
            if i < 0:
                del self._buf[:-3]
                return
            del self._buf[:i]
            if len(self._buf) < 7:
                return
            total = 7 + (self._buf[5] | self._buf[6] << 8)
            if total > 1024:
                del self._buf[:4]
                continue
            if len(self._buf) < total:
                return
            pkt = bytes(self._buf[:total])
            del self._buf[:total]
            self._handle(pkt)

    def _reply(self, servo: ServoModel, params: bytes = b"", error: int = 0) -> bytes:
        if servo.silent or servo.vanished or self._silent_all:
            return b""
        pkt = bytearray(make_packet(servo.servo_id, INST_STATUS, params, error=error | servo.status_error()))
        if self._corrupt > 0:
            self._corrupt -= 1
            pkt[-1] ^= 0xFF
        return bytes(pkt)

    def _present(self, dxl_id: int) -> ServoModel | None:
        s = self.servos.get(dxl_id)
        return None if s is None or s.vanished else s

    def _handle(self, pkt: bytes) -> None:
        dxl_id = pkt[4]
        crc_ok = crc16(pkt[:-2]) == (pkt[-2] | pkt[-1] << 8)
        body = unstuff(pkt[7:-2]) if crc_ok else b""
        out = bytearray()
        with self.lock:
            if not crc_ok:
                s = self._present(dxl_id)
                if s is not None:
                    out += self._reply(s, error=ERR_CRC)
                self.send(bytes(out))
                return
            inst, params = body[0], body[1:]
            self._touch(dxl_id, inst, params)
            targets = (
                list(self.servos.values())
                if dxl_id == BROADCAST
                else [s for s in (self._present(dxl_id),) if s is not None]
            )
            targets = [s for s in targets if not s.vanished]
            if inst == INST_PING:
                for s in sorted(targets, key=lambda m: m.servo_id):
                    out += self._reply(s, struct.pack("<HB", s.get(0, 2), s.get(6, 1)))
            elif inst == INST_READ and dxl_id != BROADCAST:
                addr, length = struct.unpack("<HH", params[:4])
                for s in targets:
                    if addr + length > 256:
                        out += self._reply(s, error=ERR_ACCESS)
                    else:
                        out += self._reply(s, bytes(s.table[addr : addr + length]))
            elif inst == INST_WRITE:
                addr = params[0] | params[1] << 8
                for s in targets:
                    err = s.write(addr, params[2:])
                    if err == 0:
                        self.events.append(("write", s.servo_id, addr, bytes(params[2:])))
                    if dxl_id != BROADCAST:
                        out += self._reply(s, error=err)
            elif inst == INST_REBOOT:
                for s in targets:
                    if dxl_id != BROADCAST:
                        out += self._reply(s)
                    s.reboot()
                    self.events.append(("reboot", s.servo_id, None, b""))
            elif inst == INST_SYNC_READ and dxl_id == BROADCAST:
                addr, length = struct.unpack("<HH", params[:4])
                for sid in params[4:]:
                    s = self._present(sid)
                    if s is not None:
                        out += self._reply(s, bytes(s.table[addr : addr + length]))
            elif inst == INST_SYNC_WRITE and dxl_id == BROADCAST:
                addr, length = struct.unpack("<HH", params[:4])
                blob = params[4:]
                for k in range(0, len(blob) - length, length + 1):
                    s = self._present(blob[k])
                    if s is not None and s.write(addr, blob[k + 1 : k + 1 + length]) == 0:
                        self.events.append(("sync_write", s.servo_id, addr, bytes(blob[k + 1 : k + 1 + length])))
            elif dxl_id != BROADCAST:
                for s in targets:
                    out += self._reply(s, error=ERR_INSTRUCTION)
        if out:
            self.send(bytes(out))

    def _touch(self, dxl_id: int, inst: int, params: bytes) -> None:
        """An instruction packet reached these servos: their bus watchdogs restart."""
        now = getattr(self, "_now_s", None)
        if dxl_id == BROADCAST and inst == INST_SYNC_READ:
            ids = list(params[4:])
        elif dxl_id == BROADCAST and inst == INST_SYNC_WRITE:
            length = struct.unpack("<H", params[2:4])[0]
            ids = list(params[4 :: length + 1])
        elif dxl_id == BROADCAST:
            ids = list(self.servos)
        else:
            ids = [dxl_id]
        for sid in ids:
            s = self.servos.get(sid)
            if s is not None and not s.vanished:
                s.last_instruction_s = now

    def torque_writes(self) -> list[tuple[int, int]]:
        """(servo_id, value) of every Torque Enable write, in order."""
        with self.lock:
            return [(e[1], e[3][0]) for e in self.events if e[0] in ("write", "sync_write") and e[2] == 64]


if __name__ == "__main__":  # python -m vertip.drivers.emulators.dxl_bus: see emulators/process.py
    import sys

    from vertip.drivers.emulators.process import main

    sys.exit(main("dxl"))
