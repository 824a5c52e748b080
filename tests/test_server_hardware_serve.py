"""The whole console on the hardware path, every device in its own process.

Dynamixel bus and GRBL emulators each run as a subprocess on a pty (real bytes, real timing,
`python -m vertip.drivers.emulators.{dxl_bus,grbl}`), `vertip serve --hardware FILE` runs as a
subprocess with a virtual camera (markers rendered from the measured cables), and the test
drives it over REST as an operator would: enable, home, jog, a closed-loop trajectory, a
suction run with the pump, faults injected at the device (GRBL hard limit, servo overload) ->
FAULT, reset and recovery; at exit every servo is torque-off and the pump is off.
"""

from __future__ import annotations

import json
import random
import signal
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import numpy as np
import pytest

from vertip.drivers.hwconfig import EXAMPLE_PATH
from vertip.drivers.virtual_camera import VIRTUAL_CALIBRATION_PATH

TOKEN = "hardware-test-token"
CLIENT = "hw-test-operator"
# The emulators run in other processes on ptys of a shared CI machine: a 6-servo sync read takes
# p50 7 ms, p99 ~50 ms under load, so the console gets a per-call budget of 100 ms (--device-budget-ms).
DEVICE_BUDGET_MS = 300  # generous: this checks function, not timing (the emulators are Python on a loaded machine)
ROOT = Path(__file__).resolve().parent.parent


class Emulator:
    """One emulator process; ``cmd("trigger_alarm 1")`` injects a fault at the device."""

    def __init__(self, module: str, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"vertip.drivers.emulators.{module}", *args],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self.port = self.proc.stdout.readline().strip()
        assert self.port.startswith("/dev/"), f"{module} emulator did not start"

    def cmd(self, line: str):
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        reply = json.loads(self.proc.stdout.readline())
        assert reply["ok"], reply
        return reply.get("result")

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # end of stdin stops the emulator
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def _hardware_file(tmp: Path, bus_port: str, grbl_port: str) -> Path:
    text = EXAMPLE_PATH.read_text()
    text = text[: text.index("[endoscope]")]  # no endoscope on this rig
    text = (
        text.replace("/dev/ttyUSB0", bus_port)
        .replace("/dev/ttyACM0", grbl_port)
        .replace('kind = "realsense"', 'kind = "virtual"')
        # a real rig uses 200 ms; this machine's CPUs are shared, a console tick may stall longer
        .replace("bus_watchdog_ms = 200", "bus_watchdog_ms = 500")
        .replace("width_px = 640\nheight_px = 480\nfps_hz = 30", "width_px = 320\nheight_px = 240\nfps_hz = 20")
        # the emulators share this machine's CPUs with everything else: allow for scheduling
        .replace("retries = 2", "retries = 3")
        .replace("sdk_latency_timer_ms = 16", "sdk_latency_timer_ms = 40")
        # the trajectory runs at 2.5x the paper's speed (CI time): the slide must keep up
        .replace("max_feed_mm_s = 10.0", "max_feed_mm_s = 30.0")
    )
    assert "bus_watchdog_ms = 500" in text
    assert 'kind = "virtual"' in text and "max_feed_mm_s = 30.0" in text and "width_px = 320" in text
    p = tmp / "hw.toml"
    p.write_text(text)
    return p


