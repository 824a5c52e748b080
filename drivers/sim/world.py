"""Shared simulated world: the plant integrated lazily up to ``clock()``, frame snapshots, faults.

Every sim driver calls :meth:`SimWorld.advance` first, so the world runs in real time under the
server (clock = time.monotonic) and faster than real time under a manual clock (benchmarks,
tests). Thread-safe: the server calls the camera from a worker thread.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import InvalidInputError
from vertip.core.plant import PcPlant, Plant, PlantState
from vertip.core.types import MARKERS

MAX_STEP_S = 0.025  # the lag is integrated exactly; only hysteresis sees the step
SNAPSHOTS_KEPT = 64


@dataclass
class Faults:
    """Fault injection. Times are on the world clock; ``clear()`` removes every fault."""

    world: SimWorld
    occlusions: dict[str, tuple[float, float]] = field(default_factory=dict)
    camera_stopped_at: float | None = None
    lost_servos: set[int] = field(default_factory=set)
    serial_timeouts: int = 0
    nan_until: tuple[float, float] | None = None
    overloaded: set[int] = field(default_factory=set)  # channels latched in hardware error (bit 5)

    def occlude(self, marker: str, duration_s: float) -> None:
        """Hide a marker from the camera for duration_s from now."""
        if marker not in MARKERS:
            raise InvalidInputError(f"unknown marker {marker!r}; markers are {MARKERS}")
        if not (duration_s >= 0 and math.isfinite(duration_s)):
            raise InvalidInputError(f"duration_s must be >= 0, got {duration_s}")
        now = self.world.now()
        self.occlusions[marker] = (now, now + float(duration_s))

    def stop_camera(self) -> None:
        """The camera stops delivering new frames (latest() keeps returning the last one)."""
        self.camera_stopped_at = self.world.now()

    def lose_servo(self, channel: int) -> None:
        """A servo stops answering: its cable freezes and every bus call raises CommunicationError."""
        if not 0 <= int(channel) < self.world.geometry.n_cables:
            raise InvalidInputError(f"channel must be in 0..{self.world.geometry.n_cables - 1}, got {channel}")
        self.lost_servos.add(int(channel))

    def overload(self, channel: int) -> None:
        """A servo latches an overload hardware error (status bit 5, as an XM430 does) and drops its
        torque; only a reboot clears it (``clear()`` does not: the servo keeps it until rebooted)."""
        if not 0 <= int(channel) < self.world.geometry.n_cables:
            raise InvalidInputError(f"channel must be in 0..{self.world.geometry.n_cables - 1}, got {channel}")
        self.overloaded.add(int(channel))

    def serial_timeout(self, n_calls: int = 1) -> None:
        """The next n_calls actuator/slide calls time out (CommunicationError)."""
        self.serial_timeouts += int(n_calls)

    def nan_measurement(self, duration_s: float = 1.0) -> None:
        """Frames captured during duration_s carry NaN depth everywhere (a broken depth stream)."""
        now = self.world.now()
        self.nan_until = (now, now + float(duration_s))

    def clear(self) -> None:
        """Remove every fault but latched overloads (a servo keeps those until rebooted)."""
        self.occlusions.clear()
        self.camera_stopped_at = None
        self.lost_servos.clear()
        self.serial_timeouts = 0
        self.nan_until = None

    # ---- queries used by the drivers ------------------------------------------------------
    def hidden_at(self, t_s: float) -> frozenset[str]:
        """Markers occluded at world time ``t_s`` (s)."""
        # a copy: another thread (API, camera grabber) may add an occlusion meanwhile
        return frozenset(m for m, (a, b) in list(self.occlusions.items()) if a <= t_s < b)

    def nan_at(self, t_s: float) -> bool:
        """Whether a frame captured at ``t_s`` (s) has NaN depth."""
        return self.nan_until is not None and self.nan_until[0] <= t_s < self.nan_until[1]

    def take_timeout(self) -> bool:
        """Consume one pending serial timeout: True if this call should time out."""
        if self.serial_timeouts > 0:
            self.serial_timeouts -= 1
            return True
        return False


class SimWorld:
    """Plant + actuator goals + slide kinematics, advanced lazily to clock()."""

    def __init__(
        self,
        geometry: RobotGeometry,
        plant: Plant | None = None,
        *,
        clock: Callable[[], float],
        camera_fps: float = 20.0,
        seed: int = 0,
    ):
        if not (camera_fps > 0 and math.isfinite(camera_fps)):
            raise InvalidInputError(f"camera_fps must be > 0, got {camera_fps}")
        self.geometry = geometry
        self.plant = plant or PcPlant(geometry)
        self.clock = clock
        self.seed = int(seed)
        self.fps = float(camera_fps)
        self.lock = threading.RLock()
        self.t0 = float(clock())
        self.t = self.t0
        self.q_goal = np.zeros(geometry.n_cables)
        self.q_held = np.zeros(geometry.n_cables)  # what the servos actually hold (lost ones freeze)
        self.torque_on = False
        self.slide_pos = geometry.slide_min_mm
        self.slide_target = self.slide_pos
        self.slide_feed = 10.0
        self.slide_homing = False
        self.slide_homed = False
        self.slide_hold = False
        self.pump_on = False
        self.faults = Faults(self)
        self.snapshots: dict[int, PlantState] = {}
        self.plant.reset(self.q_held, self.slide_pos)
        self.snapshots[0] = self.plant.state
        # wall seconds each thread spent in advance() (physics, or waiting for another thread's):
        # the console's tick subtracts its own share, a cost a real rig does not have
        self._physics_s: dict[int, float] = {}

    def physics_s(self) -> float:
        """Wall seconds the calling thread has spent in :meth:`advance` so far."""
        return self._physics_s.get(threading.get_ident(), 0.0)

    def now(self) -> float:
        """The world clock (s)."""
        return float(self.clock())

    def frame_time(self, n: int) -> float:
        """Capture time (s, world clock) of camera frame ``n``."""
        return self.t0 + n / self.fps

    def _step(self, dt: float) -> None:
        if self.slide_homing or not self.slide_hold:
            d = self.slide_target - self.slide_pos
            move = min(abs(d), self.slide_feed * dt)
            self.slide_pos += math.copysign(move, d)
            if self.slide_homing and abs(self.slide_target - self.slide_pos) < 1e-9:
                self.slide_homing, self.slide_homed = False, True
        for ch in range(self.geometry.n_cables):
            if ch not in self.faults.lost_servos:
                self.q_held[ch] = self.q_goal[ch] if self.torque_on else 0.0
        self.plant.step(self.q_held, self.slide_pos, dt)

    def advance(self) -> float:
        """Integrate the plant up to clock(); record the state at every frame capture time."""
        t0 = time.perf_counter()
        try:
            return self._advance()
        finally:
            me = threading.get_ident()
            self._physics_s[me] = self._physics_s.get(me, 0.0) + time.perf_counter() - t0

    def _advance(self) -> float:
        with self.lock:
            now = self.now()
            if now - self.t > 2.0:  # long idle: settle in one big step, then resume fine steps
                self._step(now - 1.0 - self.t)
                self.t = now - 1.0
            while self.t < now - 1e-12:
                n_next = math.floor((self.t - self.t0) * self.fps + 1e-9) + 1
                t_frame = self.frame_time(n_next)
                t_to = min(now, t_frame, self.t + MAX_STEP_S)
                self._step(t_to - self.t)
                self.t = t_to
                if abs(self.t - t_frame) < 1e-9:
                    self.snapshots[n_next] = self.plant.state
                    if len(self.snapshots) > SNAPSHOTS_KEPT:
                        for k in sorted(self.snapshots)[: len(self.snapshots) - SNAPSHOTS_KEPT]:
                            del self.snapshots[k]
            return now

    def ground_truth(self) -> dict[str, Any]:
        """True state at the world clock: segment tips (mm, RCM), tip angle (deg), psi (rad), slide h (mm),
        marker centres (mm, RCM)."""
        with self.lock:
            self.advance()
            s = self.plant.state
            return {
                "t_s": self.t,
                "seg_tips_mm": s.seg_tips_mm.copy(),
                "tip_mm": s.seg_tips_mm[-1].copy(),
                "tip_angle_deg": s.tip_angle_deg,
                "psi_true": s.psi_true.copy(),
                "h_true_mm": s.h_true_mm,
                "markers_mm": {k: v.copy() for k, v in s.markers_mm.items()},
                "q_held_mm": self.q_held.copy(),
                "slide_mm": self.slide_pos,
            }
