"""`vertip calibrate camera|cables`: the files it writes are the ones serve and the drivers read."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.emulators import rig as emu_rig
from vertip.drivers.emulators.rig import bus_emulator_for
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config
from vertip.drivers.zeroing import PretensionZeroing, apply_calibration, load_calibration
from vertip.server.app import _load_camera_to_rcm
from vertip.server.cli import main

FAST = ["--step-mm", "0.2", "--rate-hz", "400", "--timeout-s", "30"]


def _json_out(capsys) -> dict:
    return json.loads(capsys.readouterr().out)


# ---- camera -----------------------------------------------------------------------------------


def test_camera_from_sim_recovers_the_pose_and_serve_loads_the_file(tmp_path, capsys):
    out = tmp_path / "cam.json"
    imgs = tmp_path / "imgs"
    assert main(["calibrate", "camera", "--from-sim", "--out", str(out), "--save-images", str(imgs), "--json"]) == 0
    rep = _json_out(capsys)
    assert rep["ok"] and rep["sim_check"]["error_mm"] < 1.5 and rep["sim_check"]["error_deg"] < 0.3
    assert rep["reprojection_rms_px"] < 0.5 and rep["n_images"] == 4
    h = _load_camera_to_rcm(str(out))  # serve's own loader
    doc = json.loads(out.read_text())
    assert doc["created_utc"].startswith("20") and doc["report"]["n_corners"] == rep["n_corners"]
    from vertip.drivers.sim import default_camera_to_rcm

    assert np.linalg.norm(h[:3, 3] - default_camera_to_rcm()[:3, 3]) < 1.5

    # the same frames through the real-images path (cv2.imread, BGR -> RGB) give the same pose
    out2 = tmp_path / "cam2.json"
    assert (
        main(
            [
                "calibrate",
                "camera",
                "--images",
                str(imgs),
                "--board-pose",
                str(imgs / "board_pose.json"),
                "--out",
                str(out2),
            ]
        )
        == 0
    )
    assert "wrote" in capsys.readouterr().out
    np.testing.assert_allclose(_load_camera_to_rcm(str(out2)), h, atol=1e-6)


def test_camera_refuses_bad_images(tmp_path, capsys):
    out = tmp_path / "cam.json"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["calibrate", "camera", "--images", str(empty), "--out", str(out)]) == 2
    assert "no PNG/JPEG" in capsys.readouterr().err
    assert main(["calibrate", "camera", "--images", str(tmp_path / "missing"), "--out", str(out)]) == 2
    assert "does not exist" in capsys.readouterr().err

    blank = tmp_path / "blank"
    blank.mkdir()
    for i in range(3):
        cv2.imwrite(str(blank / f"b{i}.png"), np.full((480, 640, 3), 90, np.uint8))
    (blank / "junk.jpg").write_bytes(b"not a jpeg")
    assert main(["calibrate", "camera", "--images", str(blank), "--board-pose", "x", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "cannot read image" in err and "junk.jpg" in err
    (blank / "junk.jpg").unlink()
    pose = tmp_path / "pose.json"
    pose.write_text(json.dumps({"board_to_rcm": np.eye(4).tolist()}))
    assert main(["calibrate", "camera", "--images", str(blank), "--board-pose", str(pose), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "board found in 0 of 3" in err
    assert main(["calibrate", "camera", "--images", str(blank), "--out", str(out)]) == 2
    assert "--board-pose" in capsys.readouterr().err
    assert not out.exists()


def test_camera_refuses_a_high_reprojection_error_unless_forced(tmp_path, capsys):
    imgs = tmp_path / "imgs"
    assert (
        main(
            [
                "calibrate",
                "camera",
                "--from-sim",
                "--sim-images",
                "3",
                "--out",
                str(tmp_path / "a.json"),
                "--save-images",
                str(imgs),
            ]
        )
        == 0
    )
    capsys.readouterr()
    out = tmp_path / "cam.json"
    # wrong intrinsics (fx 10 % off) -> the pooled PnP cannot fit every corner
    base = [
        "calibrate",
        "camera",
        "--images",
        str(imgs),
        "--board-pose",
        str(imgs / "board_pose.json"),
        "--intrinsics",
        "680,615,320,240",
        "--out",
        str(out),
        "--max-rms-px",
        "0.2",
    ]
    assert main(base) == 2
    assert "exceeds --max-rms-px" in capsys.readouterr().err and not out.exists()
    assert main(base + ["--force"]) == 0
    assert json.loads(out.read_text())["report"]["forced"] is True
    assert (
        main(
            [
                "calibrate",
                "camera",
                "--images",
                str(imgs),
                "--board-pose",
                str(imgs / "board_pose.json"),
                "--board",
                "6x8,20,15",
                "--out",
                str(tmp_path / "b.json"),
            ]
        )
        == 2
    )  # wrong board spec
    assert "right --board" in capsys.readouterr().err


# ---- cables -----------------------------------------------------------------------------------


@pytest.fixture
def captured_rigs(monkeypatch):
    """Keep the EmulatedRig the command starts, to inspect its servo bus afterwards."""
    rigs = []

    class Keep(emu_rig.EmulatedRig):
        def start(self):
            rigs.append(self)
            return super().start()

    monkeypatch.setattr(emu_rig, "EmulatedRig", Keep)
    return rigs


def _torque_left_off(bus_emu) -> bool:
    last = dict(bus_emu.torque_writes())
    return bool(last) and all(v == 0 for v in last.values()) and not any(s.torque_on for s in bus_emu.servos.values())


def test_cables_emulate_yes_writes_a_calibration_the_drivers_apply(tmp_path, capsys, captured_rigs):
    out = tmp_path / "cab.json"
    assert (
        main(
            [
                "calibrate",
                "cables",
                "--hardware",
                str(EXAMPLE_PATH),
                "--out",
                str(out),
                "--emulate",
                "--yes",
                "--json",
                *FAST,
            ]
        )
        == 0
    )
    rep = _json_out(capsys)
    assert rep["ok"] and rep["verified"] and [c["cable"] for c in rep["cables"]] == [1, 2, 3, 4, 5, 6]
    assert all(c["current_reached_ma"] >= 120.0 for c in rep["cables"])
    assert _torque_left_off(captured_rigs[0].bus)
    cal = load_calibration(out)
    assert cal.zero_ticks == tuple(c["zero_ticks"] for c in rep["cables"]) and cal.created_utc.startswith("20")
    dxl = dataclasses.replace(
        load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY).dynamixel, sdk_latency_timer_ms=60, retries=3
    )
    # the emulator's cables go taut 1.5 mm from tick 0; a fresh one at tick 0 fits this calibration
    with bus_emulator_for(dxl, taut_mm=1.5) as e:
        with DynamixelCables(dataclasses.replace(dxl, port=e.port), DEFAULT_GEOMETRY) as b:
            apply_calibration(b, cal)
            np.testing.assert_array_equal(b.zero_ticks, cal.zero_ticks)


def test_cables_without_yes_moves_nothing(tmp_path, capsys):
    dxl = dataclasses.replace(
        load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY).dynamixel, sdk_latency_timer_ms=60, retries=3
    )
    out = tmp_path / "cab.json"
    with bus_emulator_for(dxl, taut_mm=1.5) as e:
        hw = tmp_path / "hw.toml"  # the example config pointing at a live emulated bus
        hw.write_text(EXAMPLE_PATH.read_text().replace('"/dev/ttyUSB0"', json.dumps(e.port)))
        before = {i: s.position_ticks for i, s in e.servos.items()}
        assert main(["calibrate", "cables", "--hardware", str(hw), "--out", str(out)]) == 2
        cap = capsys.readouterr()
        assert "--yes" in cap.err and "would zero 6 cables" in cap.out
        assert e.events == [] and {i: s.position_ticks for i, s in e.servos.items()} == before
    assert not out.exists()


def test_cables_ctrl_c_leaves_torque_off_and_writes_nothing(tmp_path, capsys, captured_rigs, monkeypatch):
    real_step = PretensionZeroing.step
    calls = [0]

    def step(self):
        calls[0] += 1
        if calls[0] == 15:
            raise KeyboardInterrupt
        return real_step(self)

    monkeypatch.setattr(PretensionZeroing, "step", step)
    out = tmp_path / "cab.json"
    assert (
        main(["calibrate", "cables", "--hardware", str(EXAMPLE_PATH), "--out", str(out), "--emulate", "--yes", *FAST])
        == 130
    )
    assert "interrupted" in capsys.readouterr().err
    bus = captured_rigs[0].bus
    assert any(v == 1 for _, v in bus.torque_writes())  # it did move...
    assert _torque_left_off(bus) and not out.exists()  # ...and torque is off again


def test_cables_failed_zeroing_exits_2_with_torque_off(tmp_path, capsys, captured_rigs):
    out = tmp_path / "cab.json"
    # 0.3 mm of pulling cannot reach the taut point 1.5 mm away: "no tension" on cable 1
    assert (
        main(
            [
                "calibrate",
                "cables",
                "--hardware",
                str(EXAMPLE_PATH),
                "--out",
                str(out),
                "--emulate",
                "--yes",
                "--max-pull-mm",
                "0.3",
                *FAST,
            ]
        )
        == 2
    )
    assert "no tension" in capsys.readouterr().err
    assert _torque_left_off(captured_rigs[0].bus) and not out.exists()
