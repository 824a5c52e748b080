"""Pretension zeroing on the emulated bus, and the explicit calibration rule."""

from __future__ import annotations

import dataclasses
import json
from datetime import UTC, datetime

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import ConfigError, DeviceError, InvalidInputError
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.emulators.rig import bus_emulator_for
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
from vertip.drivers.zeroing import Phase, PretensionZeroing, ZeroingParams, apply_calibration, load_calibration

TAUT_MM = 1.0
FIXED_NOW = datetime(2026, 1, 2, 3, 4, 5, tzinfo=UTC)
PARAMS = ZeroingParams(step_mm=0.1, current_threshold_ma=120.0, back_off_mm=0.5, max_pull_mm=6.0)


@pytest.fixture
def dxl_cfg():
    cfg = load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY).dynamixel
    return dataclasses.replace(cfg, sdk_latency_timer_ms=60, retries=3)


@pytest.fixture
def emu(dxl_cfg):
    e = bus_emulator_for(dxl_cfg, taut_mm=TAUT_MM, time_constant_s=0.003, max_speed_ticks_s=20000.0).start()
    yield e
    e.stop()


@pytest.fixture
def bus(dxl_cfg, emu):
    b = DynamixelCables(dataclasses.replace(dxl_cfg, port=emu.port), DEFAULT_GEOMETRY)
    b.open()
    b.set_torque(True)
    yield b
    b.close()


def _run(z, limit=20000):
    z.start()
    for _ in range(limit):
        st = z.step()
        if st.phase in (Phase.DONE, Phase.FAILED):
            return st
    raise AssertionError("zeroing did not finish")


def test_zeroing_finds_the_taut_point_and_backs_off(bus, emu, dxl_cfg, tmp_path):
    z = PretensionZeroing(bus, PARAMS, now_utc=lambda: FIXED_NOW)
    assert z.status.phase is Phase.IDLE
    st = _run(z)
    assert st.phase is Phase.DONE, st.message
    cal = z.result()
    assert cal.servo_ids == dxl_cfg.servo_ids and cal.created_utc == FIXED_NOW.isoformat()
    for i, c in enumerate(dxl_cfg.cables):
        tpm = 4096 / (2 * np.pi * c.spool_radius_mm)
        servo = emu.servo(c.servo_id)
        # contact where the spring current reaches the threshold, then back_off_mm of slack
        contact = servo.taut_ticks + servo.pull_sign * (120.0 / 2.69) / servo.stiffness_units_per_tick
        expected = contact + c.direction * PARAMS.back_off_mm * tpm
        assert abs(cal.zero_ticks[i] - expected) < 0.1 * tpm + 2  # within one step
    np.testing.assert_array_equal(bus.zero_ticks, cal.zero_ticks)
    path = tmp_path / "calibration.json"
    cal.save(path)
    assert json.loads(path.read_text())["created_utc"] == "2026-01-02T03:04:05+00:00"
    assert load_calibration(path) == cal


def test_zeroing_fails_on_a_loose_cable(dxl_cfg):
    with bus_emulator_for(dxl_cfg, taut_mm=None, time_constant_s=0.003, max_speed_ticks_s=20000.0) as e:
        with DynamixelCables(dataclasses.replace(dxl_cfg, port=e.port), DEFAULT_GEOMETRY) as b:
            b.set_torque(True)
            st = _run(PretensionZeroing(b, PARAMS))
            assert st.phase is Phase.FAILED and st.channel == 0 and "no tension" in st.message
            assert b.zero_ticks is None
            with pytest.raises(DeviceError):
                PretensionZeroing(b, PARAMS).result()


def test_zeroing_needs_torque_and_a_sane_threshold(dxl_cfg, emu):
    with DynamixelCables(dataclasses.replace(dxl_cfg, port=emu.port), DEFAULT_GEOMETRY) as b:
        with pytest.raises(DeviceError, match="torque"):
            PretensionZeroing(b, PARAMS).start()
        b.set_torque(True)
        with pytest.raises(InvalidInputError):
            PretensionZeroing(b, dataclasses.replace(PARAMS, current_threshold_ma=500.0)).start()


def test_calibration_is_never_restored_silently_and_is_checked(bus, emu, dxl_cfg, tmp_path):
    z = PretensionZeroing(bus, PARAMS)
    assert _run(z).phase is Phase.DONE
    path = tmp_path / "cal.json"
    z.result().save(path)
    bus.close()

    b2 = DynamixelCables(dataclasses.replace(dxl_cfg, port=emu.port), DEFAULT_GEOMETRY)
    b2.open()
    assert b2.zero_ticks is None  # opening never loads a calibration
    with pytest.raises(DeviceError, match="not zeroed"):
        b2.write_displacements(np.zeros(6))
    cal = load_calibration(path)
    apply_calibration(b2, cal)  # explicit: servos are where the calibration expects them
    np.testing.assert_array_equal(b2.zero_ticks, cal.zero_ticks)

    # a power cycle loses the multi-turn count: the calibration no longer fits and is refused
    for s in emu.servos.values():
        s.position_ticks += 3 * 4096
    emu.power_cycle()
    b3 = DynamixelCables(dataclasses.replace(dxl_cfg, port=emu.port), DEFAULT_GEOMETRY)
    b3.open()
    with pytest.raises(DeviceError, match="run zeroing again"):
        apply_calibration(b3, cal)
    assert b3.zero_ticks is None
    b3.close()
    b2.close()

    other = dataclasses.replace(cal, servo_ids=(1, 2, 3, 4, 5, 7))
    with pytest.raises(ConfigError, match="servo ids"):
        apply_calibration(b2, other)


def test_calibration_file_is_strict(tmp_path):
    p = tmp_path / "c.json"
    p.write_text(
        json.dumps(
            {
                "servo_ids": [1],
                "zero_ticks": [0],
                "direction": [1],
                "spool_radius_mm": [10.0],
                "created_utc": "x",
                "surprise": 1,
            }
        )
    )
    with pytest.raises(ConfigError, match="keys"):
        load_calibration(p)
    p.write_text("{not json")
    with pytest.raises(ConfigError):
        load_calibration(p)
