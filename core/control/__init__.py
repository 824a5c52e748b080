"""Visual-feedback tip controller (Section III-E) with a better default law and degraded modes.

Both laws integrate in u-coordinates, u_k = theta_k (cos phi_k, sin phi_k) per segment. Cables are
linear in u (q = -B u, eq. 6), so J_qpsi = -B du/dpsi and the paper's q_dot = J_qpsi (psi_d_dot +
K_P e_psi) (31) is exactly u_cmd_dot = u_d_dot + K_P e_u; u has no wrap-around and no singularity
at theta = 0 (where phi, and e_psi, are undefined).

law="paper": e_psi from the measured segment tips through (5) per segment (the second in segment
  1's measured tip frame), desired psi from the verticalised IK, slide closing z by (26):
  u_cmd = u_ff + du,  du += K e_u;   h_cmd = h_ff + dh,  dh += K_z (z_ref - z_tip).
law="improved" (default): task-space resolved rate with integral action on y = (tip xyz, tip
  tangent xy), the tangent taken from the measured configuration (length-independent through (5)),
  J = dy/d(u, h) of the model at the current command (5x5, damped inverse). The tangent fuses the
  configuration's (precise, biased) with the nozzle markers' (unbiased, noisy: the estimator's line
  fit through seg2_tip and the two blue markers). Feed-forward: the reference one tick ahead, an
  online RLS model of the static plant map (radius, coupling, sag: linear in u) inverted, and the
  nominal viscoelastic lag inverted (deadbeat on the model state).
  Cable goals: a feed-forward inverse of the cables' friction play and pretension slack, driven by
  the reference previewed by the lag (noise-free; the feedback cannot make it chatter).
  It corrects what the paper's law cannot: segment-length mismatch, base offset, lag, cable play.

Discrete time: the paper runs (31) at the camera's 20 Hz with K_P = 0.1 "per tick" (integration
step included). The continuous gain is k = -ln(1 - K_P) * 20 Hz (2.1 1/s); at any tick dt the gain
used is K_dt = 1 - (1 - K_P)^(20 dt), which gives the same error decay per second at every rate.
lambda (29) is the plant's realised/modelled configuration rate; it does not enter (31), only the
predicted Lyapunov rate (35) we report: V = 1/2 e'K e, V_dot = (1-lambda) e'K psi_d_dot - lambda e'KKe.

Modules: :mod:`.config` (ControllerConfig), :mod:`.model` (u-coordinates, the command guard, the
measured configuration, the online plant map), :mod:`.law` (TipController). Import from here.
"""

from __future__ import annotations

from .config import LAWS, MODES, ControllerConfig
from .law import ControlOutput, TipController
from .model import (
    ChordInverse,
    OnlineModel,
    chord_theta,
    clamp_command,
    measured_config,
    psi_to_u,
    u_to_psi,
)

__all__ = [
    "LAWS",
    "MODES",
    "ChordInverse",
    "ControlOutput",
    "ControllerConfig",
    "OnlineModel",
    "TipController",
    "chord_theta",
    "clamp_command",
    "measured_config",
    "psi_to_u",
    "u_to_psi",
]
