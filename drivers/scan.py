"""Find the rig: serial ports, Dynamixel servos on each (broadcast ping at the common baud
rates), GRBL boards (banner + settings), and a hardware-file snippet for what was found.

Nothing moves: pings, reads and GRBL's soft reset only (opening a port resets an Uno; a soft
reset drops GRBL's coolant pin, i.e. the pump). Used by ``vertip doctor --scan``.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

from vertip.drivers.dxl_registers import MODEL_XM430_W350

SCAN_BAUDS = (1_000_000, 57_600, 115_200, 2_000_000, 3_000_000, 4_000_000, 9_600)
"""Dynamixel rates tried, most likely first (1 Mbps: this project; 57600: factory default)."""
MODEL_NAMES = {
    MODEL_XM430_W350: "XM430-W350",
    1030: "XM430-W210",
    1060: "XL430-W250",
    1120: "XM540-W270",
    1130: "XM540-W150",
    1200: "XL330-M077",
    1190: "XL330-M288",
    1000: "XH430-W350",
}
GRBL_BAUD = 115_200


@dataclass(frozen=True)
class PortInfo:
    """A serial port: device path, description and hardware id as pyserial reports them."""

    device: str
    description: str = ""
    hwid: str = ""


@dataclass(frozen=True)
class FoundServo:
    """A servo that answered a broadcast ping: id, model number and name, firmware."""

    servo_id: int
    model_number: int
    model: str
    firmware: int


@dataclass(frozen=True)
class DynamixelBus:
    """The servos that answered on ``port`` at ``baud_bps``."""

    port: str
    baud_bps: int
    servos: tuple[FoundServo, ...]


@dataclass(frozen=True)
class GrblBoard:
    """A GRBL board on ``port``: its version banner and ``$$`` settings."""

    port: str
    version: str
    settings: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True)
class ScanReport:
    """What ``scan`` found: ports, servo buses, GRBL boards, and errors met on the way."""

    ports: tuple[PortInfo, ...]
    buses: tuple[DynamixelBus, ...]
    grbl: tuple[GrblBoard, ...]
    errors: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form, with the suggested ``[dynamixel]``/``[slide]`` TOML as ``snippet``."""
        d = asdict(self)
        d["snippet"] = hardware_snippet(self)
        return d


def list_ports(extra: Iterable[str] = ()) -> list[PortInfo]:
    """USB/serial ports pyserial knows, plus ``extra`` paths (ptys, symlinks such as /dev/serial/by-id)."""
    out: list[PortInfo] = []
    try:
        from serial.tools import list_ports as lp

        for p in sorted(lp.comports(), key=lambda p: p.device):
            out.append(PortInfo(p.device, p.description or "", p.hwid or ""))
    except Exception:  # no pyserial tools / no sysfs: just the explicit paths
        pass
    known = {p.device for p in out}
    out += [PortInfo(path, "given on the command line") for path in extra if path not in known]
    return out


def ping_dynamixel(port: str, bauds: Sequence[int] = SCAN_BAUDS, *, sdk: Any = None) -> list[DynamixelBus]:
    """Broadcast ping (Protocol 2.0) at each baud rate (bps); one ``DynamixelBus`` per rate that
    answered. ``sdk`` replaces the ``dynamixel_sdk`` module (tests)."""
    if sdk is None:
        import dynamixel_sdk

        sdk = dynamixel_sdk
    found = []
    for baud in bauds:
        ph = sdk.PortHandler(port)
        try:
            if not (ph.openPort() and ph.setBaudRate(baud)):
                continue
            replies, _ = sdk.PacketHandler(2.0).broadcastPing(ph)
        except Exception:
            continue
        finally:
            try:
                ph.closePort()
            except Exception:
                pass
        if replies:
            servos = tuple(
                FoundServo(int(i), int(m), MODEL_NAMES.get(int(m), f"model {m}"), int(fw))
                for i, (m, fw) in sorted(replies.items())
            )
            found.append(DynamixelBus(port, int(baud), servos))
    return found


