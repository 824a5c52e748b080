"""GrblSlide + GrblPump over pyserial against the GRBL 1.1 pty emulator."""

from __future__ import annotations

import dataclasses
import time

import pytest

from vertip.core.errors import CommunicationError, DeviceError, InvalidInputError
from vertip.drivers.emulators import GrblEmulator
from vertip.drivers.grbl import GrblSetupError, GrblSlide
from vertip.drivers.grbl_link import GRBL_ALARMS, GRBL_ERRORS, GrblAlarm, GrblError, parse_status
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
from vertip.drivers.interfaces import Pump, Slide

BOUND_S = 5.0  # generous: status_timeout_s + command timeout on a loaded CI machine


@pytest.fixture
def slide_cfg():
    return dataclasses.replace(
        load_hardware_config(EXAMPLE_PATH).slide,
        banner_timeout_s=1.0,
        command_timeout_s=1.0,
        status_timeout_s=1.5,
        homing_timeout_s=2.0,
        max_feed_mm_s=200.0,
        call_budget_s=0.5,
    )  # the ok is in before the call returns (CI timing)


@pytest.fixture
def emu():
    e = GrblEmulator(homing_time_s=0.1).start()
    yield e
    e.stop()


@pytest.fixture
def slide(slide_cfg, emu):
    s = GrblSlide(dataclasses.replace(slide_cfg, port=emu.port))
    s.open()
    yield s
    s.close()


def wait_for(pred, timeout_s=BOUND_S, period_s=0.01):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(period_s)
    raise AssertionError("condition not reached in time")


def _homed(slide):
    slide.home()
    wait_for(lambda: slide.state().status == "idle")
    return slide


def test_status_parser():
    st = parse_status("<Hold:0|MPos:0.000,0.000,-12.500|FS:300,0|Ov:100,100,100|A:F>", 1.0)
    assert (st.state, st.mpos_z_mm, st.feed_mm_min, st.flood_on) == ("Hold:0", -12.5, 300.0, True)
    assert parse_status("<Idle|MPos:1,2,3|FS:0,0|Ov:100,100,100>", 0.0).flood_on is False
    assert parse_status("<Idle|MPos:1,2,3|FS:0,0>", 0.0, previous_flood=True).flood_on is True
    with pytest.raises(CommunicationError):
        parse_status("<Idle|MPos:1,2|FS:0,0", 0.0)
    assert GRBL_ERRORS[9].startswith("G-code locked out") and GRBL_ALARMS[2].startswith("Soft limit")


def test_open_handles_banner_and_starts_unhomed(slide, emu):
    assert isinstance(slide, Slide) and isinstance(slide.pump(), Pump)
    assert slide.link.stats["banners"] >= 1
    st = slide.state()
    assert st.status == "alarm" and not st.homed  # GRBL with $22=1 powers up locked
    with pytest.raises(DeviceError, match="not homed"):
        slide.move_to(10.0, 5.0)
    assert not any(line.startswith("G") for line in emu.lines_received)


def test_settings_are_checked_not_written(slide_cfg):
    with GrblEmulator(settings={20: 0, 102: 250.0}) as e:
        s = GrblSlide(dataclasses.replace(slide_cfg, port=e.port))
        with pytest.raises(GrblSetupError) as info:
            s.open()
        assert any("$20" in p for p in info.value.problems) and any("$102" in p for p in info.value.problems)
        assert not any("=" in line for line in e.lines_received)
        s.open(check_setup=False)
        s.configure()
        assert e.settings[20] == 1 and e.settings[102] == 800.0 and s.setup_problems == ()
        s.close()


def test_homing_then_absolute_move_clamped_to_travel(slide, emu):
    slide.home()
    assert slide.state().status == "homing"
    wait_for(lambda: slide.state().status == "idle")
    assert slide.state().homed
    sent = slide.move_to(95.0, 150.0)  # beyond travel: clamped, never sent beyond
    assert sent == 80.0
    assert emu.lines_received[-1] == "G90G1Z-80.000F9000.0"
    assert wait_for(lambda: slide.state().status == "moving")
    st = wait_for(lambda: (s := slide.state()).status == "idle" and s)
    assert st.position_mm == pytest.approx(80.0, abs=1e-3)
    assert slide.move_to(12.5, 150.0) == 12.5
    st = wait_for(lambda: (s := slide.state()).status == "idle" and abs(s.position_mm - 12.5) < 1e-3 and s)
    with pytest.raises(InvalidInputError):
        slide.move_to(float("nan"), 1.0)


