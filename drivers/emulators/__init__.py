"""Wire-level emulators of the rig's devices, for tests and ``vertip doctor --emulate``.

Each serial emulator owns a pseudo-terminal: the real driver (unmodified dynamixel-sdk,
pyserial) opens ``emulator.port`` by path. Emulators run in a background thread; ``stop()``
is clean and idempotent. Faults are injected on demand (see each class).
Each also runs in its own process on a pty (``python -m vertip.drivers.emulators.dxl_bus`` /
``.grbl``; see ``process.py``), which is how the serve-level hardware test uses them.
"""

from typing import Any

__all__ = ["DynamixelBusEmulator", "ServoModel", "GrblEmulator"]


def __getattr__(name: str) -> Any:
    # lazy, so ``python -m vertip.drivers.emulators.dxl_bus`` does not import itself twice
    if name in ("DynamixelBusEmulator", "ServoModel"):
        from . import dxl_bus

        return getattr(dxl_bus, name)
    if name == "GrblEmulator":
        from .grbl import GrblEmulator

        return GrblEmulator
    raise AttributeError(name)
