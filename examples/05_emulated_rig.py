"""Drive the rig's real drivers against wire-level emulators: no robot, no USB adapters.

``EmulatedRig`` starts a Dynamixel servo bus and a GRBL board on pseudo-terminals, preset
from the example hardware file; the unmodified drivers (dynamixel-sdk, pyserial) open them by
path. This enables torque, pulls the cables to a bent pose, homes and moves the slide, and
reads back what the devices report.

    python examples/05_emulated_rig.py
"""

from __future__ import annotations

import time

import numpy as np

from vertip.core import DEFAULT_GEOMETRY, cables_from_config, ik_vertical
from vertip.drivers.dynamixel import DynamixelCables
from vertip.drivers.emulators.rig import EmulatedRig
from vertip.drivers.grbl import GrblSlide
from vertip.drivers.hwconfig import EXAMPLE_PATH, load_hardware_config


def main() -> None:
    g = DEFAULT_GEOMETRY
    target = ik_vertical(g, [20.0, 10.0, g.work_plane_z_mm])  # tip target, RCM frame, mm
    q_mm = cables_from_config(g, target.psi_rad)
    with EmulatedRig(load_hardware_config(EXAMPLE_PATH, g)) as emu:
        with DynamixelCables(emu.config.dynamixel, g) as cables, GrblSlide(emu.config.slide) as slide:
            cables.zero_here()  # stands in for a calibration file
            cables.set_torque(True)
            sent = cables.write_displacements(q_mm)  # what was actually sent, after clamping
            slide.home()  # returns at once; the slide reports "homing" until it is done
            deadline = time.monotonic() + 10.0
            while not slide.state().homed and time.monotonic() < deadline:
                time.sleep(0.05)
            slide.move_to(float(target.h_mm), 20.0)  # mm, mm/s
            while abs(slide.state().position_mm - float(target.h_mm)) > 0.05 and time.monotonic() < deadline:
                time.sleep(0.05)
            time.sleep(0.3)  # the emulated servos move at their profile speed
            reading = cables.read()
            print(f"cables sent {np.round(sent, 3).tolist()} mm")
            print(
                f"cables read {np.round(reading.position_mm, 3).tolist()} mm, "
                f"currents {np.round(reading.current_ma, 0).tolist()} mA"
            )
            print(f"slide at {slide.state().position_mm:.2f} mm (target {float(target.h_mm):.2f} mm)")
            cables.set_torque(False)


if __name__ == "__main__":
    main()
