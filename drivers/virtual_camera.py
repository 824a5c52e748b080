"""Cameras for a rig without its RealSense: ``VirtualCamera`` and ``AbsentCamera``.

``[camera] kind = "virtual"``: frames are rendered (drivers/sim/render.py) from the *measured*
cable displacements (the servos' last sync read) and the slide's last reported h, through the
ideal constant-curvature model (core.plant with the "ideal" scenario: no slack, lag or gravity).
The tracker, estimator and closed-loop controller then run end to end on real servo and slide
readings; what closes the loop is the model, not the robot's true shape. The camera pose is
the calibration the console loads (``--camera-calibration``), so tracker and renderer agree;
``drivers/virtual_camera_calibration.json`` holds a pose that sees the whole workspace.

``[camera] kind = "absent"``: ``latest()`` is always None and ``absent`` is True, so the
console can run open loop (servos, slide and pump only).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.types import D435_640x480, Frame, Intrinsics
from vertip.drivers.cameras import _Grabber
from vertip.drivers.hwconfig import RealSenseConfig
from vertip.drivers.interfaces import Slide

log = logging.getLogger(__name__)

VIRTUAL_CALIBRATION_PATH = Path(__file__).with_name("virtual_camera_calibration.json")

StateSource = Callable[[], "tuple[np.ndarray, float] | None"]
"""Returns (cable displacements q_mm per channel, insertion h_mm), or None before the first reading."""


def _intrinsics(width: int, height: int) -> Intrinsics:
    k = width / D435_640x480.width
    return Intrinsics(width, height, D435_640x480.fx * k, D435_640x480.fy * k, width / 2.0, height / 2.0)


class VirtualCamera(_Grabber):
    """RGB-D frames rendered at ``fps_hz`` from ``state_source()`` seen from ``pose_source()``."""

    absent = False
    virtual = True

    def __init__(
        self,
        config: RealSenseConfig,
        geometry: RobotGeometry,
        state_source: StateSource,
        *,
        pose_source: Callable[[], np.ndarray | None] = lambda: None,
        clock: Callable[[], float] = time.monotonic,
        seed: int = 0,
    ) -> None:
        super().__init__("virtual-camera", config.frame_timeout_s, clock)
        self.config = config
        self.geometry = geometry
        self.intrinsics = _intrinsics(config.width_px, config.height_px)
        self._state_source = state_source
        self._pose_source = pose_source
        self._seed = seed
        self._seq = 0
        self._running = False

    def open(self) -> None:
        """Start rendering frames on a background thread (idempotent)."""
        if self._running:
            return
        from vertip.core.plant import PcPlant, scenario_params
        from vertip.drivers.sim import default_camera_to_rcm
        from vertip.drivers.sim.render import RenderNoise, SceneRenderer

        pose = self._pose_source()
        pose = default_camera_to_rcm() if pose is None else np.asarray(pose, float)
        self._plant = PcPlant(self.geometry, scenario_params("ideal"))
        self._renderer = SceneRenderer(
            pose,
            intrinsics=self.intrinsics,
            noise=RenderNoise(depth_sigma_mm=0.5, depth_frame_bias_mm=0.0, centre_jitter_mm=0.0, hole_rate=0.0),
            # the layout's reference bead only on a rig whose mount has one ([camera] reference_marker)
            reference=self.geometry.markers.reference if self.config.reference_marker else None,
        )
        self._running = True
        self._start(self._grab)

    def render_once(self) -> Frame | None:
        """Render one frame from the current state (None if the source has no reading yet)."""
        state = self._state_source()
        if state is None:
            return None
        q_mm, h_mm = state
        plant_state = self._plant.reset(np.asarray(q_mm, float), float(h_mm))
        self._seq += 1
        rgb, depth = self._renderer.render(plant_state, np.random.default_rng([self._seed, self._seq]))
        return Frame(
            t_s=self._clock(),
            seq=self._seq,
            color_rgb=rgb,
            depth_mm=depth.astype(np.float32),
            intrinsics=self.intrinsics,
        )

    def _grab(self) -> None:
        period = 1.0 / self.config.fps_hz
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                frame = self.render_once()
            except Exception as exc:  # a source that fails is a missed frame, like a camera timeout
                frame = None
                log.debug("virtual camera: no state (%s)", exc)
            if frame is not None:
                self._publish(frame)
            else:
                self._missed("no cable/slide reading")
            next_t += period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        """Stop rendering (idempotent)."""
        self._running = False
        self._join()


class AbsentCamera:
    """No camera on this rig: never a frame. ``absent`` tells the console to run open loop."""

    absent = True
    virtual = False
    error = None

    def __init__(self, config: RealSenseConfig) -> None:
        self.config = config
        self.intrinsics = _intrinsics(config.width_px, config.height_px)

    def open(self) -> None:
        """Nothing to open."""

    def close(self) -> None:
        """Nothing to close."""

    def latest(self) -> Frame | None:
        """Always None: this rig has no tracking camera."""
        return None


def rig_state_source(actuators: object, slide: Slide) -> StateSource:
    """Measured state for ``VirtualCamera``: the actuators' last reading (no extra bus traffic)
    and the slide's last polled position (kept when the slide cannot report)."""
    last_h: list[float | None] = [None]

    def source() -> tuple[np.ndarray, float] | None:
        r = getattr(actuators, "last_reading", None)
        if r is None:
            return None
        peek = getattr(slide, "last_position_mm", None)  # side-effect free (GrblSlide)
        try:
            h = peek() if peek is not None else slide.state().position_mm
            if h is not None:
                last_h[0] = float(h)
        except Exception:
            pass
        h_mm = last_h[0]
        if h_mm is None:
            return None
        return np.asarray(r.position_mm, float), h_mm

    return source
