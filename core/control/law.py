"""TipController: the paper's law (31) and the default task-space law (see the package doc)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike

from ..config import RobotGeometry
from ..errors import InvalidInputError
from ..fastkin import TwoSegmentFK
from ..ik import PointIK
from ..types import Command, TipState
from .config import ControllerConfig
from .model import ChordInverse, OnlineModel, clamp_command, measured_config, psi_to_u, u_to_psi


@dataclass(frozen=True)
class ControlOutput:
    """One controller tick: the command and what it was computed from.

    Desired config ``psi_desired`` in rad, slide and tip error in mm (RCM frame), ``age_s`` in s."""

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
    bridged: tuple[str, ...] = ()  # markers unseen but not needed this tick (seg1_tip, model-bridged)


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
        # segments each cable runs through (its preload share: the distal cables' path is twice as long)
        self._spans = np.array([c.segment + 1 for c in geometry.cables], float)
        self._kp = np.broadcast_to(np.atleast_1d(np.asarray(self.config.kp, float)), (4,))
        self._kdiag = self.config.gain_per_dt(self._kp, 1.0 / self.config.reference_rate_hz)  # (35) per reference tick
        skew = self.config.model_curvature_skew if self.config.law == "improved" else 0.0
        self._chord = ChordInverse(skew) if skew else None
        self.reset(np.zeros(4), geometry.slide_min_mm)

    # ---- state --------------------------------------------------------------------------
    def reset(self, psi_rad: ArrayLike | None = None, h_mm: float | None = None) -> None:
        """Re-seed from the actual state: the next command equals (psi, h) exactly (no jump);
        the integral terms then move it toward the reference."""
        psi = np.zeros(4) if psi_rad is None else np.asarray(psi_rad, float)
        h = self.geometry.slide_min_mm if h_mm is None else float(h_mm)
        if psi.shape != (4,) or not np.isfinite(psi).all() or not math.isfinite(h):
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
        if not hasattr(self, "_t_bias"):
            self._t_bias = np.zeros(2)
        if not hasattr(self, "_model"):  # the learnt plant map survives resets (it is about the body)
            self._model = OnlineModel(self.config.adapt_forgetting, self.config.adapt_prior, self.config.model_coupling)

    @property
    def last_command(self) -> Command:
        """The last command issued (the clamped reset pose before the first ``update``)."""
        return self._last_cmd

    def model_markers_mm(self) -> dict[str, np.ndarray]:
        """Marker positions predicted from the commanded configuration through a nominal lag
        (pass to TipEstimator.update(model_points_mm=...) for occlusion bridging)."""
        u = self._u_lag
        if self.config.law == "improved" and self.config.adapt and self._model.n >= 20:
            u = self._model.predict(u)  # the learnt plant map: the residual left is small and slow
        tip1, tip2, t = self._fk.tips_and_tangent(u, self._last_h)
        tip2_a, t_a = np.array(tip2), np.array(t)
        o1, o2 = (float(v) for v in self.geometry.markers.nozzle_offsets_mm)
        return {
            "seg1_tip": np.array(tip1),
            "seg2_tip": tip2_a,
            "tip_marker_1": tip2_a + o1 * t_a,
            "tip_marker_2": tip2_a + o2 * t_a,
        }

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
        """dy/d(u, h) at u (forward differences, step 1e-5) and the tangent xy of u_meas; plain
        floats (the same operations as the numpy form in the tests, ~5x cheaper per tick)."""
        eps = 1e-5
        fk = self._fk.tips_and_tangent
        u0 = [float(x) for x in u]
        _, p0, t0 = fk(u0, h)
        y0 = (p0[0], p0[1], p0[2], t0[0], t0[1])
        j = np.zeros((5, 5))
        for i in range(4):
            ui = list(u0)
            ui[i] = ui[i] + eps
            _, p, t = fk(ui, h)
            j[:, i] = [(a - b) / eps for a, b in zip((p[0], p[1], p[2], t[0], t[1]), y0, strict=True)]
        j[2, 4] = 1.0  # d tip_z / d h
        _, _, tm = fk([float(x) for x in u_meas], h)
        return j, np.array((tm[0], tm[1]))

    # ---- main ---------------------------------------------------------------------------
    def update(
        self, ref_tip_mm: ArrayLike, ref_vel_mm_s: ArrayLike | None, state: TipState | None, now_s: float, dt_s: float
    ) -> ControlOutput:
        """One control tick toward ``ref_tip_mm`` (RCM frame, mm; velocity mm/s, may be None) at ``now_s``,
        ``dt_s`` s after the last; ``state`` None means no measurement. Returns the ControlOutput;
        raises InvalidInputError on a non-finite reference or a negative/non-finite ``dt_s``."""
        c, g = self.config, self.geometry
        ref = np.asarray(ref_tip_mm, dtype=float).reshape(-1)
        if ref.shape != (3,) or not np.isfinite(ref).all():
            raise InvalidInputError(f"ref_tip_mm must be 3 finite numbers, got {ref_tip_mm!r}")
        if not (math.isfinite(dt_s) and dt_s >= 0 and math.isfinite(now_s)):
            raise InvalidInputError(f"dt_s must be finite >= 0 and now_s finite, got {dt_s!r}, {now_s!r}")
        vel = None
        if ref_vel_mm_s is not None:
            vel = np.asarray(ref_vel_mm_s, float).reshape(-1)
            if vel.shape != (3,) or not np.isfinite(vel).all():
                vel = None
        psi_d, h_d = self._ff(ref)
        u_d = psi_to_u(psi_d)
        lead = c.lead_at(dt_s)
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

        bridged = self._bridged(state)
        age = self._age(state, bridged)
        degraded = "ok" if age <= c.max_age_hold_s else ("hold" if age <= c.max_age_pause_s else "pause")
        err_mm = np.zeros(3)
        e_u = np.zeros(4)
        kp = self._kp
        if c.mode == "closed" and degraded == "ok" and state is not None:
            tips = state.seg_tips_mm
            err_mm = ref - tips[-1]
            u_c = psi_to_u(measured_config(g, tips, self._last_h, self._chord))
            e_u = u_d - u_c
            if adapt and not bridged:  # a bridged seg1_tip is the model itself: nothing to learn
                self._model.update(self._u_lag, u_c, c.reference_rate_hz * dt_s)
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
                k = c.task_gain(dt_s, state.frame_dt_s)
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
        return ControlOutput(
            command=cmd,
            degraded=degraded,
            psi_desired=psi_d,
            h_desired_mm=float(h_d),
            error_mm=err_mm,
            error_psi=e_u,
            lyapunov_v=v,
            lyapunov_vdot_pred=vdot,
            age_s=float(age),
            law=c.law if c.mode == "closed" else "open",
            bridged=bridged,
        )

    def _fuse_tangent(self, state: TipState, t_cfg: np.ndarray, dt_s: float) -> None:
        """The configuration's tangent is precise but biased (base offset, body not PCC); the nozzle
        markers' (state.tip_direction) is unbiased but noisy: complementary filter, bias low-passed
        over tangent_bias_tau_s."""
        d = state.tip_direction
        ages = [state.marker_age_s.get(m, math.inf) for m in ("tip_marker_1", "tip_marker_2")]
        if d is None or max(ages) > self.config.max_age_hold_s or not np.isfinite(d).all():
            return
        a = 1.0 - math.exp(-dt_s / self.config.tangent_bias_tau_s)
        self._t_bias = self._t_bias + a * (np.asarray(d, float)[:2] - t_cfg - self._t_bias)

    def _bridged(self, state: TipState | None) -> tuple[str, ...]:
        """("seg1_tip",) when the improved closed law runs without it this tick: it is unseen
        (older than max_age_hold_s, at most max_bridge_s) while seg2_tip and both nozzle markers
        are fresh. The paper law needs it (its e_psi is per segment), so it never bridges."""
        c = self.config
        if state is None or c.mode != "closed" or c.law != "improved" or not state.valid:
            return ()
        age = state.marker_age_s
        nozzle = ("seg2_tip", "tip_marker_1", "tip_marker_2")
        a1 = age.get("seg1_tip", math.inf)
        if c.max_age_hold_s < a1 <= c.max_bridge_s and all(age.get(m, math.inf) <= c.max_age_hold_s for m in nozzle):
            return ("seg1_tip",)
        return ()

    def needed_markers(self, state: TipState | None) -> tuple[str, ...]:
        """The markers the law needs this tick: a supervisor's tracking-loss rule looks only at these."""
        names = (
            tuple(state.marker_age_s) if state is not None else ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2")
        )
        bridged = self._bridged(state)
        return tuple(m for m in names if m not in bridged)

    def _age(self, state: TipState | None, bridged: tuple[str, ...] = ()) -> float:
        if state is None or not state.valid or not np.isfinite(state.seg_tips_mm).all():
            return math.inf
        ages = [state.marker_age_s.get(m, math.inf) for m in ("seg1_tip", "seg2_tip") if m not in bridged]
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
        if not (np.isfinite(u_cmd).all() and math.isfinite(h_cmd)):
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
        limit-cycle). The direction is held while the reference stands still. Every cable is then
        pulled in by cable_preload_mm per segment it spans (common mode: no bend in the model)."""
        c, g = self.config, self.geometry
        if c.cable_backlash_mm <= 0 and c.cable_slack_mm <= 0 and c.cable_preload_mm <= 0:
            return cmd
        q_pre, q_pre_m = -self._b @ u_pre, -self._b @ u_pre_model
        if not (np.isfinite(q_pre).all() and np.isfinite(q_pre_m).all()):
            return cmd
        q = np.asarray(cmd.cables_mm, float) + c.cable_slack_mm * np.tanh(q_pre_m / c.slack_smoothing_mm)
        if self._q_ext is not None:
            moving = np.abs(q_pre - self._q_ext) > 1e-9  # not rounding noise (u2 = -u1: distal cables still)
            self._q_dir[moving] = np.sign(q_pre - self._q_ext)[moving]
        self._q_ext = q_pre
        q = q + 0.5 * c.cable_backlash_mm * self._q_dir - c.cable_preload_mm * self._spans
        q = np.clip(q, -g.cable_travel_mm, g.cable_travel_mm)
        return replace(cmd, cables_mm=q)