def test_feed_hold_and_resume(slide, emu):
    _homed(slide)
    slide.move_to(60.0, 20.0)
    wait_for(lambda: slide.state().status == "moving")
    slide.feed_hold()
    st = wait_for(lambda: (s := slide.state()).status == "hold" and s)
    time.sleep(0.15)
    held = slide.state()
    assert held.status == "hold" and held.position_mm == pytest.approx(st.position_mm, abs=0.5)
    assert emu.state == "Hold:1"
    slide.resume()
    wait_for(lambda: slide.state().status == "moving")


def test_close_while_moving_feed_holds(slide_cfg, emu):
    s = GrblSlide(dataclasses.replace(slide_cfg, port=emu.port))
    s.open()
    _homed(s)
    s.move_to(70.0, 20.0)
    wait_for(lambda: s.state().status == "moving")
    s.close()
    wait_for(lambda: emu.state.startswith("Hold"))
    s.close()  # idempotent


def test_soft_limit_alarm_is_typed_and_reset_keeps_home(slide, emu):
    _homed(slide)
    with pytest.raises(GrblAlarm) as info:
        slide.link.command("G90 G1 Z-120 F600")  # bypass the clamp: GRBL's own soft limit trips
    assert info.value.code == 2 and "Soft limit" in info.value.meaning
    st = wait_for(lambda: (s := slide.state()).status == "alarm" and s)
    assert st.alarm.startswith("ALARM:2")
    with pytest.raises(GrblAlarm):  # GRBL ignores lines until reset: refused at once, no timeout
        slide.move_to(10.0, 5.0)
    slide.reset(wait=True)
    st = slide.state()
    assert st.homed and st.status == "idle"  # ALARM:2 keeps machine position


def test_hard_limit_alarm_loses_home_and_blocks_pump(slide, emu):
    pump = slide.pump()
    pump.open()
    _homed(slide)
    pump.set(True)
    slide.move_to(40.0, 20.0)
    emu.trigger_alarm(1)
    st = wait_for(lambda: (s := slide.state()).status == "alarm" and s, timeout_s=BOUND_S)
    assert not st.homed and "Hard limit" in st.alarm
    with pytest.raises(GrblAlarm, match="ALARM:1"):  # the alarm itself, not its consequence ("not homed")
        slide.move_to(10.0, 5.0)
    assert not emu.coolant and wait_for(lambda: not pump.is_on())  # the alarm dropped the pump
    t0 = time.monotonic()
    with pytest.raises(GrblAlarm):
        pump.set(True)
    assert time.monotonic() - t0 < 0.5
    slide.reset(wait=True)
    assert slide.state().status == "unhomed"
    pump.close()


def test_abort_while_moving_is_alarm_3(slide, emu):
    _homed(slide)
    slide.move_to(70.0, 20.0)
    wait_for(lambda: slide.state().status == "moving")
    slide.abort()
    st = wait_for(lambda: (s := slide.state()).status == "alarm" and s)
    assert slide.link.alarm == 3 and not st.homed


def test_homing_failure_is_reported(slide, emu):
    emu.fail_next_homing(9)
    slide.home()
    st = wait_for(lambda: (s := slide.state()).status == "alarm" and s)
    assert not st.homed and "ALARM:9" in (st.alarm or "")


def test_error_codes_map_to_meaning(slide, emu):
    with pytest.raises(GrblError) as info:
        slide.link.command("G1 Z-1 F100")  # locked in alarm after power-up
    assert info.value.code == 9 and info.value.meaning == GRBL_ERRORS[9]
    with pytest.raises(GrblError) as info:
        slide.link.command("$999=1")
    assert info.value.code == 3


def test_pump_on_coolant_output(slide, emu):
    pump = slide.pump()
    pump.open()
    _homed(slide)
    pump.set(True)
    assert emu.coolant and emu.lines_received[-1] == "M8"
    assert wait_for(lambda: pump.is_on())
    pump.set(False)
    assert not emu.coolant
    assert wait_for(lambda: not pump.is_on())
    pump.set(True)
    pump.close()  # safe state: off
    assert not emu.coolant


def test_silent_grbl_never_blocks_a_tick_and_goes_stale(slide_cfg, emu):
    """The loop calls state()/move_to() every tick: a silent GRBL costs at most the call budget."""
    cfg = dataclasses.replace(slide_cfg, port=emu.port, call_budget_s=0.02, status_timeout_s=0.3, command_timeout_s=0.4)
    with GrblSlide(cfg) as s:
        _homed(s)
        emu.silence(True)
        worst, ages, raised, t0 = 0.0, [], None, time.monotonic()
        while time.monotonic() - t0 < 1.0 and raised is None:
            c0 = time.monotonic()
            try:
                ages.append(s.state().age_s)
                s.move_to(5.0 + len(ages) * 0.1, 5.0)
            except CommunicationError as exc:
                raised = exc
            worst = max(worst, time.monotonic() - c0)
            time.sleep(0.05)  # a 20 Hz tick
        assert raised is not None and time.monotonic() - t0 < 0.3 + 0.2  # stale after status_timeout_s
        assert worst < 0.1, f"a call blocked {worst * 1e3:.0f} ms"
        assert ages == sorted(ages) and ages[-1] > 0.1  # the age grows while GRBL is silent
        assert s.link.stats["superseded"] >= 2  # targets behind the unanswered one replaced, not piled up


