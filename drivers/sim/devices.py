"""Sim drivers implementing drivers/interfaces.py over a shared SimWorld.

They raise the same typed errors as the real backends: CommunicationError for timeouts and
silent servos, DeviceError for faults/alarms and use before open(), InvalidInputError for NaN.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from vertip.core.errors import CommunicationError, DeviceError, InvalidInputError
from vertip.core.plant import PlantState
from vertip.core.types import D435_640x480, Frame, Intrinsics
from vertip.drivers.interfaces import CableReading, SlideState

from .render import SceneRenderer
from .world import SimWorld

# A frame due for rendering: (n, plant state, capture time, hidden markers, NaN depth).
_Job = tuple[int, PlantState, float, frozenset[str], bool]


class _Device:
    def __init__(self, world: SimWorld):
        self._w = world
        self._open = False

    def _check(self, what: str) -> None:
        if not self._open:
            raise DeviceError(f"sim {what} is not open")

    def open(self) -> None:
        self._open = True


class SimCableActuators(_Device):
    """Six XM430 channels on spools. Positions are cable displacements (mm, + = released)."""

    def __init__(self, world: SimWorld, *, travel_mm: float | None = None):
        super().__init__(world)
        self.n_channels = world.geometry.n_cables
        self.servo_ids = tuple(range(1, self.n_channels + 1))
        self.reboots: list[tuple[int, ...]] = []
        self.travel_mm = float(travel_mm if travel_mm is not None else world.geometry.cable_travel_mm)
        self.timeouts = 0
        self._last_read: tuple[float, np.ndarray] | None = None

    def _bus(self) -> None:
        self._check("cable actuators")
        w = self._w
        if w.faults.take_timeout():
            self.timeouts += 1
            raise CommunicationError("sim servo bus: read timeout (no status packet)")
        if w.faults.lost_servos:
            ch = sorted(w.faults.lost_servos)
            raise CommunicationError(f"sim servo bus: channel(s) {ch} not responding")

    def close(self) -> None:
        """Torque off and close."""
        with self._w.lock:
            self._w.advance()
            self._w.torque_on = False
            self._open = False

    def set_torque(self, on: bool) -> None:
        """Torque on or off; CommunicationError on a simulated bus fault."""
        with self._w.lock:
            self._w.advance()
            self._bus()
            self._w.torque_on = bool(on)

    def write_displacements(self, q_mm: np.ndarray) -> np.ndarray:
        """Command cable displacements (mm, + = released, one per channel); returns what was sent:
        clipped to +-travel_mm and quantised to the servo tick. NaN/inf or a wrong shape: InvalidInputError,
        nothing sent."""
        q = np.asarray(q_mm, dtype=float)
        if q.shape != (self.n_channels,):
            raise InvalidInputError(f"q_mm must have shape ({self.n_channels},), got {q.shape}")
        if not np.all(np.isfinite(q)):
            raise InvalidInputError("q_mm contains NaN or infinity; nothing was sent")
        sent: np.ndarray = np.clip(q, -self.travel_mm, self.travel_mm)
        step = self._w.plant.params.mm_per_tick if hasattr(self._w.plant, "params") else 0.0
        if step > 0:
            sent = np.round(sent / step) * step
        with self._w.lock:
            self._w.advance()
            self._bus()
            self._w.q_goal = sent.copy()
        return sent

    def reboot(self, ids: Iterable[int] | None = None) -> dict[int, int]:
        """Torque off; a "lost" servo (``Faults.lose_servo``) stays silent; no hardware errors in sim."""
        ids = self.servo_ids if ids is None else tuple(int(i) for i in ids)
        bad = [i for i in ids if i not in self.servo_ids]
        if bad:
            raise InvalidInputError(f"reboot: servo id(s) {bad} are not on this bus (ids {list(self.servo_ids)})")
        with self._w.lock:
            self._w.advance()
            self._check("cable actuators")
            lost = sorted(i for i in ids if i - 1 in self._w.faults.lost_servos)
            if lost:
                raise CommunicationError(f"sim servo bus: servo(s) {lost} did not answer after reboot")
            self._w.torque_on = False
            self._w.faults.overloaded.difference_update(i - 1 for i in ids)  # a reboot clears the latch
            self.reboots.append(ids)
        return {i: 0 for i in ids}

    def read(self) -> CableReading:
        """Held cable positions (mm), velocity (mm/s, from the last read), current (mA), temperature (C)
        and hardware-error bytes at the world clock."""
        with self._w.lock:
            now = self._w.advance()
            self._bus()
            pos = self._w.q_held.copy()
        vel = np.zeros_like(pos)
        if self._last_read is not None and now > self._last_read[0]:
            vel = (pos - self._last_read[1]) / (now - self._last_read[0])
        self._last_read = (now, pos)
        current = 40.0 + 35.0 * np.abs(pos) if self._w.torque_on else np.zeros_like(pos)
        hw = tuple(0x20 if i in self._w.faults.overloaded else 0 for i in range(self.n_channels))
        return CableReading(
            t_s=now,
            position_mm=pos,
            velocity_mm_s=vel,
            current_ma=current,
            temperature_c=np.full_like(pos, 36.0),
            hardware_error=hw,
            torque_on=self._w.torque_on,
        )


class SimSlide(_Device):
    """GRBL-like insertion slide: homing required, soft travel limits, feed-rate bound."""

    def __init__(self, world: SimWorld, *, max_feed_mm_s: float = 50.0, homing_feed_mm_s: float = 15.0):
        super().__init__(world)
        g = world.geometry
        self.travel_mm = (g.slide_min_mm, g.slide_max_mm)
        self.max_feed_mm_s = float(max_feed_mm_s)
        self.homing_feed_mm_s = float(homing_feed_mm_s)

    def _port(self) -> None:
        self._check("slide")
        if self._w.faults.take_timeout():
            raise CommunicationError("sim slide: no 'ok' from GRBL within timeout")

    def close(self) -> None:
        """Stop where the slide is and close."""
        with self._w.lock:
            self._w.advance()
            self._w.slide_target = self._w.slide_pos
            self._open = False

    def home(self) -> None:
        """Start a homing cycle toward slide_min_mm at the homing feed (state() reads "homing")."""
        with self._w.lock:
            self._w.advance()
            self._port()
            w = self._w
            w.slide_hold = False
            w.slide_homing = True
            w.slide_homed = False
            w.slide_target = self.travel_mm[0]
            w.slide_feed = self.homing_feed_mm_s

    def move_to(self, h_mm: float, feed_mm_s: float) -> float:
        """Move to ``h_mm`` (mm along the insertion axis, clamped to the travel) at ``feed_mm_s`` (capped);
        returns the clamped target. DeviceError when not homed or in feed hold."""
        h, f = float(h_mm), float(feed_mm_s)
        if not (math.isfinite(h) and math.isfinite(f)) or f <= 0:
            raise InvalidInputError(f"move_to needs finite h and feed > 0, got h={h_mm!r}, feed={feed_mm_s!r}")
        with self._w.lock:
            self._w.advance()
            self._port()
            w = self._w
            if not w.slide_homed:
                raise DeviceError("sim slide: not homed (alarm: homing required)")
            if w.slide_hold:
                raise DeviceError("sim slide: in feed hold; reset() first")
            target = min(max(h, self.travel_mm[0]), self.travel_mm[1])
            w.slide_target = target
            w.slide_feed = min(f, self.max_feed_mm_s)
            return target

    def feed_hold(self) -> None:
        """Stop at once and hold (GRBL's ``!``); reset() leaves the hold."""
        with self._w.lock:
            self._w.advance()
            self._w.slide_hold = True
            self._w.slide_target = self._w.slide_pos

    def reset(self) -> None:
        """Leave feed hold; the slide stays where it is (homing is kept)."""
        with self._w.lock:
            self._w.advance()
            self._port()
            self._w.slide_hold = False
            self._w.slide_target = self._w.slide_pos

    def state(self) -> SlideState:
        """Position (mm), status (homing/unhomed/hold/moving/idle) and homed flag at the world clock."""
        with self._w.lock:
            now = self._w.advance()
            w = self._w
            if w.slide_homing:
                status = "homing"
            elif not w.slide_homed:
                status = "unhomed"
            elif w.slide_hold:
                status = "hold"
            elif abs(w.slide_target - w.slide_pos) > 1e-6:
                status = "moving"
            else:
                status = "idle"
            return SlideState(t_s=now, position_mm=w.slide_pos, status=status, homed=w.slide_homed)


class SimPump(_Device):
    """Suction pump: on or off (``world.pump_on``)."""

    def close(self) -> None:
        """Pump off and close."""
        self._w.pump_on = False
        self._open = False

    def set(self, on: bool) -> None:
        """Pump on or off."""
        self._check("pump")
        self._w.pump_on = bool(on)

    def is_on(self) -> bool:
        """Whether the pump runs."""
        return self._w.pump_on


class SimCamera(_Device):
    """Eye-to-hand RGB-D camera. Frame n is captured at t0 + n/fps and delivered ``latency_s`` later;
    a deterministic fraction ``drop_rate`` of frames never arrives.

    Default (``threaded=False``): ``latest()`` renders lazily on the caller's thread and caches, so
    a manual clock can run the sim faster than real time. ``threaded=True``: like a real camera
    driver, a grabber thread renders each frame when it is due on the world clock and ``latest()``
    only returns the newest ready frame (never renders). Same frames, same faults, in both modes.
    """

    MAX_WAIT_S = 0.01  # grabber poll bound: a clock may jump (manual clocks) or faults may change

    def __init__(
        self,
        world: SimWorld,
        renderer: SceneRenderer,
        *,
        latency_s: float = 0.03,
        drop_rate: float = 0.0,
        threaded: bool = False,
    ):
        super().__init__(world)
        self.renderer = renderer
        self.intrinsics: Intrinsics = renderer.intrinsics
        self.latency_s = float(latency_s)
        self.drop_rate = float(drop_rate)
        self.threaded = bool(threaded)
        self.render_cpu_s: deque[float] = deque(maxlen=1024)  # thread CPU time of each render
        self.frames_rendered = 0
        self._cache: Frame | None = None
        self._drop_memo: dict[tuple[int, float], bool] = {}
        self._slot = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._fatal: Exception | None = None
        # threaded: called before each render; the console sets it to wait (bounded) until its
        # control thread is between ticks, so a render never competes with a tick for the GIL
        self.render_gate: Callable[[], Any] | None = None

    def open(self) -> None:
        """Start delivering frames (and the grabber thread when ``threaded``)."""
        self._open = True
        if self.threaded and self._thread is None:
            self._stop.clear()
            self._fatal = None
            self._thread = threading.Thread(target=self._grab, name="sim-camera", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop delivering frames; joins the grabber thread."""
        self._open = False
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)

    def _dropped(self, n: int) -> bool:
        if self.drop_rate <= 0 or n == 0:
            return False
        # every tick asks about the same few frames, and a seeded Generator costs ~20 us to make
        key = (n, self.drop_rate)
        hit = self._drop_memo.get(key)
        if hit is None:
            if len(self._drop_memo) > 64:
                self._drop_memo.clear()
            hit = self._drop_memo[key] = bool(np.random.default_rng([self._w.seed, 7, n]).random() < self.drop_rate)
        return hit

    def _due(self) -> _Job | None:
        """The newest delivered frame newer than the cached one, snapshotted under the world lock:
        (n, plant state, capture time, hidden markers, NaN depth), or None."""
        w = self._w
        with w.lock:
            now = w.advance()
            t_cap = now - self.latency_s
            if w.faults.camera_stopped_at is not None:
                t_cap = min(t_cap, w.faults.camera_stopped_at - self.latency_s)
            n = math.floor((t_cap - w.t0) * w.fps + 1e-9)
            while n > 0 and (self._dropped(n) or n not in w.snapshots):
                n -= 1
            if n < 0 or n not in w.snapshots:
                return None
            if self._cache is not None and self._cache.seq >= n:
                return None
            t_frame = w.frame_time(n)
            return n, w.snapshots[n], t_frame, w.faults.hidden_at(t_frame), w.faults.nan_at(t_frame)

    def _render(self, job: _Job) -> Frame:
        n, state, t_frame, hidden, nan = job
        c0 = time.thread_time()
        rgb, depth = self.renderer.render(
            state, np.random.default_rng([self._w.seed, 11, n]), hidden=hidden, nan_depth=nan
        )
        self.render_cpu_s.append(time.thread_time() - c0)
        self.frames_rendered += 1
        return Frame(t_s=t_frame, seq=n, color_rgb=rgb, depth_mm=depth, intrinsics=self.intrinsics)

    def latest(self) -> Frame | None:
        """The newest delivered RGB-D frame (depth mm, camera frame), None before the first or when closed;
        a stopped grabber's error is raised here."""
        if not self._open:
            return None
        if self.threaded:
            if self._fatal is not None:
                raise self._fatal
            with self._slot:
                return self._cache
        job = self._due()
        if job is not None:
            self._cache = self._render(job)
        return self._cache

    def _grab(self) -> None:
        w = self._w
        try:
            while not self._stop.is_set():
                if self.render_gate is not None:
                    self.render_gate()
                job = self._due()
                if job is not None:
                    frame = self._render(job)
                    with self._slot:
                        self._cache = frame
                # sleep until the next frame is delivered (bounded: the clock may not be real time)
                t_cap = w.now() - self.latency_s
                t_next = w.frame_time(math.floor((t_cap - w.t0) * w.fps + 1e-9) + 1) + self.latency_s
                self._stop.wait(min(max(t_next - w.now(), 0.001), self.MAX_WAIT_S))
        except Exception as exc:  # keep it for latest(): a dead grabber must not look like a stalled one
            self._fatal = DeviceError(f"sim camera grabber stopped: {exc!r}")


class SimEndoscope(_Device):
    """Colour-only top view of the work plane. ``overlay(rgb, tip_mm, t_s)`` is the suction-field
    hook: it draws the whole view, nozzle included; without it a grey disk marks the tip."""

    def __init__(self, world: SimWorld, *, intrinsics: Intrinsics = D435_640x480, mm_per_px: float = 0.25):
        super().__init__(world)
        self.intrinsics = intrinsics
        self.mm_per_px = mm_per_px
        self.overlay: Callable[[np.ndarray, np.ndarray, float], None] | None = None
        self._seq = 0

    def close(self) -> None:
        """Stop delivering frames."""
        self._open = False

    def latest(self) -> Frame | None:
        """A fresh top view (colour only; ``mm_per_px`` on the work plane) at the world clock, None when closed."""
        if not self._open:
            return None
        import cv2

        with self._w.lock:
            now = self._w.advance()
            tip = self._w.plant.state.seg_tips_mm[-1].copy()
        k = self.intrinsics
        rgb = np.empty((k.height, k.width, 3), np.uint8)
        rgb[:] = (176, 120, 110)
        if self.overlay is not None:  # the overlay draws the field and the nozzle in it
            self.overlay(rgb, tip, now)
        else:
            u = int(round(k.cx + tip[0] / self.mm_per_px))
            v = int(round(k.cy + tip[1] / self.mm_per_px))
            cv2.circle(rgb, (u, v), 14, (200, 200, 205), -1)
        self._seq += 1
        return Frame(t_s=now, seq=self._seq, color_rgb=rgb, depth_mm=None, intrinsics=k)