def _cable_calibration(tmp: Path, hw: Path) -> Path:
    """Zero = the servos where they rest (the slack point in the emulator), as a calibration file
    (`vertip calibrate cables` produces the same file by pulling each cable; tested on its own)."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.drivers.dynamixel import DynamixelCables
    from vertip.drivers.hwconfig import load_hardware_config
    from vertip.drivers.zeroing import Calibration

    cfg = load_hardware_config(hw, DEFAULT_GEOMETRY).dynamixel
    with DynamixelCables(cfg, DEFAULT_GEOMETRY) as bus:
        zero = bus.zero_here()
    cal = Calibration(
        servo_ids=cfg.servo_ids,
        zero_ticks=tuple(int(z) for z in zero),
        direction=tuple(c.direction for c in cfg.cables),
        spool_radius_mm=tuple(c.spool_radius_mm for c in cfg.cables),
        created_utc=datetime.now(UTC).isoformat(),
    )
    p = tmp / "cab.json"
    cal.save(p)
    return p


class Console:
    def __init__(self, hw: Path, cab: Path, tmp: Path) -> None:
        self.port = 18000 + random.randint(0, 9999)
        vertip = [sys.executable, "-m", "vertip.server.cli"]
        self.proc = subprocess.Popen(
            vertip
            + [
                "serve",
                "--hardware",
                str(hw),
                "--device-budget-ms",
                str(DEVICE_BUDGET_MS),
                "--camera-calibration",
                str(VIRTUAL_CALIBRATION_PATH),
                "--cable-calibration",
                str(cab),
                "--port",
                str(self.port),
                "--token",
                TOKEN,
                "--no-viser",
                "--recordings",
                str(tmp / "rec"),
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
        )
        self.output: list[str] = []
        self.step = "start"  # the test's current step, named in a failure
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                break
            self.output.append(line)
            if line.startswith("Vertip console"):
                break
        assert any(ln.startswith("Vertip console") for ln in self.output), "".join(self.output)
        self.http = httpx.Client(
            base_url=f"http://127.0.0.1:{self.port}", timeout=60, headers={"Authorization": f"Bearer {TOKEN}"}
        )
        # the operator holds the control lease and keeps its heartbeat (every motion lives on it)
        self.lease = self.post("/api/control/acquire", {"client_id": CLIENT, "name": "hardware test"})["lease"]
        self.http.headers["X-Lease"] = self.lease
        self._beat_stop = threading.Event()
        self._beat = threading.Thread(target=self._heartbeat, daemon=True)
        self._beat.start()

    def _heartbeat(self) -> None:
        with httpx.Client(
            base_url=f"http://127.0.0.1:{self.port}",
            timeout=10,
            headers={"Authorization": f"Bearer {TOKEN}", "X-Lease": self.lease},
        ) as h:
            while not self._beat_stop.wait(0.25):
                try:
                    h.post("/api/control/heartbeat")
                except httpx.HTTPError:
                    pass

    def status(self) -> dict:
        return self.http.get("/api/status").json()

    def post(self, path: str, body=None, expect: int = 200) -> dict:
        r = self.http.post(path, json=body)
        if r.status_code != expect:
            st = self.status()
            raise AssertionError(
                f"{path}: {r.status_code} {r.text[:300]}; fault {st.get('fault')}; events "
                f"{[e['message'] for e in st['events'][-6:]]}"
            )
        return r.json()

    def wait(self, pred, what: str, timeout_s: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.status()
            if pred(s):
                return s
            time.sleep(0.05)
        raise AssertionError(
            f"{what} not reached: state {s['state']}, fault {s.get('fault')}, events "
            f"{[e['message'] for e in s['events'][-5:]]}"
        )

    def wait_state(self, state: str, timeout_s: float = 20.0) -> dict:
        return self.wait(lambda s: s["state"] == state, state, timeout_s)

    def wait_run(self, run_id: str, timeout_s: float = 30.0, during=None) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            info = self.http.get(f"/api/runs/{run_id}").json()
            if during is not None:
                during()
            if info["state"] not in ("running", "pending", "approach"):
                return info
            time.sleep(0.05)
        raise AssertionError(f"run {run_id} still {info['state']}")

    def stop(self) -> str:
        self._beat_stop.set()
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # Ctrl-C: the console's own shutdown (torque off, pump off)
            try:
                out, _ = self.proc.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                out, _ = self.proc.communicate(timeout=5)
            self.output.append(out or "")
        self.http.close()
        return "".join(self.output)


def _suction_plan(c: Console) -> str:
    import cv2

    from vertip.core.suction.scenes import make_scene

    sc = make_scene(1, size=(320, 240))
    ok, png = cv2.imencode(".png", cv2.cvtColor(sc.image_rgb, cv2.COLOR_RGB2BGR))
    r = c.http.post("/api/suction/image", files={"file": ("pool.png", png.tobytes(), "image/png")})
    assert r.status_code == 201, r.text
    iid = r.json()["image_id"]
    px = [[0, 0], [320, 0], [320, 240], [0, 240]]
    mm = [[-30, -22], [30, -22], [30, 22], [-30, 22]]  # the image spans 60 x 44 mm of the work plane
    c.post("/api/suction/calibration", {"image_id": iid, "pixels": px, "rcm_mm": mm})
    v, u = np.argwhere(sc.pool_masks[0])[len(np.argwhere(sc.pool_masks[0])) // 2]
    plan = c.post("/api/suction/plan", {"image_id": iid, "seed_px": [float(u), float(v)]})
    assert plan["path_rcm_mm"], plan.get("warnings")
    return plan["plan_id"]


class Rig:
    """The emulator processes and the console process, shared by the tests of this module."""

    def __init__(self, tmp: Path) -> None:
        t0 = time.monotonic()
        self.bus, self.grbl, self.console = Emulator("dxl_bus"), Emulator("grbl"), None
        self.hw = _hardware_file(tmp, self.bus.port, self.grbl.port)
        self.cab = _cable_calibration(tmp, self.hw)
        self.cal = json.loads(self.cab.read_text())
        self.console = Console(self.hw, self.cab, tmp)
        self.t_up_s = time.monotonic() - t0

    def servo_ticks(self) -> np.ndarray:
        return np.array([v["position_ticks"] for v in self.bus.cmd("state").values()])

    def commanded_ticks(self, cables_mm) -> np.ndarray:
        tpm = 4096 / (2 * np.pi * np.array(self.cal["spool_radius_mm"]))
        return np.array(self.cal["zero_ticks"]) + np.array(self.cal["direction"]) * (np.array(cables_mm) - 0.2) * tpm

    def ready(self) -> None:
        c = self.console
        if c.status()["state"] != "READY":
            if c.status()["state"] == "DISABLED":
                c.post("/api/enable")
            c.post("/api/home")
            c.wait_state("READY")

    def close(self) -> tuple[str, dict, bool | None]:
        out = self.console.stop() if self.console is not None else ""
        servos = self.bus.cmd("state") if self.bus.proc.poll() is None else {}
        pump_on = self.grbl.cmd("state")["coolant"] if self.grbl.proc.poll() is None else None
        self.bus.close()
        self.grbl.close()
        return out, servos, pump_on


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    r = Rig(tmp_path_factory.mktemp("hw"))
    yield r
    out, servos, pump_on = r.close()
    # the console's own shutdown (Ctrl-C) leaves every servo torque-off and the pump off; if its
    # control process died instead, the servos' bus watchdog stopped them (torque on, goals locked)
    assert servos and all(not v["torque_on"] or v["bus_watchdog"] == 255 for v in servos.values()), (
        servos,
        out[-2000:],
    )
    assert pump_on is False


def _jog(rig: Rig, delta_mm) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """Jog and sample the status until the jog ends; returns (start tip, target, samples)."""
    c = rig.console
    start = np.asarray(c.status()["tip_mm"], float)
    jog = c.post("/api/jog", {"delta_mm": list(delta_mm), "speed_mm_s": 10.0})
    target = np.asarray(jog["target_mm"], float)
    samples, deadline = [], time.monotonic() + 15
    while time.monotonic() < deadline:
        s = c.status()
        samples.append(
            {
                "tip_mm": np.asarray(s["tip_mm"], float),
                "cables_mm": s["cables_mm"],
                "ticks": rig.servo_ticks(),
                "jogging": s["jogging"],
            }
        )
        if not s["jogging"] and len(samples) > 2:
            break
        time.sleep(0.05)
    return start, target, samples


def test_jog_target_is_held_after_the_jog(rig):
    """Once a jog ends, READY holds the jog's target (the loop before server/control/ let the hold
    fall back to ~1 mm from the start of a 4 mm jog)."""
    rig.ready()
    start, target, samples = _jog(rig, (4.0, 0.0, 0.0))
    time.sleep(1.0)
    tip = np.asarray(rig.console.status()["tip_mm"], float)
    assert np.linalg.norm(tip - target) <= 1.5, (
        f"jog target {target.round(2)} not held after the jog: tip {tip.round(2)} (started at {start.round(2)})"
    )


def test_console_on_emulated_devices_in_their_own_processes(rig):
    t0 = time.monotonic()
    c, bus, grbl = rig.console, rig.bus, rig.grbl
    if c.status()["state"] != "DISABLED":  # also when run alone (-k), before any other test
        c.post("/api/disable")
    s = c.wait_state("DISABLED", 10)
    assert s["mode"] == "hardware" and s["fault"] is None

    c.step = "enable"
    # enable: torque on every servo, bus watchdog armed (500 ms = 25 x 20 ms)
    assert c.post("/api/enable")["state"] == "ENABLED"
    servos = bus.cmd("state")
    assert all(v["torque_on"] and v["bus_watchdog"] == 25 for v in servos.values()), servos
    c.post("/api/home")
    c.wait_state("READY")
    # after disable -> enable -> home, READY shows while GRBL still runs the new $H
    # cycle (the slide was homed before); wait for the device itself
    deadline = time.monotonic() + 5
    while grbl.cmd("state")["state"] != "Idle" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert grbl.cmd("state")["state"] == "Idle"
    c.wait_state("READY")

    c.step = "jog"
    # jog 4 mm along x: the (virtual) camera sees the tip get there through the real servos
    ticks0, cables0 = rig.servo_ticks(), c.status()["cables_mm"]
    start, target, samples = _jog(rig, (4.0, 0.0, 0.0))
    best = min(samples, key=lambda k: np.linalg.norm(k["tip_mm"] - target))
    assert np.linalg.norm(best["tip_mm"] - target) < 1.5, (start, target, [k["tip_mm"].round(2) for k in samples])
    # the spools turned as far as the console commanded them to (how far depends on the closed loop's
    # path to the target: 6-18 ticks seen); a fixed tick count flaked in CI
    commanded = max(np.max(np.abs(rig.commanded_ticks(k["cables_mm"]) - rig.commanded_ticks(cables0))) for k in samples)
    turned = max(np.max(np.abs(k["ticks"] - ticks0)) for k in samples)
    assert commanded >= 3 and turned >= 0.6 * commanded, (commanded, turned)
    # what the camera saw is what the servos hold: measured ticks follow the commanded cables
    assert min(np.max(np.abs(k["ticks"] - rig.commanded_ticks(k["cables_mm"]))) for k in samples) < 4

    c.step = "closed-loop trajectory"
    # a closed-loop trajectory
    assert "oval" in c.http.get("/api/trajectories").json()["names"]
    run = c.post("/api/runs", {"name": "oval", "duration_s": 8.0, "loop": "closed"}, expect=201)  # paper: 20 s
    info = c.wait_run(run["run_id"], 40)
    assert info["state"] == "done", (info, c.status()["fault"])
    assert info["result"]["table"]["norm_mm"] < 3.0, info["result"]  # tracked through the whole chain
    c.wait_state("READY")

    c.step = "suction run"
    # a suction run: the pump (GRBL coolant pin) is on while sucking, off after
    plan_id = _suction_plan(c)
    coolant_seen = []
    run = c.post("/api/suction/start", {"plan_id": plan_id, "speed_mm_s": 30}, expect=201)
    info = c.wait_run(run["run_id"], 60, during=lambda: coolant_seen.append(grbl.cmd("state")["coolant"]))
    assert info["state"] == "done", (info, c.status()["fault"])
    assert any(coolant_seen) and not grbl.cmd("state")["coolant"]
    c.wait_state("READY")

    c.step = "GRBL alarm and reset"
    # GRBL hard limit at the device -> FAULT; reset (inside GRBL's 500 ms window) -> ENABLED; re-home
    grbl.cmd("trigger_alarm 1")
    s = c.wait_state("FAULT", 5)
    assert s["fault"]["kind"] == "slide" and "ALARM:1" in s["fault"]["detail"], s["fault"]
    assert c.post("/api/reset")["state"] == "ENABLED"
    for _ in range(100):  # GRBL's reset runs on its own (soft reset, banner): home once it is done
        r = c.http.post("/api/home")
        if r.status_code != 503 or "resetting" not in r.text:
            break
        time.sleep(0.05)
    assert r.status_code == 200, r.text
    c.wait_state("READY")

    assert all(v["watchdog_trips"] == 0 for v in bus.cmd("state").values())  # the console never went silent

    c.step = "servo overload"
    # servo overload at the device -> FAULT naming the servo error; the servo dropped torque
    bus.cmd("inject_hardware_error 3 32")
    s = c.wait_state("FAULT", 5)
    assert s["fault"]["kind"] == "servo" and "32" in s["fault"]["detail"], s["fault"]
    assert not bus.cmd("state")["3"]["torque_on"]
    r = c.http.post("/api/reset")
    assert r.status_code == 409  # the overload is latched until the servo is rebooted

    c.step = "servo reboot from the page"
    _reboot_from_the_page(c, bus)
    print(f"\nhardware serve test: console up in {rig.t_up_s:.1f} s, this test {time.monotonic() - t0:.1f} s")


def _reboot_from_the_page(c: Console, bus) -> None:
    """The operator's way out of a latched servo error: the page shows Reboot servos only for
    it, the reboot clears the error at the device, then Reset enables again."""
    from playwright.sync_api import sync_playwright

    c.post("/api/control/release")  # the page takes control when it is free
    c._beat_stop.set()
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path="/usr/bin/chromium", args=["--no-sandbox", "--disable-gpu"])
        try:
            page = b.new_page(viewport={"width": 1280, "height": 720})
            page.add_init_script("localStorage.setItem('vertip.scene', 'off')")
            page.goto(f"http://127.0.0.1:{c.port}/?token={TOKEN}")
            page.wait_for_function(
                "window.vertip && window.vertip.haveControl && window.vertip.state === 'FAULT'", timeout=20000
            )
            page.wait_for_selector("#btn-reboot:not([hidden]):not([disabled])", timeout=10000)
            assert page.is_visible("#btn-reboot") and "Reboot servos" in page.inner_text("#hint")
            assert page.is_disabled("#btn-home")
            page.click("#btn-reboot")
            page.wait_for_function(
                "document.getElementById('log').textContent.includes('servos rebooted')", timeout=10000
            )
            assert bus.cmd("state")["3"]["hardware_error"] == 0
            page.wait_for_selector("#btn-reset:not([disabled])", timeout=5000)
            page.click("#btn-reset")
            page.wait_for_function("window.vertip.state === 'ENABLED'", timeout=10000)
            assert page.is_hidden("#btn-reboot")  # only for a servo fault
        finally:
            b.close()
