"""Simulator only: a blood pool on the work surface, drawn by the sim endoscope and drained by
the tip while the pump runs (core/suction/pool.py does the physics)."""
from __future__ import annotations

import threading
from typing import Any

import cv2
import numpy as np

from vertip.server.suction_adapter import sim_endoscope_homography


class SimPool:
    def __init__(self, loop: Any, *, centre_mm=(22.0, 12.0), axes_mm=(14.0, 9.0), height_mm: float = 3.0):
        from vertip.core.suction.pool import pool_from_image_mask
        from vertip.core.suction.scenes import tissue_background

        self.loop, self.rig = loop, loop.rig
        cam = self.rig.endoscope
        self.geometry = loop.geometry
        self.hom = sim_endoscope_homography(cam, self.geometry.work_plane_z_mm)
        k = cam.intrinsics
        self.size = (k.width, k.height)
        mask = np.zeros((k.height, k.width), np.uint8)
        (cu, cv), = self.hom.to_image(np.array([centre_mm], float))
        s = float(cam.mm_per_px)
        cv2.ellipse(mask, (int(cu), int(cv)), (int(axes_mm[0] / s), int(axes_mm[1] / s)), 20, 0, 360, 1, -1)
        self.pool = pool_from_image_mask(mask > 0, self.hom, cell_mm=0.5, initial_height_mm=height_mm, basin_mm=1.0)
        self.initial = self.pool
        self.bg = tissue_background(3, self.size)
        self.lock = threading.Lock()
        self._last_t: float | None = None
        cam.overlay = self._overlay

    def _overlay(self, rgb: np.ndarray, tip_mm: np.ndarray, now: float) -> None:
        from vertip.core.suction.pool import render_top_view

        with self.lock:
            pool = self.pool
        rgb[:] = render_top_view(pool, self.hom, self.size, background=self.bg)

    def refill(self) -> None:
        with self.lock:
            self.pool = self.initial

    def on_tick(self, tick: dict[str, Any]) -> None:
        """Device thread: drain with the true tip while the pump runs."""
        from vertip.core.suction.pool import step_pool

        t = tick["t_s"]
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        if dt <= 0 or not tick.get("pump_on"):
            return
        tip = np.asarray(self.rig.ground_truth()["tip_mm"], float)
        with self.lock:
            self.pool = step_pool(self.pool, tip_mm=tip, dt_s=dt, work_plane_z_mm=self.geometry.work_plane_z_mm,
                                  suction_on=True)
            p = self.pool
        run = self.loop.run
        if run is not None and run.spec.kind == "suction":
            run.extra.update(fraction_removed=round(p.fraction_removed, 4),
                             fraction_in_band=None if not np.isfinite(p.fraction_in_band) else round(p.fraction_in_band, 4),
                             immersion_mm=None if not np.isfinite(p.last_immersion_mm) else round(p.last_immersion_mm, 3),
                             volume_mm3=round(p.volume_mm3, 2))


def attach_sim_pool(loop: Any) -> "SimPool | None":
    """On a simulated rig with an endoscope: the pool, drawn by it and drained on every tick.
    Elsewhere (hardware, stand-in rigs) None; a failure is logged as an event, not raised."""
    rig = loop.rig
    if rig.mode != "sim" or getattr(rig, "endoscope", None) is None or not hasattr(rig, "ground_truth") \
            or not hasattr(rig.endoscope, "mm_per_px"):
        return None
    try:
        pool = SimPool(loop)
    except Exception as exc:
        loop.events.append({"t_s": 0.0, "level": "warning", "kind": "pool", "message": f"no sim pool: {exc}"})
        return None
    loop.tick_listeners.append(pool.on_tick)
    return pool
