"""DynamixelCables over the unmodified dynamixel-sdk against the Protocol 2.0 pty emulator."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import CommunicationError, DeviceError, InvalidInputError
from vertip.drivers.dxl_registers import (
    HandshakeError,
    HardwareErrorBit,
    Reg,
    ServoCommunicationError,
    ServoDeviceError,
    ServoHardwareError,
    SetupError,
)
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.emulators.dxl_bus import DynamixelBusEmulator, ServoModel, crc16, make_packet, stuff, unstuff
from vertip.drivers.emulators.rig import bus_emulator_for
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
from vertip.drivers.interfaces import CableActuators

FAULT_BOUND_S = 4.0  # generous: timeouts are ~0.12 s x 4 attempts; loaded CI machines are slow


@pytest.fixture
def dxl_cfg():
    cfg = load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY).dynamixel
    # the emulator shares this process's CPU and GIL: allow for scheduling on a loaded machine
    return dataclasses.replace(cfg, sdk_latency_timer_ms=60, retries=3)


@pytest.fixture
def emu(dxl_cfg):
    e = bus_emulator_for(dxl_cfg, taut_mm=1.5, time_constant_s=0.005).start()
    yield e
    e.stop()


def _bus(dxl_cfg, emu) -> DynamixelCables:
    return DynamixelCables(dataclasses.replace(dxl_cfg, port=emu.port), DEFAULT_GEOMETRY)


def _settle(bus, q, timeout_s=5.0):
    """Tick until the servos stop moving (10 still ticks in a row), bounded by ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    still, last = 0, None
    while still < 10:
        sent = bus.write_displacements(q)
        r = bus.read()
        if last is not None and np.all(np.abs(r.position_mm - last) < 1e-3):
            still += 1
        else:
            still = 0
        last = r.position_mm
        assert time.monotonic() < deadline, "servos never settled"
        time.sleep(0.002)
    return sent, r


def test_protocol_crc_and_stuffing_match_the_sdk():
    import dynamixel_sdk

    ph = dynamixel_sdk.PacketHandler(2.0)
    data = bytes([0xFF, 0xFF, 0xFD, 0x00, 0x01, 0x07, 0x00, 0x02, 0x84, 0x00, 0x04, 0x00])
    assert crc16(data) == ph.updateCRC(0, list(data), len(data)) == 0x151D  # e-manual example (read 132)
    body = bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0x01])
    assert stuff(body) == bytes([0x55, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x01])
    assert unstuff(stuff(body)) == body
    pkt = make_packet(3, 0x55, bytes([0xFF, 0xFF, 0xFD]), error=0)
    assert crc16(pkt[:-2]) == pkt[-2] | pkt[-1] << 8


def test_stuffed_status_packets_decode_through_the_sdk(dxl_cfg, emu):
    # current -1 (FF FF) then velocity -3 (FD FF FF FF): the status must carry FF FF FD FD
    emu.servo(2).present_override = {126: (2, -1), 128: (4, -3), 132: (4, 0x00FDFFFF)}
    with _bus(dxl_cfg, emu) as bus:
        raw = bus.read_raw()
        assert raw.current_units[1] == -1 and raw.velocity_units[1] == -3
        assert raw.position_ticks[1] == 0x00FDFFFF
        assert bus.stats["corrupt"] == 0
        goals = np.array([0, -131073, 0, 0, 0, 0])  # 0xFFFDFFFF: the instruction itself needs stuffing
        bus.write_goal_ticks(goals)
        time.sleep(0.05)
        assert emu.servo(2).get(Reg.GOAL_POSITION, 4, signed=True) == -131073


def test_implements_interface(dxl_cfg):
    assert isinstance(DynamixelCables(dxl_cfg, DEFAULT_GEOMETRY), CableActuators)


