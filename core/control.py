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
  configuration's (precise, biased) with the blue markers' (unbiased, noisy). Feed-forward: the
  reference one tick ahead, an online RLS model of the static plant map (radius, coupling, sag:
  linear in u) inverted, and the nominal viscoelastic lag inverted (deadbeat on the model state).
  Cable goals: a feed-forward inverse of the cables' friction play and pretension slack, driven by
  the reference previewed by the lag (noise-free; the feedback cannot make it chatter).
  It corrects what the paper's law cannot: segment-length mismatch, base offset, lag, cable play.

Discrete time: the paper runs (31) at the camera's 20 Hz with K_P = 0.1 "per tick" (integration
step included). The continuous gain is k = -ln(1 - K_P) * 20 Hz (2.1 1/s); at any tick dt the gain
used is K_dt = 1 - (1 - K_P)^(20 dt), which gives the same error decay per second at every rate.
lambda (29) is the plant's realised/modelled configuration rate; it does not enter (31), only the
predicted Lyapunov rate (35) we report: V = 1/2 e'K e, V_dot = (1-lambda) e'K psi_d_dot - lambda e'KKe.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .config import RobotGeometry
from .errors import InvalidInputError
from .fastkin import TwoSegmentFK
from .ik import PointIK, wrap_angle
from .kinematics import cables_from_config, config_from_cables, forward, segment_config_from_position, segment_rotation
from .plant import NOZZLE_MARKER_OFFSETS_MM
from .types import Command, TipState

MODES = ("closed", "open")
LAWS = ("improved", "paper")
DEGRADED = ("ok", "hold", "pause")


@dataclass(frozen=True)
class ControllerConfig:
    mode: str = "closed"
    law: str = "improved"
    lambda_: float = 0.5
    kp: float | tuple[float, ...] = 0.1  # paper law, per tick at reference_rate_hz (per-axis allowed: 4 values)
    kz: float = 0.1  # paper law slide loop, per tick
    k_task: float = 0.35  # improved law, per tick (the cable inverse below leaves less for feedback)
    reference_rate_hz: float = 20.0
    lead_s: float | None = None  # feed-forward lead along ref_vel; None: 0 (paper), one tick (improved)
    lag_inversion: bool | None = None  # invert the nominal body lag (deadbeat on the model); None: improved only
    model_lag_s: float = 0.11  # nominal body lag for the estimator's model aiding
    max_age_hold_s: float = 0.3
    max_age_pause_s: float = 1.0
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
    # slack (deadband half-width); nominal rig values, kept a little under the identified ones. 0: off
    cable_backlash_mm: float = 0.10
    cable_slack_mm: float = 0.08
    slack_smoothing_mm: float = 0.05  # the deadband inverse's step is smoothed over this (tanh)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise InvalidInputError(f"mode must be one of {MODES}, got {self.mode!r}")
        if self.law not in LAWS:
            raise InvalidInputError(f"law must be one of {LAWS}, got {self.law!r}")
        kp = np.atleast_1d(np.asarray(self.kp, float))
        if kp.shape not in ((1,), (4,)) or np.any(~np.isfinite(kp)) or np.any(kp <= 0) or np.any(kp >= 1):
            raise InvalidInputError("kp must be one value or 4 values in (0, 1) (gain per tick)")
        for name in ("kz", "k_task"):
            v = getattr(self, name)
            if not (0 < v < 1):
                raise InvalidInputError(f"{name} must be in (0, 1) (gain per tick), got {v}")
        if not (0 < self.max_age_hold_s <= self.max_age_pause_s):
            raise InvalidInputError("need 0 < max_age_hold_s <= max_age_pause_s")
        if not (self.cable_backlash_mm >= 0 and self.cable_slack_mm >= 0 and self.slack_smoothing_mm > 0):
            raise InvalidInputError("cable_backlash_mm, cable_slack_mm must be >= 0, slack_smoothing_mm > 0")
        if not (self.lambda_ > 0 and self.reference_rate_hz > 0):
            raise InvalidInputError("lambda_ and reference_rate_hz must be > 0")

    @property
    def lead(self) -> float:
        if self.lead_s is not None:
            return float(self.lead_s)
        return 1.0 / self.reference_rate_hz if self.law == "improved" else 0.0

    @property
    def inverts_lag(self) -> bool:
        return (self.law == "improved") if self.lag_inversion is None else bool(self.lag_inversion)

    def gain_per_dt(self, k_tick: np.ndarray | float, dt_s: float) -> np.ndarray:
        """K_dt = 1 - (1 - K_tick)^(rate * dt): the same decay per second at any tick rate."""
        return 1.0 - np.power(1.0 - np.asarray(k_tick, float), self.reference_rate_hz * dt_s)


