"""Where the tip is and where a stopped motion rests: the step's pose helpers.

A mixin of ``ControlStep`` (step.py), like health.py and requests.py: the measured, commanded and
reference tips, holding the cables where they are, and settling a stopped motion on the reference
it reached (motion.Settle).
"""

from __future__ import annotations

import numpy as np

from vertip.core.kinematics import config_from_cables, forward
from vertip.core.types import Command
from vertip.server.control.motion import SETTLE_S, Settle
from vertip.server.control.step_state import StepState


class PostureMixin(StepState):
    """Pose helpers of ``ControlStep``: measured/commanded/reference tip, hold, settle, reseed."""

    def _settle_at(self, point_mm: np.ndarray | None) -> None:
        """Bring the tip to rest at ``point_mm`` (see Settle); None: hold the cables where they are."""
        if point_mm is None or not np.all(np.isfinite(point_mm)):
            self.motion = None
            self._hold_here()
            return
        self.motion = Settle(np.asarray(point_mm, float).copy(), max(1, round(SETTLE_S / self.cfg.period_s)))

    def stop_point(self) -> np.ndarray | None:
        """Where a stopped motion comes to rest: the reference it had reached (the closed loop held the
        tip on it; the camera's view of the tip is a frame's latency behind: 3.7 mm at 73 mm/s), else
        the measured tip."""
        if self.last_desired is not None and np.all(np.isfinite(self.last_desired)):
            return self.last_desired.copy()
        return self.measured_tip()

    def measured_tip(self) -> np.ndarray | None:
        """The estimate's tip ((3,) mm, RCM) when tracking is valid, else None."""
        ts = self.tip_state
        if ts is None or not ts.valid or not np.all(np.isfinite(ts.tip_mm)):
            return None
        return np.asarray(ts.tip_mm, float).copy()

    def _hold_here(self) -> None:
        """Hold the measured pose: last command = what the actuators read now."""
        if self.reading is None:
            return
        q = np.asarray(self.reading.position_mm, float)
        h = float(self.slide_state.position_mm) if self.slide_state is not None else 0.0
        self.last_cmd = Command(psi_rad=config_from_cables(self.geometry, q), cables_mm=q, slide_mm=h)
        self.slide_target = h

    def _reseed(self) -> None:
        if self.reading is not None and self.slide_state is not None:
            q = np.asarray(self.reading.position_mm, float)
            self.controller.reset(config_from_cables(self.geometry, q), float(self.slide_state.position_mm))

    def commanded_tip(self) -> np.ndarray:
        """Model tip of the last command ((3,) mm, RCM); zeros before any command."""
        if self.last_cmd is None:
            return np.zeros(3)
        return np.asarray(forward(self.geometry, self.last_cmd.psi_rad, self.last_cmd.slide_mm).tip_mm, float)

    def reference_tip(self) -> np.ndarray:
        """Where a relative jog or a run's approach starts: the running jog's target, else the
        measured tip, else the model tip of the last command (forward(last command) carries the
        closed loop's correction of the model bias; steps based on it would drift by it)."""
        if self.jog is not None:
            return np.asarray(self.jog.target_mm, float).copy()
        ts = self.tip_state
        if ts is not None and ts.valid and np.all(np.isfinite(ts.tip_mm)):
            return np.asarray(ts.tip_mm, float).copy()
        return self.commanded_tip()
