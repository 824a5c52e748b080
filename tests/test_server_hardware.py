"""The console on the real drivers against the drivers' wire emulators (Dynamixel bus, GRBL):
enable, home, then faults from the emulators end in FAULT with the safe state."""

import asyncio
import dataclasses
from pathlib import Path

import httpx
import numpy as np
from fakes import TOKEN, wait_state

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.drivers.emulators.rig import EmulatedRig
from vertip.drivers.hardware import make_hardware_rig
from vertip.drivers.hwconfig import HardwareConfig, load_hardware_config
from vertip.server.app import create_app
from vertip.server.config import ServerConfig
from vertip.server.pipeline import default_pipeline

EXAMPLE = Path(__file__).resolve().parent.parent / "drivers" / "hardware.example.toml"

# The emulators run in this process and share its GIL. On a loaded 2-core machine (CI runs the
# whole suite on one) the process gets a fraction of a core, and an OS-preempted GIL holder stalls
# every thread at once: a 10 ms sleeper thread here measured stalls of 0.3-1.8 s at load ~12 (a
# separate process none). That misses the bounds sized for a real rig, each seen as a FAULT at
# DISABLED: the slide's status age (driver 0.5 s, console 0.3 s) and the actuators' 2 late ticks.
# This test checks the fault paths, not timing, so every such bound is STALL_S here.
STALL_S = 3.0


def _stall_tolerant(hw: HardwareConfig) -> tuple[HardwareConfig, dict[str, float]]:
    """``hw`` and ServerConfig fields with the timing bounds widened to ``STALL_S``."""
    hw = dataclasses.replace(
        hw,
        slide=dataclasses.replace(hw.slide, status_timeout_s=STALL_S),
        # the emulated servos drop torque after this much bus silence (2540 ms is the register's max)
        dynamixel=dataclasses.replace(hw.dynamixel, bus_watchdog_ms=2540),
        camera=dataclasses.replace(hw.camera, frame_timeout_s=STALL_S),
    )
    server = {
        "device_budget_s": STALL_S,
        "action_budget_s": 3 * STALL_S,
        "slide_status_max_age_s": STALL_S,
        "camera_stale_s": STALL_S,
        "camera_first_frame_s": 2 * STALL_S,
    }
    return hw, server


def test_emulated_hardware_enable_home_and_faults(tmp_path):
    async def main():
        with EmulatedRig(load_hardware_config(EXAMPLE)) as emu:
            hw, bounds = _stall_tolerant(emu.config)
            rig = make_hardware_rig(hw, DEFAULT_GEOMETRY, camera_source_factory=emu.camera_factory)
            rig.camera_to_rcm = np.eye(4)
            rig.after_open = rig.actuators.zero_here  # stands in for an explicit calibration file
            cfg = ServerConfig(
                rate_hz=20, viser=False, recordings_dir=tmp_path, token=TOKEN, planner_process=False, **bounds
            )
            app = create_app(cfg, rig=rig, pipeline=default_pipeline(DEFAULT_GEOMETRY, rig))
            async with app.router.lifespan_context(app):
                async with httpx.AsyncClient(
                    transport=httpx.ASGITransport(app=app),
                    base_url="http://t",
                    headers={"Authorization": f"Bearer {TOKEN}"},
                    timeout=30,
                ) as c:
                    s = (await c.get("/api/status")).json()
                    assert s["mode"] == "hardware" and s["state"] == "DISABLED", s["fault"]
                    r = await c.post("/api/enable")
                    assert r.status_code == 200 and r.json()["state"] == "ENABLED", r.text
                    assert any(srv.torque_on for srv in emu.bus.servos.values())
                    assert (await c.post("/api/home")).status_code == 200
                    await wait_state(c, "READY", timeout_s=10)
                    emu.grbl.trigger_alarm(1)  # hard limit
                    s = await wait_state(c, "FAULT", timeout_s=5)
                    assert s["fault"]["kind"] in ("slide", "device") and not emu.grbl.coolant
                    assert any(srv.torque_on for srv in emu.bus.servos.values())  # torque kept
                    sid = sorted(emu.bus.servos)[0]
                    emu.bus.inject_hardware_error(sid, 0x20)  # overload
                    for _ in range(40):
                        if not any(srv.torque_on for srv in emu.bus.servos.values()):
                            break
                        await asyncio.sleep(0.05)
                    r = await c.post("/api/reset")
                    assert r.status_code == 409  # the servo error is still there

    asyncio.run(main())