@dataclass(frozen=True)
class ControlOutput:
    command: Command
    degraded: str  # "ok" | "hold" | "pause"
    psi_desired: np.ndarray  # (4,) verticalised IK of the reference
    h_desired_mm: float
    error_mm: np.ndarray  # (3,) reference - measured tip (zeros when no fresh measurement)
    error_psi: np.ndarray  # (4,) e_u (paper law's configuration error in u-coordinates)
    lyapunov_v: float  # (33)
    lyapunov_vdot_pred: float  # (35)
    age_s: float
    law: str


def psi_to_u(psi: np.ndarray) -> np.ndarray:
    psi = np.asarray(psi, float)
    u = np.empty_like(psi)
    u[..., 0::2] = psi[..., 0::2] * np.cos(psi[..., 1::2])
    u[..., 1::2] = psi[..., 0::2] * np.sin(psi[..., 1::2])
    return u


def u_to_psi(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u, float)
    psi = np.empty_like(u)
    psi[..., 0::2] = np.hypot(u[..., 0::2], u[..., 1::2])
    psi[..., 1::2] = np.arctan2(u[..., 1::2], u[..., 0::2])
    return psi


def clamp_command(geometry: RobotGeometry, psi_rad, h_mm: float, *, pump_on: bool = False,
                  clamped: tuple[str, ...] = ()) -> Command:
    """Pure last guard: theta in [0, theta_max], phi wrapped, |q| <= cable_travel_mm, h in slide travel.
    Raises InvalidInputError on NaN/inf (nothing non-finite is ever turned into a command)."""
    psi = np.array(psi_rad, dtype=float).reshape(-1)
    if psi.shape != (2 * geometry.n_segments,) or not np.all(np.isfinite(psi)) or not math.isfinite(float(h_mm)):
        raise InvalidInputError("command psi/h must be finite with shape (2n,)")
    hit = list(clamped)
    th = psi[0::2]
    if np.any(th < 0):  # a negative bend is the same bend in the opposite plane
        neg = th < 0
        psi[1::2][neg] += np.pi
        th[neg] = -th[neg]
    if np.any(th > geometry.theta_max_rad):
        hit.append("theta_max")
        th[:] = np.minimum(th, geometry.theta_max_rad)
    psi[0::2] = th
    psi[1::2] = wrap_angle(psi[1::2])
    q = cables_from_config(geometry, psi)
    if np.any(np.abs(q) > geometry.cable_travel_mm):
        hit.append("cable_travel")
        q = np.clip(q, -geometry.cable_travel_mm, geometry.cable_travel_mm)
        psi = config_from_cables(geometry, q)
        psi[0::2] = np.minimum(psi[0::2], geometry.theta_max_rad)
        q = np.clip(cables_from_config(geometry, psi), -geometry.cable_travel_mm, geometry.cable_travel_mm)
    h = float(h_mm)
    if h < geometry.slide_min_mm or h > geometry.slide_max_mm:
        hit.append("slide_travel")
        h = min(max(h, geometry.slide_min_mm), geometry.slide_max_mm)
    return Command(psi_rad=psi, cables_mm=q, slide_mm=h, pump_on=bool(pump_on), clamped=tuple(dict.fromkeys(hit)))