def test_handshake_reports_missing_and_wrong_model_together(dxl_cfg):
    servos = [ServoModel(i) for i in (1, 2, 4, 6)] + [ServoModel(5, model_number=1060)]  # 3 missing, 5 is an XL430
    with DynamixelBusEmulator(servos) as e:
        bus = _bus(dxl_cfg, e)
        with pytest.raises(HandshakeError) as info:
            bus.open()
        problems = dict(info.value.problems)
        assert set(problems) == {3, 5}
        assert "no reply" in problems[3] and "1060" in problems[5]
        assert not bus.is_open
        assert all(v == 0 for _, v in e.torque_writes()), "torque must never be enabled before the handshake passes"
        with pytest.raises(DeviceError):
            bus.set_torque(True)


def test_setup_is_verified_not_rewritten_then_configure_writes_eeprom(dxl_cfg):
    with bus_emulator_for(dxl_cfg, configured=False) as e:  # factory defaults: mode 3, delay 500 us
        bus = _bus(dxl_cfg, e)
        with pytest.raises(SetupError) as info:
            bus.open()
        assert {sid for sid, _ in info.value.problems} == set(dxl_cfg.servo_ids)
        e.servo(3).table[Reg.SHUTDOWN] = 0x00  # would keep driving through an overload
        with pytest.raises(SetupError) as info:
            bus.open()
        assert any(sid == 3 and "shutdown" in text for sid, text in info.value.problems)
        assert not [ev for ev in e.events if ev[2] is not None and ev[2] < 64], "open() must not write EEPROM"
        bus.open(check_setup=False)
        with pytest.raises(SetupError):
            bus.set_torque(True)
        bus.configure()
        assert bus.setup_problems == ()
        for sid in dxl_cfg.servo_ids:
            s = e.servo(sid)
            assert s.table[Reg.OPERATING_MODE] == 5 and s.table[Reg.RETURN_DELAY_TIME] == 0
            assert s.get(Reg.CURRENT_LIMIT, 2) == 372 and s.table[Reg.SHUTDOWN] & 0x24 == 0x24
            writes = [ev for ev in e.events if ev[1] == sid]
            first_eeprom = next(i for i, ev in enumerate(writes) if ev[2] is not None and ev[2] < 64)
            assert any(ev[2] == Reg.TORQUE_ENABLE and ev[3] == b"\x00" for ev in writes[:first_eeprom])
        bus.close()


def test_torque_enable_holds_present_position_and_sets_tension_cap_first(dxl_cfg):
    emu = bus_emulator_for(dxl_cfg, taut_mm=None).start()
    for i, sid in enumerate(dxl_cfg.servo_ids):
        emu.servo(sid).position_ticks = 1000.0 + 10 * i
        emu.servo(sid).table[116:120] = (0).to_bytes(4, "little")  # stale goal far away
    with _bus(dxl_cfg, emu) as bus:
        bus.set_torque(True)
        assert bus.torque_on
        time.sleep(0.05)
        for i, sid in enumerate(dxl_cfg.servo_ids):
            ev = [x for x in emu.events if x[1] == sid and x[0] == "write"]
            on = next(k for k, x in enumerate(ev) if x[2] == Reg.TORQUE_ENABLE and x[3] == b"\x01")
            before = {x[2] for x in ev[:on]}
            assert {Reg.GOAL_CURRENT, Reg.GOAL_POSITION} <= before
            goal = next(x for x in reversed(ev[:on]) if x[2] == Reg.GOAL_POSITION)
            assert int.from_bytes(goal[3], "little", signed=True) == 1000 + 10 * i
            assert emu.servo(sid).get(Reg.GOAL_CURRENT, 2) == round(400 / 2.69)
            assert abs(emu.servo(sid).position_ticks - (1000 + 10 * i)) < 2, "enabling torque must not move"
    emu.stop()


