"""`vertip doctor --hardware FILE [--emulate] [--json]` and `vertip bench drivers` end to end."""

from __future__ import annotations

import argparse
import json

from vertip.drivers.hwconfig import EXAMPLE_PATH
from vertip.server.cli import main
from vertip.server.commands import bench_drivers, doctor


def test_doctor_emulated_passes_and_says_what_it_did(capsys):
    rc = main(["doctor", "--hardware", str(EXAMPLE_PATH), "--emulate", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["ok"] and report["emulated"]
    names = [c["name"] for c in report["checks"]]
    assert names == ["config", "ports", "dynamixel", "slide", "camera", "endoscope"]
    servos = next(c for c in report["checks"] if c["name"] == "dynamixel")["detail"]["servos"]
    assert [s["id"] for s in servos] == [1, 2, 3, 4, 5, 6] and all(s["model"] == 1020 for s in servos)
    assert any("/dev/ttyUSB0 ->" in a for a in report["actions"])
    assert any("software_device" in a for a in report["actions"])
    cam = next(c for c in report["checks"] if c["name"] == "camera")  # the example rig's mount has no bead
    assert cam["detail"]["reference_marker"] is False and "no reference marker" in cam["summary"]


def test_doctor_without_hardware_fails_clearly(capsys):
    rc = main(["doctor", "--hardware", str(EXAMPLE_PATH)])
    out = capsys.readouterr().out
    assert rc == 1
    assert "[FAIL] ports" in out and "/dev/ttyUSB0" in out and "some checks FAILED" in out


def test_doctor_bad_config(tmp_path, capsys):
    p = tmp_path / "hw.toml"
    p.write_text(EXAMPLE_PATH.read_text().replace("[pump]", "[pump]\ncolour = 1"))
    report = doctor.diagnose(str(p))
    assert not report["ok"] and report["checks"][0]["name"] == "config" and "colour" in report["checks"][0]["summary"]


def test_bench_reports_percentiles_and_ratio():
    ns = argparse.Namespace(ticks=10, switch_interval_s=None, latency_timer_ms=60)
    out = bench_drivers.run(ns)
    assert out["servos"] == 6 and out["ticks"] == 10
    for key in ("sync_tick", "individual_tick"):
        assert 0 < out[key]["p50_ms"] <= out[key]["p99_ms"]
    assert out["speedup_p50"] > 0


def test_hardware_rig_runs_a_tick_on_the_emulated_rig():
    import numpy as np

    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.emulators.rig import EmulatedRig
    from vertip.drivers.hardware import make_hardware_rig
    from vertip.drivers.hwconfig import load_hardware_config

    with EmulatedRig(load_hardware_config(EXAMPLE_PATH)) as emu:
        rig = make_hardware_rig(emu.config, DEFAULT_GEOMETRY, camera_source_factory=emu.camera_factory)
        assert rig.mode == "hardware" and len(rig.devices()) == 5
        opened = []
        try:
            for d in rig.devices():
                d.open()
                opened.append(d)
            rig.actuators.zero_here()
            rig.actuators.set_torque(True)
            sent = rig.actuators.write_displacements(np.full(6, 0.5))
            assert np.allclose(sent, 0.5, atol=0.02)
            assert rig.actuators.read().torque_on
            rig.slide.home()  # GRBL powers up locked: no M8 before homing
            import time

            deadline = time.monotonic() + 3.0
            while rig.slide.state().status != "idle" and time.monotonic() < deadline:
                time.sleep(0.01)
            rig.pump.set(True)
            assert emu.grbl.coolant
        finally:
            for d in reversed(opened):
                d.close()
        assert not emu.grbl.coolant and not any(s.torque_on for s in emu.bus.servos.values())


def test_doctor_scan_finds_six_servos_and_the_grbl_board(capsys):
    import time

    from vertip.drivers.emulators import DynamixelBusEmulator, GrblEmulator

    with (
        DynamixelBusEmulator([1, 2, 3, 4, 5, 6], configured=False, baud_bps=1_000_000) as bus,
        GrblEmulator(baud_bps=115_200, settings={102: 800.0}) as grbl,
    ):
        t0 = time.monotonic()
        rc = main(["doctor", "--scan", "--port", bus.port, "--port", grbl.port, "--bauds", "57600,1000000", "--json"])
        took = time.monotonic() - t0
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and took < 15
    assert [(b["port"], b["baud_bps"]) for b in report["buses"]] == [(bus.port, 1_000_000)]  # not at 57600
    servos = report["buses"][0]["servos"]
    assert [s["servo_id"] for s in servos] == [1, 2, 3, 4, 5, 6]
    assert all(s["model"] == "XM430-W350" and s["firmware"] == 48 for s in servos)
    assert [(g["port"], g["version"]) for g in report["grbl"]] == [(grbl.port, "1.1h")]
    assert report["grbl"][0]["settings"]["102"] == 800.0
    snippet = report["snippet"]
    import tomllib

    from vertip.drivers.hwconfig import parse_hardware_config

    cfg = parse_hardware_config(tomllib.loads(snippet))  # the snippet is a valid hardware file
    assert cfg.dynamixel.port == bus.port and cfg.dynamixel.baud_bps == 1_000_000
    assert cfg.dynamixel.servo_ids == (1, 2, 3, 4, 5, 6) and cfg.slide.port == grbl.port


def test_doctor_scan_text_when_nothing_answers(tmp_path, capsys):
    from vertip.drivers.emulators import DynamixelBusEmulator

    with DynamixelBusEmulator([1], baud_bps=57_600) as bus:  # wrong baud only: nothing answers
        bus.silence(True)
        rc = main(["doctor", "--scan", "--port", bus.port, "--bauds", "1000000"])
    out = capsys.readouterr().out
    assert rc == 1 and "no servo or GRBL board found" in out and bus.port in out


def test_doctor_on_a_camera_less_rig(tmp_path, capsys):
    for kind, summary in (("virtual", "virtual: renders"), ("absent", "absent: the console runs open loop")):
        p = tmp_path / f"{kind}.toml"
        p.write_text(EXAMPLE_PATH.read_text().replace('kind = "realsense"', f'kind = "{kind}"'))
        report = doctor.diagnose(str(p), emulate=True)
        cam = next(c for c in report["checks"] if c["name"] == "camera")
        assert report["ok"] and cam["ok"] and cam["summary"].startswith(summary), cam


def test_doctor_scan_emulate_shows_a_found_rig(capsys):
    """`vertip doctor --scan --emulate`: the emulated factory-set rig (six servos at 57600 bps, a GRBL
    Uno) is found as a real one would be (before: the flag was ignored and nothing was found)."""
    rc = main(["doctor", "--scan", "--emulate", "--port", "/nonexistent-port", "--bauds", "1000000,57600", "--json"])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0
    assert [(len(b["servos"]), b["baud_bps"]) for b in report["buses"]] == [(6, 57_600)]
    assert [g["version"] for g in report["grbl"]] == ["1.1h"]