def measured_config(geometry: RobotGeometry, seg_tips_mm: np.ndarray, h_mm: float) -> np.ndarray:
    """psi_c from measured segment tips via (5): segment 1 in the base frame, segment 2 in
    segment 1's (measured) tip frame."""
    base = np.array([0.0, 0.0, geometry.rcm_to_base_mm + h_mm])
    p1 = seg_tips_mm[0] - base
    th1, ph1 = segment_config_from_position(p1)
    r1 = segment_rotation(th1, ph1)
    th2, ph2 = segment_config_from_position(r1.T @ (seg_tips_mm[1] - seg_tips_mm[0]))
    return np.array([float(th1), float(ph1), float(th2), float(ph2)])


def tangent_xy_from_config(geometry: RobotGeometry, psi: np.ndarray) -> np.ndarray:
    return forward(geometry, psi).tip_rotation[..., :2, 2]


class OnlineModel:
    """Recursive least squares of the plant's static configuration map u_true ~ M u_cmd + b.

    Radius mismatch, inter-segment coupling and gravity sag are (nearly) linear in u, so the
    feed-forward can invert them: u_ff = M^-1 (u_d - b). One shared 5x5 covariance, exponential
    forgetting, a strong prior at M = I and bounded estimates keep it tame.
    """

    def __init__(self, forgetting: float, prior: float):
        self.lam = float(forgetting)
        self.theta = np.vstack([np.eye(4), np.zeros((1, 4))])  # (5, 4): u_true' = x' theta, x = (u, 1)
        self.p = np.eye(5) / prior
        self.n = 0

    def update(self, u_cmd: np.ndarray, u_meas: np.ndarray) -> None:
        x = np.append(u_cmd, 1.0)
        px = self.p @ x
        k = px / (self.lam + x @ px)
        self.theta = self.theta + np.outer(k, u_meas - x @ self.theta)
        self.p = (self.p - np.outer(k, px)) / self.lam
        self.n += 1

    def predict(self, u_cmd: np.ndarray) -> np.ndarray:
        out = np.append(u_cmd, 1.0) @ self.theta
        return out if np.all(np.isfinite(out)) else u_cmd

    def invert(self, u_d: np.ndarray) -> np.ndarray:
        m, b = self.theta[:4].T, self.theta[4]
        if self.n < 20 or not np.all(np.isfinite(m)) or np.linalg.cond(m) > 10:
            return u_d
        u = np.linalg.solve(m, u_d - b)
        return u if np.all(np.isfinite(u)) else u_d