def test_tick_round_trip_and_clamping(dxl_cfg):
    with bus_emulator_for(dxl_cfg, taut_mm=None, time_constant_s=0.005) as e, _bus(dxl_cfg, e) as bus:
        with pytest.raises(DeviceError):
            bus.write_displacements(np.zeros(6))  # no zero yet: never guess one
        bus.zero_here()
        bus.set_torque(True)
        q = np.array([1.0, -2.0, 3.5, 0.0, -0.7, 50.0])
        sent, r = _settle(bus, q)
        assert sent[5] == pytest.approx(DEFAULT_GEOMETRY.cable_travel_mm, abs=0.01)  # clamped, reported
        tick_mm = 2 * np.pi * 10.0 / 4096
        assert np.all(np.abs(sent[:5] - q[:5]) <= tick_mm)
        assert np.allclose(r.position_mm, sent, atol=2 * tick_mm)
        assert r.torque_on and r.hardware_error == (0,) * 6
        assert r.position_mm.shape == r.current_ma.shape == r.velocity_mm_s.shape == (6,)
        n_events = len(e.events)
        with pytest.raises(InvalidInputError):
            bus.write_displacements(np.array([0, 0, np.nan, 0, 0, 0]))
        with pytest.raises(InvalidInputError):
            bus.write_displacements(np.zeros(5))
        assert len(e.events) == n_events, "a refused command must not reach the bus"


def test_tension_limit_and_jam_saturate_at_goal_current(dxl_cfg, emu):
    with _bus(dxl_cfg, emu) as bus:
        bus.zero_here()
        bus.set_torque(True)
        q = np.zeros(6)
        q[0] = -10.0  # pull far past the slack point (1.5 mm): the spring loads the motor
        sent, r = _settle(bus, q)
        assert sent[0] == pytest.approx(-10.0, abs=0.02)
        assert r.current_ma[0] == pytest.approx(400.0, abs=2 * 2.69)  # Goal Current caps the tension
        assert -10.0 + 1.0 < r.position_mm[0] < -1.5  # stalled against the cable, short of the goal
        emu.jam(4)
        q[3] = 3.0
        sent, r = _settle(bus, q)
        assert abs(r.current_ma[3]) == pytest.approx(400.0, abs=2 * 2.69)
        assert abs(r.position_mm[3]) < 0.1


@given(
    q=st.lists(st.floats(-12, 12), min_size=6, max_size=6),
    zero=st.lists(st.integers(-500_000, 500_000), min_size=6, max_size=6),
)
@settings(max_examples=50, deadline=None)
def test_mm_tick_conversion_round_trips_within_half_a_tick(q, zero):
    cfg = load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY).dynamixel
    bus = DynamixelCables(cfg, DEFAULT_GEOMETRY)  # no I/O at construction
    bus.set_zero_ticks(zero)
    q = np.array(q)
    back = bus.ticks_to_mm(bus.mm_to_ticks(q))
    assert np.all(np.abs(back - q) <= 0.5 * 2 * np.pi * 10.0 / 4096 + 1e-12)


# ---- faults: each one a typed error within a bound -------------------------------------------


def _running(dxl_cfg, emu):
    bus = _bus(dxl_cfg, emu)
    bus.open()
    bus.zero_here()
    bus.set_torque(True)
    bus.write_displacements(np.zeros(6))
    bus.read()
    return bus


def _raises_within(exc_type, fn, bound_s=FAULT_BOUND_S):
    t0 = time.monotonic()
    with pytest.raises(exc_type) as info:
        fn()
    assert time.monotonic() - t0 < bound_s
    return info.value


