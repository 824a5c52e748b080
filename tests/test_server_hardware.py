"""The console on the real drivers against the drivers' wire emulators (Dynamixel bus, GRBL):
enable, home, then faults from the emulators end in FAULT with the safe state."""
import asyncio
from pathlib import Path

import httpx
import numpy as np

from fakes import TOKEN, wait_state
from vertip.core.config import DEFAULT_GEOMETRY
from vertip.drivers.emulators.rig import EmulatedRig
from vertip.drivers.hardware import make_hardware_rig
from vertip.drivers.hwconfig import load_hardware_config
from vertip.server.app import create_app
from vertip.server.config import ServerConfig
from vertip.server.pipeline import default_pipeline

EXAMPLE = Path(__file__).resolve().parent.parent / "drivers" / "hardware.example.toml"


def test_emulated_hardware_enable_home_and_faults(tmp_path):
    async def main():
        with EmulatedRig(load_hardware_config(EXAMPLE)) as emu:
            rig = make_hardware_rig(emu.config, DEFAULT_GEOMETRY, camera_source_factory=emu.camera_factory)
            rig.camera_to_rcm = np.eye(4)
            rig.after_open = rig.actuators.zero_here  # stands in for an explicit calibration file
            cfg = ServerConfig(rate_hz=20, viser=False, recordings_dir=tmp_path, token=TOKEN, camera_stale_s=2.0,
                               planner_process=False)
            app = create_app(cfg, rig=rig, pipeline=default_pipeline(DEFAULT_GEOMETRY, rig))
            async with app.router.lifespan_context(app):
                async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://t",
                                             headers={"Authorization": f"Bearer {TOKEN}"}, timeout=30) as c:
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
