"""Camera frames for an export of a simulated recording: the recording stores no images, so the
simulator's RGB camera model draws the robot in the recorded commanded configuration."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import cv2
import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.kinematics import forward
from vertip.core.plant import PlantState, body_markers


def sim_camera_renderer(geometry: RobotGeometry, *, jpeg_quality: int = 80) -> Callable[[dict[str, Any]], bytes | None]:
    """A function rendering the simulated camera's JPEG view of one recorded tick (``psi*_rad`` in rad, ``h_mm`` in mm),
    noise-free; None for a tick without the configuration."""
    from vertip.drivers.sim import default_camera_to_rcm
    from vertip.drivers.sim.render import RenderNoise, SceneRenderer

    renderer = SceneRenderer(default_camera_to_rcm(), noise=RenderNoise(0.0, 0.0, 0.0, 0.0))
    rng = np.random.default_rng(0)
    n = geometry.n_segments

    def render(tick: dict[str, Any]) -> bytes | None:
        psi = [tick.get(f"psi{i}_rad") for i in range(2 * n)]
        h = tick.get("h_mm")
        if h is None or any(v is None for v in psi):
            return None
        pose = forward(geometry, np.asarray(psi, float), float(h))
        tips = pose.seg_tips_mm
        t = pose.tip_rotation[:, 2]
        markers = body_markers(tips, t)
        state = PlantState(
            t_s=float(tick["t_s"]),
            psi_true=np.asarray(psi, float),
            h_true_mm=float(h),
            seg_tips_mm=tips,
            tip_rotation=pose.tip_rotation,
            tip_angle_deg=float(pose.tip_angle_deg),
            markers_mm=markers,
            q_actual_mm=np.zeros(geometry.n_cables),
            geometry=geometry,
        )
        rgb, _ = renderer.render(state, rng)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
        return buf.tobytes() if ok else None

    return render