def identify_grbl(port: str, *, timeout_s: float = 3.0) -> GrblBoard | None:
    """Open at 115200, wait for the banner (soft reset, retried), read ``$$``; None if not GRBL."""
    from vertip.drivers.grbl_link import GrblLink
    from vertip.drivers.hwconfig import SlideConfig

    link = GrblLink(
        SlideConfig(
            port=port,
            baud_bps=GRBL_BAUD,
            banner_timeout_s=timeout_s,
            reset_retry_s=0.6,
            command_timeout_s=1.0,
            status_timeout_s=1.0,
        )
    )
    try:
        link.open()
    except Exception:
        return None
    try:
        return GrblBoard(port, link.version or "unknown", dict(link.settings))
    finally:
        link.close()


def scan(
    extra_ports: Sequence[str] = (),
    *,
    bauds: Sequence[int] = SCAN_BAUDS,
    grbl_timeout_s: float = 3.0,
    only_extra: bool | None = None,
) -> ScanReport:
    """Probe each port: Dynamixel first (harmless bytes for an Uno), then GRBL if no servo answered.
    With ``extra_ports`` given only those are probed (``only_extra``); every port is still listed."""
    ports = list_ports(extra_ports)
    only = bool(extra_ports) if only_extra is None else only_extra
    buses, boards, errors = [], [], []
    for p in ports:
        if only and p.device not in extra_ports:
            continue
        try:
            found = ping_dynamixel(p.device, bauds)
        except Exception as exc:
            errors.append(f"{p.device}: dynamixel scan failed: {exc}")
            found = []
        buses += found
        if found:
            continue
        board = identify_grbl(p.device, timeout_s=grbl_timeout_s)
        if board is not None:
            boards.append(board)
    return ScanReport(tuple(ports), tuple(buses), tuple(boards), tuple(errors))


def hardware_snippet(report: ScanReport) -> str:
    """TOML for ``--hardware`` from what the scan found; geometry-dependent values are marked."""
    lines = ["# generated by `vertip doctor --scan`: check every value marked CHECK"]
    xm = [b for b in report.buses if any(s.model_number == MODEL_XM430_W350 for s in b.servos)]
    if xm:
        bus = max(xm, key=lambda b: len(b.servos))
        lines += [
            "[dynamixel]",
            f'port = "{bus.port}"',
            f"baud_bps = {bus.baud_bps}",
            "current_limit_ma = 1000.0",
            "return_delay_us = 0",
            "bus_watchdog_ms = 200",
            "",
        ]
        for i, s in enumerate(bus.servos):
            lines += [
                "[[dynamixel.cables]]",
                f"servo_id = {s.servo_id}            # {s.model}, firmware {s.firmware}",
                "spool_radius_mm = 10.0     # CHECK: measured spool radius",
                f"direction = {1 if i < 3 else -1}              # CHECK: +1 if positive ticks release the cable",
                "pretension_offset_mm = 0.2",
                "tension_limit_ma = 400.0",
                "",
            ]
        if len(bus.servos) != 6:
            lines.insert(1, f"# CHECK: {len(bus.servos)} servos found, the robot has 6 cables")
    else:
        lines.append("# no XM430-W350 servos found: check power (12 V), the U2D2 and the cable daisy chain")
    if report.grbl:
        g = report.grbl[0]
        settings = g.settings
        lines += [
            "[slide]",
            f'port = "{g.port}"            # GRBL {g.version}',
            f"steps_per_mm = {settings.get(102, 800.0)}       # from $102",
            "travel_mm = [0.0, 80.0]       # CHECK",
            "h_direction = -1",
            "",
        ]
        if settings.get(22) != 1 or settings.get(20) != 1:
            lines.append(
                "# GRBL homing ($22) or soft limits ($20) off: `vertip doctor` will say; "
                "GrblSlide.configure() sets them"
            )
    else:
        lines.append("# no GRBL board found: check the Uno's USB cable (it prints a 'Grbl 1.1h' banner at 115200)")
    lines += ["[camera]", 'kind = "realsense"           # or "virtual" / "absent" without a D435']
    return "\n".join(lines) + "\n"
