"""Wire-level emulators of the rig's devices, for tests and ``vertip doctor --emulate``.

Each serial emulator owns a pseudo-terminal: the real driver (unmodified dynamixel-sdk,
pyserial) opens ``emulator.port`` by path. Emulators run in a background thread; ``stop()``
is clean and idempotent. Faults are injected on demand (see each class).
"""
from .dxl_bus import DynamixelBusEmulator, ServoModel
from .grbl import GrblEmulator

__all__ = ["DynamixelBusEmulator", "ServoModel", "GrblEmulator"]
