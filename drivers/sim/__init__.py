"""Simulated rig: plant + RGB-D camera + sim drivers behind drivers/interfaces.py.

    rig = make_sim_rig(geometry, scenario="paper", seed=0, clock=time.monotonic)

Scenarios: ``ideal``, ``paper``, ``harsh``, ``cosserat`` (Cosserat-rod plant), ``random:SEED``
(a member of the randomised plant family); see :mod:`vertip.core.plants.registry`.

The default sim camera (eye-to-hand) sits ~350 mm beside and slightly below the robot, looking
at the middle of the workspace with image-down along +z_RCM; see :func:`default_camera_to_rcm`.
``rig.camera_to_rcm`` is the calibration the system would have (the true pose perturbed by the
scenario's calibration error); ``rig.true_camera_to_rcm`` is the truth.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypedDict

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.plant import Plant, PlantParams
from vertip.core.plants.registry import FIXED_SCENARIOS, make_plant, parse_scenario
from vertip.core.types import D435_640x480, Intrinsics
from vertip.drivers.interfaces import Rig

from .devices import SimCableActuators, SimCamera, SimEndoscope, SimPump, SimSlide
from .render import RenderNoise, SceneRenderer, look_at
from .world import Faults, SimWorld

__all__ = ["make_sim_rig", "SimRig", "default_camera_to_rcm", "SCENARIOS", "SimWorld", "Faults"]

SCENARIOS = FIXED_SCENARIOS  # plus "random:SEED"; see vertip.core.plants.registry


class _CameraSpec(TypedDict):
    calib_mm: float
    calib_deg: float
    latency_s: float
    drop_rate: float
    noise: RenderNoise


# Calibration error (translation mm, rotation deg) and camera timing per scenario.
_SCENARIO_CAMERA: dict[str, _CameraSpec] = {
    "ideal": dict(
        calib_mm=0.0,
        calib_deg=0.0,
        latency_s=0.0,
        drop_rate=0.0,
        noise=RenderNoise(depth_sigma_mm=0.0, depth_frame_bias_mm=0.0, centre_jitter_mm=0.0, hole_rate=0.0),
    ),
    "paper": dict(calib_mm=0.3, calib_deg=0.04, latency_s=0.03, drop_rate=0.02, noise=RenderNoise()),
    "harsh": dict(
        calib_mm=0.8,
        calib_deg=0.12,
        latency_s=0.06,
        drop_rate=0.08,
        noise=RenderNoise(depth_sigma_mm=2.5, depth_frame_bias_mm=0.5, centre_jitter_mm=0.2, hole_rate=0.08),
    ),
}


def default_camera_to_rcm() -> np.ndarray:
    """Camera 4x4 pose in the RCM frame: eye at (70, -330, 190) mm looking at (0, 0, 120)."""
    return look_at((70.0, -330.0, 190.0), (0.0, 0.0, 120.0), (0.0, 0.0, 1.0))


def _perturb(h: np.ndarray, rng: np.random.Generator, mm: float, deg: float) -> np.ndarray:
    import cv2

    out = h.copy()
    rvec = rng.normal(size=3)
    rvec *= math.radians(deg) / max(float(np.linalg.norm(rvec)), 1e-12)
    out[:3, :3] = cv2.Rodrigues(rvec)[0] @ h[:3, :3]
    t = rng.normal(size=3)
    out[:3, 3] += t * mm / max(float(np.linalg.norm(t)), 1e-12)
    return out


@dataclass
class SimRig(Rig):
    """A rig of simulated devices sharing one :class:`SimWorld`; ``camera_to_rcm`` is the calibration the
    system would have (4x4, p_rcm = H p_cam), ``true_camera_to_rcm`` the truth; ``faults`` injects failures."""

    camera_to_rcm: np.ndarray = field(default_factory=lambda: np.eye(4))
    true_camera_to_rcm: np.ndarray = field(default_factory=lambda: np.eye(4))
    faults: Faults | None = None
    world: SimWorld | None = None
    scenario: str = "paper"
    pool: Any = None  # suction-pool hook: set rig.endoscope.overlay to draw it

    def ground_truth(self) -> dict[str, Any]:
        """True seg tips (mm, RCM), tip angle (deg), psi, h, marker centres at clock()."""
        if self.world is None:
            raise RuntimeError("this SimRig has no world")
        return self.world.ground_truth()

    def open_all(self) -> None:
        """Open every device of the rig."""
        for d in self.devices():
            d.open()


def make_sim_rig(
    geometry: RobotGeometry,
    *,
    scenario: str = "paper",
    seed: int = 0,
    clock: Callable[[], float] = time.monotonic,
    camera_fps: float = 20.0,
    with_endoscope: bool = True,
    plant: Plant | None = None,
    plant_params: PlantParams | None = None,
    camera_to_rcm: np.ndarray | None = None,
    latency_s: float | None = None,
    drop_rate: float | None = None,
    noise: RenderNoise | None = None,
    threaded_camera: bool = False,
    intrinsics: Intrinsics | None = None,
) -> SimRig:
    """Build a simulated rig. Devices are created closed; call ``open()`` on each (or ``open_all()``).

    ``threaded_camera=True``: the camera renders in its own grabber thread at its frame rate and
    ``camera.latest()`` never renders on the caller's thread (for real-time use, e.g. the server);
    the default renders lazily in ``latest()``, which a manual clock needs (tests, benchmarks).
    ``intrinsics``: the camera's stream (default the D435's 640x480; e.g. ``D435_848x480``)."""
    spec = parse_scenario(scenario)  # InvalidInputError naming the choices
    cam = _SCENARIO_CAMERA[spec.camera]
    if plant is None:
        plant = make_plant(geometry, spec.name, plant_params)
    world = SimWorld(geometry, plant, clock=clock, camera_fps=camera_fps, seed=seed)
    true_h = default_camera_to_rcm() if camera_to_rcm is None else np.asarray(camera_to_rcm, float)
    renderer = SceneRenderer(
        true_h, intrinsics=intrinsics or D435_640x480, noise=noise or cam["noise"], reference=geometry.markers.reference
    )
    rng = np.random.default_rng([seed, 3])
    calib_h = _perturb(true_h, rng, cam["calib_mm"], cam["calib_deg"])
    camera = SimCamera(
        world,
        renderer,
        latency_s=cam["latency_s"] if latency_s is None else latency_s,
        drop_rate=cam["drop_rate"] if drop_rate is None else drop_rate,
        threaded=threaded_camera,
    )
    return SimRig(
        mode="sim",
        actuators=SimCableActuators(world),
        slide=SimSlide(world),
        pump=SimPump(world),
        camera=camera,
        endoscope=SimEndoscope(world) if with_endoscope else None,
        camera_to_rcm=calib_h,
        true_camera_to_rcm=true_h,
        faults=world.faults,
        world=world,
        scenario=spec.name,
    )
