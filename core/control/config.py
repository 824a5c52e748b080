"""ControllerConfig: the gains, modes and identified plant-model terms of the tip controller.

Every bad value raises :class:`~vertip.core.errors.ConfigError` naming the key (core.validation).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..validation import check, check_choice, check_each, require

MODES = ("closed", "open")
LAWS = ("improved", "paper")


@dataclass(frozen=True)
class ControllerConfig:
    """Tip-controller settings; gains per tick at ``reference_rate_hz``, times s, angles rad.

    Construction raises ConfigError naming the bad key."""

    mode: str = "closed"
    law: str = "improved"
    lambda_: float = 0.5
    kp: float | tuple[float, ...] = 0.1  # paper law, per tick at reference_rate_hz (per-axis allowed: 4 values)
    kz: float = 0.1  # paper law slide loop, per tick
    # improved law, per tick. The identified feed-forward carries the motion, so on every plant the
    # slow rows' error was mostly camera noise fed back (cosserat square without noise: 0.14 mm, with
    # 0.47); 0.25 instead of 0.35 passes less of it and loses nothing on the fast star (issue 13)
    k_task: float = 0.25
    # ... set for a camera at this rate. A faster camera's noise averages out over more frames, so the
    # bandwidth rises as sqrt(fps / this) (the steady-state Kalman gain of a random walk seen in white
    # noise: bandwidth ~ sqrt(q / r), r ~ 1 / fps), clipped to [1/2, 2]. At 60 fps: 0.25 -> 0.39 per
    # 20 Hz tick; fast star at 100 Hz 0.45 mm / 0.56 deg -> 0.48 / 0.45 (paper plant, ground truth)
    k_task_camera_fps: float = 20.0
    reference_rate_hz: float = 20.0
    lead_s: float | None = None  # feed-forward lead along ref_vel; None: 0 (paper), one tick (improved)
    lag_inversion: bool | None = None  # invert the nominal body lag (deadbeat on the model); None: improved only
    # plant-model terms of the improved law: NOT tuned constants. All default to "no compensation";
    # the values come from the robot's identification (core/identification.py controller_setup,
    # `vertip calibrate dynamics`), and the online map correction below refines the static part.
    model_lag_s: float = 0.0  # identified first-order body lag (feed-forward inverse, estimator's model aiding)
    model_coupling: float = 0.0  # identified distal-to-proximal coupling: the online map's prior
    # identified curvature non-uniformity (core/plant.py item 9): the improved law reads each
    # segment's bend from its measured chord through the two-arc model instead of PCC's (5)
    model_curvature_skew: float = 0.0
    max_age_hold_s: float = 0.3
    max_age_pause_s: float = 1.0
    # improved law: the proximal marker (seg1_tip) may stay unseen this long while the nozzle's three
    # are seen: the tip position is measured, the tangent comes from the blue markers and the
    # estimator bridges seg1_tip on the model (some poses hide it behind the distal segment)
    max_bridge_s: float = 5.0
    max_correction_rad: float = 0.4  # anti-windup bound per segment on |du|
    max_slide_correction_mm: float = 15.0
    damping: float = 1e-3
    # improved law: low-pass of (marker tangent - config tangent); short: the bias changes with the
    # configuration (PCC, length mismatch) and the markers' tangent is the better one on the star
    tangent_bias_tau_s: float = 0.05
    adapt: bool = True  # improved law: online model correction (RLS of u_true ~ M u_cmd_lagged + b)
    adapt_forgetting: float = 0.998
    adapt_prior: float = 50.0  # prior confidence in M = I, b = 0 (larger = slower start)
    # improved law: feed-forward inverse of the cables' friction play (backlash width) and pretension
    # slack (deadband half-width), from the identification (a fraction of the identified ones). 0: off
    cable_backlash_mm: float = 0.0
    cable_slack_mm: float = 0.0
    slack_smoothing_mm: float = 0.05  # the deadband inverse's step is smoothed over this (tanh)
    # improved law: common-mode pull-in of every cable, per segment the cable spans (a distal cable
    # runs through both: 2x), so the cables the feedback pays out stay taut and the one that takes
    # over at a reversal of the bending direction has no slack to take up first (on a compliant
    # body with stretching tendons the outer cables go slack). Chosen per robot by a short closed
    # loop run (core/identification.py select_cable_preload); 0: off
    cable_preload_mm: float = 0.0

    def __post_init__(self) -> None:
        check_choice("mode", self.mode, MODES)
        check_choice("law", self.law, LAWS)
        kp = np.atleast_1d(np.asarray(self.kp, float))
        require(kp.shape in ((1,), (4,)), "kp", self.kp, "one value or 4 values (gain per tick)")
        check_each("kp", kp.tolist(), gt=0, lt=1)
        check("kz", self.kz, gt=0, lt=1)
        check("k_task", self.k_task, gt=0, lt=1)
        check("k_task_camera_fps", self.k_task_camera_fps, gt=0)
        check("lambda_", self.lambda_, gt=0)
        check("reference_rate_hz", self.reference_rate_hz, gt=0)
        if self.lead_s is not None:
            check("lead_s", self.lead_s, ge=0)
        check("max_age_hold_s", self.max_age_hold_s, gt=0)
        check("max_age_pause_s", self.max_age_pause_s, ge=self.max_age_hold_s)
        check("max_bridge_s", self.max_bridge_s, ge=self.max_age_pause_s)
        check("max_correction_rad", self.max_correction_rad, ge=0)
        check("max_slide_correction_mm", self.max_slide_correction_mm, ge=0)
        check("damping", self.damping, ge=0)
        check("tangent_bias_tau_s", self.tangent_bias_tau_s, gt=0)
        check("adapt_forgetting", self.adapt_forgetting, gt=0, le=1)
        check("adapt_prior", self.adapt_prior, gt=0)
        check("cable_backlash_mm", self.cable_backlash_mm, ge=0)
        check("cable_slack_mm", self.cable_slack_mm, ge=0)
        check("slack_smoothing_mm", self.slack_smoothing_mm, gt=0)
        check("cable_preload_mm", self.cable_preload_mm, ge=0, le=2.0)
        check("model_lag_s", self.model_lag_s, ge=0)
        check("model_coupling", self.model_coupling)
        check("model_curvature_skew", self.model_curvature_skew, ge=-0.9, le=0.9)

    def lead_at(self, dt_s: float) -> float:
        """The reference preview at a tick of ``dt_s``: the held command's one-tick delay, so it
        scales with the loop rate (a fixed 50 ms ran 40 ms ahead at 100 Hz); ``lead_s`` fixes it."""
        if self.lead_s is not None:
            return float(self.lead_s)
        if self.law != "improved":
            return 0.0
        return min(float(dt_s), 1.0 / self.reference_rate_hz) if dt_s > 0 else 1.0 / self.reference_rate_hz

    @property
    def compensates_cables(self) -> bool:
        """Whether the improved law's cable inverse has anything to do (slack, play or preload set)."""
        return self.cable_backlash_mm > 0 or self.cable_slack_mm > 0 or self.cable_preload_mm > 0

    @property
    def inverts_lag(self) -> bool:
        """Whether the command inverts the identified body lag ``model_lag_s`` (default: improved law only)."""
        return (self.law == "improved") if self.lag_inversion is None else bool(self.lag_inversion)

    def task_gain(self, dt_s: float, frame_dt_s: float | None) -> float:
        """The improved law's gain for a tick of ``dt_s`` on measurements ``frame_dt_s`` apart (None:
        the camera rate ``k_task`` is set for): ``k_task`` per reference tick, its bandwidth scaled
        by sqrt(camera fps / k_task_camera_fps) within [1/2, 2]."""
        scale = 1.0
        if frame_dt_s is not None and math.isfinite(frame_dt_s) and frame_dt_s > 0:
            scale = min(2.0, max(0.5, math.sqrt(1.0 / (frame_dt_s * self.k_task_camera_fps))))
        return float(self.gain_per_dt(self.k_task, dt_s * scale))

    def gain_per_dt(self, k_tick: np.ndarray | float, dt_s: float) -> np.ndarray:
        """K_dt = 1 - (1 - K_tick)^(rate * dt): the same decay per second at any tick rate."""
        out: np.ndarray = 1.0 - np.power(1.0 - np.asarray(k_tick, float), self.reference_rate_hz * dt_s)
        return out
