"""Simulator only: the surgical field (core/suction/field.py) drawn by the sim endoscope, with
the nozzle in it, drained by the true tip while the pump runs, fed by its bleeding sources.

The field is stepped on its own thread (``sim-field``) from the world clock, never on the
control thread: a control tick only notes the pump state (``on_tick``). The thread ends when
no tick has arrived for ``IDLE_S`` (the loop stopped) and starts again with the next tick.
Ground truth (``truth()``) is for grading and the rehearsal panel, never for control.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from vertip.server.suction_adapter import sim_endoscope_homography

DEFAULT_SCENE = "pool"
IDLE_S = 3.0
STEP_S = 0.05
SETTLE_S = 5.0


class SimField:
    """Simulator only: the surgical field drawn by the sim endoscope and drained by the true tip while the pump runs,
    stepped on its own thread."""

    def __init__(self, loop: Any, *, scene: str = DEFAULT_SCENE):
        self.loop, self.rig = loop, loop.rig
        cam = self.rig.endoscope
        self.geometry = loop.geometry
        self.hom = sim_endoscope_homography(cam, self.geometry.work_plane_z_mm)
        k = cam.intrinsics
        self.size = (k.width, k.height)
        self.lock = threading.Lock()
        self._pump = False
        self._pump_off_wall: float | None = time.monotonic() - 1e3
        self._last_tick_wall = 0.0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.step_cpu_s: list[float] = []
        self.reset(scene)
        cam.overlay = self._overlay

    # ---- scene -----------------------------------------------------------------------------
    def reset(self, scene: str = DEFAULT_SCENE) -> dict[str, Any]:
        """Refill the field with a named scene (InvalidInputError for an unknown name)."""
        from vertip.core.suction.field_scenes import FieldRenderer, make_field_scene

        field = make_field_scene(scene)
        renderer = FieldRenderer(field, self.hom, self.size)
        with self.lock:
            self.scene, self.field, self.renderer = scene, field, renderer
            self._t_last: float | None = None
            self.grade = {"pump_on_s": 0.0, "immersed_s": 0.0, "air_exposure_s": 0.0, "contacts": 0, "contact_s": 0.0}
            self._touching: bool | None = None  # a contact already there at the reset is not counted (its time is)
        return self.truth()

    def truth(self) -> dict[str, Any]:
        """Ground truth of the simulated field (grading / rehearsal only)."""
        with self.lock:
            f = self.field
        return {
            "scene": self.scene,
            "t_s": round(f.t_s, 3),
            "volume_ml": round(f.volume_mm3 / 1000, 4),
            "initial_ml": round(f.initial_mm3 / 1000, 4),
            "inflow_ml": round(f.inflow_mm3 / 1000, 4),
            "removed_ml": round(f.removed_mm3 / 1000, 4),
            "removed_fraction": round(f.removed_fraction, 4),
            # since the reset, from the true tip: pump-on time with the opening under the surface and
            # above the tissue (immersed_s), in the air, and the times (and time) it was on the tissue
            "grading": {k: (round(v, 3) if isinstance(v, float) else v) for k, v in self.grade.items()},
            "sources": [
                {"x_mm": s.x_mm, "y_mm": s.y_mm, "rate_ml_min": s.rate_ml_min, "pulse_hz": s.pulse_hz}
                for s in f.sources
            ],
        }

    def tissue_map(self) -> dict[str, Any]:
        """The empty site's tissue elevation grid (mm above the work plane, RCM x/y cells): what a
        scan of the site before the bleeding would give; runs keep the tip above it. Static per scene."""
        with self.lock:
            f = self.field
        return {"floor_mm": f.floor_mm.copy(), "origin_mm": tuple(f.origin_mm), "cell_mm": f.cell_mm}

    # ---- drawing (endoscope thread) --------------------------------------------------------
    def _overlay(self, rgb: np.ndarray, tip_mm: np.ndarray, now: float) -> None:
        with self.lock:
            depth, renderer = self.field.depth_mm, self.renderer
        rgb[:] = renderer.render(depth, np.asarray(tip_mm, float))

    # ---- physics ---------------------------------------------------------------------------
    def on_tick(self, tick: dict[str, Any]) -> None:
        """Control thread: note the pump; make sure the field thread runs. O(1)."""
        self._pump = bool(tick.get("pump_on"))
        self._last_tick_wall = time.monotonic()
        if self._thread is None or not self._thread.is_alive():
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="sim-field", daemon=True)
            self._thread.start()

    def step(self, now_s: float) -> None:
        """Advance the field to world time ``now_s`` with the true tip (public for tests)."""
        from vertip.core.suction.field import step_field

        with self.lock:
            t_last, field = self._t_last, self.field
        self._t_last = now_s
        if t_last is None or now_s <= t_last:
            return
        tip = np.asarray(self.rig.ground_truth()["tip_mm"], float)
        c0 = time.thread_time()
        new = step_field(
            field,
            dt_s=min(now_s - t_last, 0.25),
            tip_mm=tip,
            pump_on=self._pump,
            work_plane_z_mm=self.geometry.work_plane_z_mm,
            footprint_mm=self.geometry.suction_channel_mm,
        )
        self.step_cpu_s = (self.step_cpu_s + [time.thread_time() - c0])[-200:]
        with self.lock:
            if self.field is field:  # a reset meanwhile wins
                self.field = new
                self._grade(min(now_s - t_last, 0.25), new)

    def _grade(self, dt_s: float, f: Any) -> None:
        """Ground truth for grading only (never read by control): immersion, air, tissue contacts."""
        g = self.grade
        touching = bool(f.last_clearance_mm <= 0.0)
        g["contacts"] += int(touching and self._touching is False)
        g["contact_s"] += dt_s * touching
        self._touching = touching
        if self._pump:
            g["pump_on_s"] += dt_s
            g["immersed_s"] += dt_s * bool(f.last_immersion_mm > 0 and f.last_clearance_mm > 0)
            g["air_exposure_s"] += dt_s * (not f.last_immersion_mm > 0)

    def _busy(self) -> bool:
        """A still field with no pump and no bleeding needs no stepping (spares the GIL for the
        control thread and the cameras); it settles for SETTLE_S after the pump stops."""
        if self._pump:
            self._pump_off_wall = None
            return True
        if self.field.sources:
            return True
        if self._pump_off_wall is None:
            self._pump_off_wall = time.monotonic()
        return time.monotonic() - self._pump_off_wall < SETTLE_S

    def _run(self) -> None:
        world = self.rig.world
        while not self._stop.is_set() and time.monotonic() - self._last_tick_wall < IDLE_S:
            if self._busy():
                self.step(world.now())
            else:
                self._t_last = world.now()  # resume from now, not with one long step
            self._stop.wait(STEP_S)

    def close(self) -> None:
        """Ask the field thread to stop."""
        self._stop.set()


def attach_sim_pool(loop: Any) -> SimField | None:
    """On a simulated rig with an endoscope: the field, drawn by it and stepped beside the loop.
    Elsewhere (hardware, stand-in rigs) None; a failure is logged as an event, not raised."""
    rig = loop.rig
    if (
        rig.mode != "sim"
        or getattr(rig, "endoscope", None) is None
        or not hasattr(rig, "ground_truth")
        or not hasattr(rig.endoscope, "mm_per_px")
        or getattr(rig, "world", None) is None
    ):
        return None
    try:
        field = SimField(loop)
    except Exception as exc:
        loop.events.append({"t_s": 0.0, "level": "warning", "kind": "pool", "message": f"no sim field: {exc}"})
        return None
    loop.tick_listeners.append(field.on_tick)
    return field