def test_no_reply_is_a_timeout_error(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    emu.silence(True)
    err = _raises_within(ServoCommunicationError, bus.read)
    assert err.code == -3001 and err.servo_id in dxl_cfg.servo_ids and err.register == Reg.PRESENT_CURRENT
    assert bus.stats["timeouts"] >= dxl_cfg.retries + 1
    emu.silence(False)
    bus.read()  # the bus recovers once the servos answer again
    bus.close()


def test_corrupt_crc_is_retried_then_reported(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    emu.corrupt_replies(1)
    bus.read()
    assert bus.stats["corrupt"] == 1 and bus.stats["retries"] >= 1
    emu.corrupt_replies()
    err = _raises_within(ServoCommunicationError, bus.read)
    assert err.code == -3002
    emu.corrupt_replies(0)
    bus.close()


@pytest.mark.parametrize("bits", [HardwareErrorBit.OVERLOAD, HardwareErrorBit.OVERHEATING])
def test_hardware_error_is_reported_in_the_reading_and_cleared_by_reboot(dxl_cfg, emu, bits):
    s4 = emu.servos[4]
    s4.position_ticks += 2 * 4096  # two turns out: the reboot's lost turn count must be re-zeroed
    s4.taut_ticks += 2 * 4096
    bus = _running(dxl_cfg, emu)
    q_before = bus.read().position_mm
    emu.inject_hardware_error(4, int(bits))
    reading = bus.read()  # reported, not raised: the loop shows it and faults
    assert reading.hardware_error == (0, 0, 0, int(bits), 0, 0) and not reading.torque_on
    err = _raises_within(ServoHardwareError, lambda: bus.read(raise_on_fault=True))
    assert (err.servo_id, err.register, err.code) == (4, Reg.HARDWARE_ERROR_STATUS, int(bits))
    with pytest.raises(ServoHardwareError):
        bus.set_torque(True)  # refused while the error is latched
    assert bus.reboot([4]) == {4: 0}
    assert ("reboot", 4, None, b"") in emu.events
    r = bus.read()
    assert r.hardware_error == (0,) * 6 and not r.torque_on
    assert np.allclose(r.position_mm, q_before, atol=0.05)  # whole turns lost by the reboot are re-zeroed
    bus.set_torque(True)
    assert all(s.torque_on for s in emu.servos.values())
    with pytest.raises(InvalidInputError):
        bus.reboot([42])
    bus.close()


def test_reboot_all_and_a_servo_that_stays_silent(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    assert bus.reboot() == {sid: 0 for sid in range(1, 7)}
    assert not any(s.torque_on for s in emu.servos.values())
    emu.vanish(2)
    err = _raises_within(ServoCommunicationError, lambda: bus.reboot([2]))
    assert err.servo_id == 2
    emu.servos[2].vanished = False
    bus.close()


def test_bus_watchdog_armed_with_torque_stops_a_servo_when_the_host_goes_silent(dxl_cfg, emu):
    cfg = dataclasses.replace(dxl_cfg, bus_watchdog_ms=200)
    bus = _running(cfg, emu)
    assert all(s.table[Reg.BUS_WATCHDOG] == 10 for s in emu.servos.values())  # 10 x 20 ms, armed after torque on
    arm = [i for i, e in enumerate(emu.events) if e[2] == Reg.BUS_WATCHDOG and e[3] == b"\x0a"]
    torque = [i for i, e in enumerate(emu.events) if e[2] == Reg.TORQUE_ENABLE and e[3] == b"\x01"]
    assert min(arm) > max(torque)
    t0 = time.monotonic()
    while time.monotonic() - t0 < 0.5:  # fed by every tick: never trips
        bus.write_displacements(np.zeros(6))
        bus.read()
        time.sleep(0.03)
    assert all(s.watchdog_trips == 0 for s in emu.servos.values())
    bus.write_displacements(np.full(6, -0.3))
    time.sleep(0.6)  # the host dies mid-move: no packet for 3 periods
    servo = emu.servos[1]
    assert servo.table[Reg.BUS_WATCHDOG] == 0xFF and servo.watchdog_trips == 1
    held = servo.position_ticks
    assert servo.get(Reg.GOAL_POSITION, 4, signed=True) == round(held)  # stopped where it was
    bus.write_displacements(np.full(6, -1.0))  # goals are locked: the servo does not follow
    time.sleep(0.05)
    assert abs(emu.servos[1].position_ticks - held) < 2
    err = _raises_within(ServoCommunicationError, lambda: [bus.read() for _ in range(12)])
    assert err.register == Reg.BUS_WATCHDOG and err.servo_id == 1
    bus._close_port()  # the dead session never closed: torque is still on on the servos
    assert servo.torque_on
    fresh = _bus(cfg, emu)
    fresh.open()  # the next session clears the watchdog error (and turns torque off first)
    assert fresh.watchdog_recovered == (1, 2, 3, 4, 5, 6)
    assert all(s.table[Reg.BUS_WATCHDOG] == 0 and not s.torque_on for s in emu.servos.values())
    fresh.zero_here()
    fresh.set_torque(True)
    fresh.write_displacements(np.full(6, 0.4))
    _settle(fresh, np.full(6, 0.4))
    fresh.close()


def test_vanished_servo_is_named(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    emu.vanish(5)
    err = _raises_within(ServoCommunicationError, bus.read)
    assert err.servo_id == 5
    with pytest.raises(ServoDeviceError) as info:
        bus.close()
    assert [sid for sid, _ in info.value.problems] == [5]


def test_port_disappearing_mid_run(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    emu.disconnect()
    err = _raises_within(CommunicationError, lambda: [bus.write_displacements(np.zeros(6)), bus.read()])
    assert isinstance(err, ServoCommunicationError)
    _raises_within(CommunicationError, bus.read, bound_s=0.5)  # later calls fail fast
    t0 = time.monotonic()
    with pytest.raises(DeviceError):
        bus.close()  # tried every servo, reports that none confirmed
    assert time.monotonic() - t0 < FAULT_BOUND_S
    assert not bus.is_open
    bus.close()  # idempotent


# ---- torque off on every exit path -----------------------------------------------------------


def test_exception_inside_context_turns_torque_off(dxl_cfg, emu):
    with pytest.raises(RuntimeError, match="controller blew up"):
        with _bus(dxl_cfg, emu) as bus:
            bus.zero_here()
            bus.set_torque(True)
            assert all(emu.servo(s).torque_on for s in dxl_cfg.servo_ids)
            raise RuntimeError("controller blew up")
    assert not any(emu.servo(s).torque_on for s in dxl_cfg.servo_ids)
    assert not bus.is_open


def test_close_tries_every_servo_even_if_one_fails(dxl_cfg, emu):
    bus = _running(dxl_cfg, emu)
    emu.silence(True, servo_id=1)  # first in order: the others must still be switched off
    n = len(emu.events)
    with pytest.raises(ServoDeviceError) as info:
        bus.close()
    assert [sid for sid, _ in info.value.problems] == [1]
    confirmed = [ev[1] for ev in emu.events[n:] if ev[0] == "write" and ev[2] == Reg.TORQUE_ENABLE and ev[3] == b"\x00"]
    assert set(confirmed) >= {2, 3, 4, 5, 6}
    assert not any(emu.servo(s).torque_on for s in dxl_cfg.servo_ids)  # broadcast reached servo 1 too
    bus.close()


def test_sigint_in_a_process_turns_torque_off(dxl_cfg, emu):
    script = textwrap.dedent(f"""
        import dataclasses, os, signal, time
        from vertip.core.config import DEFAULT_GEOMETRY
        from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
        from vertip.drivers.dynamixel import DynamixelCables
        cfg = load_hardware_config(EXAMPLE_PATH).dynamixel
        bus = DynamixelCables(dataclasses.replace(cfg, port={emu.port!r}, sdk_latency_timer_ms=60, retries=3),
                              DEFAULT_GEOMETRY)
        bus.open(); bus.zero_here(); bus.set_torque(True)
        print("torque on", flush=True)
        os.kill(os.getpid(), signal.SIGINT)  # unhandled KeyboardInterrupt: atexit must still switch off
        time.sleep(5)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert "torque on" in proc.stdout, proc.stderr
    assert "KeyboardInterrupt" in proc.stderr
    on = [v for _, v in emu.torque_writes()]
    assert 1 in on, "the child enabled torque"
    assert not any(emu.servo(s).torque_on for s in dxl_cfg.servo_ids)