class TipController:
    """One instance per run. ``update`` is called once per control tick."""

    def __init__(self, geometry: RobotGeometry, config: ControllerConfig | None = None):
        if geometry.n_segments != 2:
            raise InvalidInputError("TipController drives the two-segment verticalised robot")
        self.geometry = geometry
        self.config = config or ControllerConfig()
        self._ik = PointIK(geometry)
        self._fk = TwoSegmentFK(geometry)
        self._b = geometry.actuation_basis()
        self._kp = np.broadcast_to(np.atleast_1d(np.asarray(self.config.kp, float)), (4,))
        self._kdiag = self.config.gain_per_dt(self._kp, 1.0 / self.config.reference_rate_hz)  # (35) per reference tick
        self.reset(np.zeros(4), geometry.slide_min_mm)

    # ---- state --------------------------------------------------------------------------
    def reset(self, psi_rad=None, h_mm: float | None = None) -> None:
        """Re-seed from the actual state: the next command equals (psi, h) exactly (no jump);
        the integral terms then move it toward the reference."""
        psi = np.zeros(4) if psi_rad is None else np.asarray(psi_rad, float)
        h = self.geometry.slide_min_mm if h_mm is None else float(h_mm)
        if psi.shape != (4,) or not np.all(np.isfinite(psi)) or not math.isfinite(h):
            raise InvalidInputError("reset needs finite psi (4,) and h")
        self._seed: tuple[np.ndarray, float] | None = (psi_to_u(psi), h)
        self._du = np.zeros(4)
        self._dh = 0.0
        self._u_lag = psi_to_u(psi)
        self._x_ff: np.ndarray | None = None
        self._last_cmd = clamp_command(self.geometry, psi, h)
        self._last_h = h
        self._q_ext: np.ndarray | None = None  # previewed feed-forward cable goals of the last tick
        self._q_dir = np.zeros(self.geometry.n_cables)  # their direction of motion (0: unknown)
        self._prev_u_d: np.ndarray | None = None
        self._t_last: float | None = None
        if not hasattr(self, "_t_bias"):
            self._t_bias = np.zeros(2)
        if not hasattr(self, "_model"):  # the learnt plant map survives resets (it is about the body)
            self._model = OnlineModel(self.config.adapt_forgetting, self.config.adapt_prior)

    @property
    def last_command(self) -> Command:
        return self._last_cmd

    def model_markers_mm(self) -> dict[str, np.ndarray]:
        """Marker positions predicted from the commanded configuration through a nominal lag
        (pass to TipEstimator.update(model_points_mm=...) for occlusion bridging)."""
        u = self._u_lag
        if self.config.law == "improved" and self.config.adapt and self._model.n >= 20:
            u = self._model.predict(u)  # the learnt plant map: the residual left is small and slow
        tip1, tip2, t = self._fk.tips_and_tangent(u, self._last_h)
        tip2, t = np.array(tip2), np.array(t)
        o1, o2 = NOZZLE_MARKER_OFFSETS_MM
        return {"seg1_tip": np.array(tip1), "seg2_tip": tip2, "tip_marker_1": tip2 + o1 * t,
                "tip_marker_2": tip2 + o2 * t}

    # ---- helpers ------------------------------------------------------------------------
    def _ff(self, ref: np.ndarray) -> tuple[np.ndarray, float]:
        th1, ph1, th2, ph2, h = self._ik.solve(float(ref[0]), float(ref[1]), float(ref[2]))
        return np.array([th1, ph1, th2, ph2]), h

    def _task(self, u: np.ndarray, h: float) -> np.ndarray:
        """y = (tip xyz, tip tangent xy) of the model for (k, 4) u (scalar FK per row: cheaper
        than one batched numpy FK at this size)."""
        y = np.empty((len(u), 5))
        for i, row in enumerate(u.tolist()):
            _, tip, t = self._fk.tips_and_tangent(row, h)
            y[i] = (*tip, t[0], t[1])
        return y

    def _task_jacobian(self, u: np.ndarray, h: float, u_meas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dy/d(u, h) at u (forward differences) and the tangent xy of u_meas."""
        eps = 1e-5
        y = self._task(np.vstack([u, u + eps * np.eye(4), u_meas]), h)
        j = np.zeros((5, 5))
        j[:, :4] = ((y[1:5] - y[0]) / eps).T
        j[2, 4] = 1.0  # d tip_z / d h
        return j, y[5, 3:5]

    # ---- main ---------------------------------------------------------------------------
    def update(self, ref_tip_mm, ref_vel_mm_s, state: TipState | None, now_s: float, dt_s: float) -> ControlOutput:
        c, g = self.config, self.geometry
        ref = np.asarray(ref_tip_mm, dtype=float).reshape(-1)
        if ref.shape != (3,) or not np.all(np.isfinite(ref)):
            raise InvalidInputError(f"ref_tip_mm must be 3 finite numbers, got {ref_tip_mm!r}")
        if not (math.isfinite(dt_s) and dt_s >= 0 and math.isfinite(now_s)):
            raise InvalidInputError(f"dt_s must be finite >= 0 and now_s finite, got {dt_s!r}, {now_s!r}")
        vel = None
        if ref_vel_mm_s is not None:
            vel = np.asarray(ref_vel_mm_s, float).reshape(-1)
            if vel.shape != (3,) or not np.all(np.isfinite(vel)):
                vel = None
        psi_d, h_d = self._ff(ref)
        u_d = psi_to_u(psi_d)
        lead = c.lead
        if lead > 0 and vel is not None and np.any(vel):
            psi_a, h_a = self._ff(ref + vel * lead)
            u_ff, h_ff = psi_to_u(psi_a), h_a
        else:
            u_ff, h_ff = u_d, h_d
        # the reference's preview by the lag (the lag-inverted command leads it by about that much):
        # where the cable inverse takes the cable motion from, free of feedback and noise
        u_pre = u_ff
        if lead > 0 and c.inverts_lag:
            u_pre = u_ff + (u_ff - u_d) * (c.model_lag_s / lead)
        adapt = c.mode == "closed" and c.law == "improved" and c.adapt
        if adapt:
            u_ff = self._model.invert(u_ff)
        if self._x_ff is None:
            self._x_ff = u_ff.copy()
        if self._seed is not None:  # first tick after reset: continue from the actual state
            if c.mode == "closed":
                self._du = self._seed[0] - u_ff
                self._dh = self._seed[1] - h_ff
            self._seed = None

        age = self._age(state)
        degraded = "ok" if age <= c.max_age_hold_s else ("hold" if age <= c.max_age_pause_s else "pause")
        err_mm = np.zeros(3)
        e_u = np.zeros(4)
        kp = self._kp
        if c.mode == "closed" and degraded == "ok":
            tips = state.seg_tips_mm
            err_mm = ref - tips[-1]
            u_c = psi_to_u(measured_config(g, tips, self._last_h))
            e_u = u_d - u_c
            if adapt:
                self._model.update(self._u_lag, u_c)
            du_old = self._du.copy()
            if c.law == "paper":
                self._du = self._du + c.gain_per_dt(kp, dt_s) * e_u
                self._dh = self._dh + float(c.gain_per_dt(c.kz, dt_s)) * float(err_mm[2])
            else:
                u_now = u_ff + self._du
                jac, t_cfg = self._task_jacobian(u_now, h_ff + self._dh, u_c)
                self._fuse_tangent(state, t_cfg, dt_s)
                y = np.concatenate([tips[-1], t_cfg + self._t_bias])
                e_y = np.concatenate([ref, [0.0, 0.0]]) - y
                step = np.linalg.solve(jac.T @ jac + c.damping * np.eye(5), jac.T @ e_y)
                k = float(c.gain_per_dt(c.k_task, dt_s))
                self._du = self._du + k * step[:4]
                self._dh = self._dh + k * float(step[4])
            self._bound_integrators(du_old)

        if degraded == "pause" and c.mode == "closed":
            cmd = self._last_cmd
        else:
            u_lead = u_ff
            if c.inverts_lag and c.model_lag_s > 0 and dt_s > 0:
                # feed-forward only (the feedback loop must see the real lag, or it loses its margin):
                # choose it so the nominal lag x' = (u - x)/tau of the feed-forward reaches u_ff in one tick
                a = 1.0 - math.exp(-dt_s / c.model_lag_s)
                u_lead = self._x_ff + (u_ff - self._x_ff) / a
                self._x_ff = self._x_ff + a * (u_lead - self._x_ff)
            else:
                self._x_ff = u_ff
            cmd = self._compose(u_lead + self._du, h_ff + self._dh)
            if c.mode == "closed" and c.law == "improved" and cmd is not self._last_cmd:
                cmd = self._compensate_cables(cmd, u_pre, self._model.invert(u_pre) if adapt else u_pre)
        # lag model for the estimator's occlusion bridging
        if c.model_lag_s > 0:
            a = 1.0 - math.exp(-dt_s / c.model_lag_s)
            self._u_lag = self._u_lag + a * (psi_to_u(cmd.psi_rad) - self._u_lag)
        else:
            self._u_lag = psi_to_u(cmd.psi_rad)
        self._last_cmd, self._last_h = cmd, cmd.slide_mm
        kdiag = self._kdiag
        v = 0.5 * float(e_u @ (kdiag * e_u))
        psi_d_dot = np.zeros(4) if self._prev_u_d is None or dt_s <= 0 else u_d - self._prev_u_d
        vdot = float((1 - c.lambda_) * e_u @ (kdiag * psi_d_dot) - c.lambda_ * e_u @ (kdiag * kdiag * e_u))
        self._prev_u_d = u_d
        return ControlOutput(command=cmd, degraded=degraded, psi_desired=psi_d, h_desired_mm=float(h_d),
                             error_mm=err_mm, error_psi=e_u, lyapunov_v=v, lyapunov_vdot_pred=vdot,
                             age_s=float(age), law=c.law if c.mode == "closed" else "open")

    def _fuse_tangent(self, state: TipState, t_cfg: np.ndarray, dt_s: float) -> None:
        """The configuration's tangent is precise but biased (base offset, body not PCC); the blue
        markers' is unbiased but noisy: complementary filter, bias low-passed over tangent_bias_tau_s."""
        d = state.tip_direction
        ages = [state.marker_age_s.get(m, math.inf) for m in ("tip_marker_1", "tip_marker_2")]
        if d is None or max(ages) > self.config.max_age_hold_s or not np.all(np.isfinite(d)):
            return
        a = 1.0 - math.exp(-dt_s / self.config.tangent_bias_tau_s)
        self._t_bias = self._t_bias + a * (np.asarray(d, float)[:2] - t_cfg - self._t_bias)

    def _age(self, state: TipState | None) -> float:
        if state is None or not state.valid or not np.all(np.isfinite(state.seg_tips_mm)):
            return math.inf
        ages = [state.marker_age_s.get(m, math.inf) for m in ("seg1_tip", "seg2_tip")]
        return float(max(ages))

    def _bound_integrators(self, du_old: np.ndarray) -> None:
        """Anti-windup: |du_k| may not grow beyond max_correction_rad (a larger seed may shrink)."""
        c = self.config
        for k in range(2):
            sl = slice(2 * k, 2 * k + 2)
            n, n_old = float(np.hypot(*self._du[sl])), float(np.hypot(*du_old[sl]))
            if n > c.max_correction_rad and n > n_old:
                self._du[sl] *= max(c.max_correction_rad, n_old) / n
        self._dh = float(np.clip(self._dh, -c.max_slide_correction_mm, c.max_slide_correction_mm))

    def _compose(self, u_cmd: np.ndarray, h_cmd: float) -> Command:
        if not (np.all(np.isfinite(u_cmd)) and math.isfinite(h_cmd)):
            self._du, self._dh = np.zeros(4), 0.0
            return self._last_cmd  # never forward a non-finite command
        return clamp_command(self.geometry, u_to_psi(u_cmd), h_cmd)

    def _compensate_cables(self, cmd: Command, u_pre: np.ndarray, u_pre_model: np.ndarray) -> Command:
        """Inverse of the cables' pretension slack (deadband around zero) and friction play
        (backlash): the goal gets + slack * sign(q) (smoothed) and leads by half the play in the
        direction of motion, taken from the previewed reference's cable goals -B u_pre (the slack's
        sign through the learnt plant map, u_pre_model, as it depends on where the cable is), not
        from the whole goal: they are smooth and noise-free, so noise through the feedback neither
        makes the play offset chatter nor passes through the deadband inverse's steep step, and the
        feedback cannot flip the direction (on a body with less play than the nominal such flips
        limit-cycle). The direction is held while the reference stands still."""
        c, g = self.config, self.geometry
        if c.cable_backlash_mm <= 0 and c.cable_slack_mm <= 0:
            return cmd
        q_pre, q_pre_m = -self._b @ u_pre, -self._b @ u_pre_model
        if not (np.all(np.isfinite(q_pre)) and np.all(np.isfinite(q_pre_m))):
            return cmd
        q = np.asarray(cmd.cables_mm, float) + c.cable_slack_mm * np.tanh(q_pre_m / c.slack_smoothing_mm)
        if self._q_ext is not None:
            moving = np.abs(q_pre - self._q_ext) > 1e-9  # not rounding noise (u2 = -u1: distal cables still)
            self._q_dir[moving] = np.sign(q_pre - self._q_ext)[moving]
        self._q_ext = q_pre
        q = np.clip(q + 0.5 * c.cable_backlash_mm * self._q_dir, -g.cable_travel_mm, g.cable_travel_mm)
        return replace(cmd, cables_mm=q)