def test_no_reply_and_vanished_port_are_bounded(slide, emu):
    _homed(slide)
    emu.silence(True)
    t0 = time.monotonic()
    with pytest.raises(CommunicationError):
        slide.link.command("G4P0")
    with pytest.raises(CommunicationError):
        wait_for(lambda: slide.state() and False, timeout_s=BOUND_S)
    assert time.monotonic() - t0 < BOUND_S
    emu.silence(False)
    emu.disconnect()
    t0 = time.monotonic()
    with pytest.raises(CommunicationError):
        wait_for(lambda: slide.state() and False, timeout_s=BOUND_S)
    with pytest.raises(CommunicationError):
        slide.move_to(5.0, 5.0)
    assert time.monotonic() - t0 < BOUND_S
    slide.close()
    slide.close()


@pytest.mark.parametrize("wait_for_message", [True, False])
def test_reset_right_after_a_limit_alarm(slide_cfg, emu, wait_for_message):
    """GRBL 1.1h drops a reset sent in the ~500 ms after ALARM:1; the driver waits for
    "[MSG:Reset to continue]" or, not waiting, retries until a banner answers."""
    cfg = dataclasses.replace(
        slide_cfg,
        port=emu.port,
        banner_timeout_s=2.0,
        reset_retry_s=0.3,
        reset_window_s=1.0 if wait_for_message else 0.0,
    )
    with GrblSlide(cfg) as s:
        pump = s.pump()
        pump.open()
        _homed(s)
        emu.trigger_alarm(1)
        wait_for(lambda: s.link.alarm == 1)
        t0 = time.monotonic()
        s.reset(wait=True)
        took = time.monotonic() - t0
        st = s.state()
        assert st.alarm is None and st.status == "unhomed" and s.link.alarm is None  # ALARM:1 lost position
        assert took < 1.5
        if wait_for_message:
            assert emu.resets_discarded == 0 and s.link.stats["reset_retries"] == 0
        else:
            assert emu.resets_discarded >= 1 and s.link.stats["reset_retries"] >= 1
        _homed(s)
        pump.set(True)
        emu.trigger_alarm(2)
        wait_for(lambda: s.link.alarm == 2)
        before, t0 = emu.resets, time.monotonic()
        pump.close()  # alarm-locked: M9 is refused, so close soft-resets inside the window
        assert emu.resets == before + 1 and time.monotonic() - t0 < 1.5 and not emu.coolant


def test_the_emulated_window_really_drops_an_early_reset(slide_cfg, emu):
    """Without waiting and without retries (the old driver), the reset is lost: no banner."""
    cfg = dataclasses.replace(slide_cfg, port=emu.port, banner_timeout_s=0.4, reset_retry_s=0.4, reset_window_s=0.0)
    with GrblSlide(cfg) as s:
        _homed(s)
        emu.trigger_alarm(1)
        wait_for(lambda: s.link.alarm == 1)
        with pytest.raises(CommunicationError, match="no GRBL banner"):
            s.reset(wait=True)
        assert emu.resets_discarded == 1


def test_reset_clears_a_homing_error(slide, emu):
    emu.fail_next_homing(9)
    slide.home()
    st = wait_for(lambda: (s := slide.state()).status == "alarm" and s)
    assert "ALARM:9" in st.alarm
    slide.reset(wait=True)
    st = slide.state()
    assert st.alarm is None and st.status == "unhomed"
    _homed(slide)
    assert slide.state().alarm is None


def test_reset_returns_within_the_call_budget_and_reports_resetting(slide_cfg, emu):
    """The control loop calls reset() from a tick: it must not wait out GRBL's 500 ms window."""
    cfg = dataclasses.replace(slide_cfg, port=emu.port, call_budget_s=0.02)
    with GrblSlide(cfg) as s:
        _homed(s)
        emu.trigger_alarm(1)
        wait_for(lambda: s.link.alarm == 1)
        t0 = time.monotonic()
        s.reset()
        assert time.monotonic() - t0 < 0.15
        assert s.state().status == "resetting"
        with pytest.raises(DeviceError, match="resetting"):
            s.home()
        st = wait_for(lambda: (x := s.state()).status != "resetting" and x, timeout_s=2.0)
        assert st.status == "unhomed" and st.alarm is None and emu.state == "Idle"
        assert time.monotonic() - t0 > 0.4  # it did wait for "[MSG:Reset to continue]"
