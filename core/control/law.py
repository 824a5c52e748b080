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
from .model import ChordInverse, OnlineModel, clamp_command, measured_config, psi_to_u, psi_to_u_floats, u_to_psi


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
        self._kdiag_f = self._kdiag.tolist()
        skew = self.config.model_curvature_skew if self.config.law == "improved" else 0.0
        self._chord = ChordInverse(skew) if skew else None
        self._damping_eye = self.config.damping * np.eye(5)  # the task step's Levenberg term
        self.reset(np.zeros(4), geometry.slide_min_mm)

    # ---- state --------------------------------------------------------------------------
    def reset(self, psi_rad: ArrayLike | None = None, h_mm: float | None = None) -> None:
        """Re-seed from the actual state: the next command equals (psi, h) exactly (no jump);
        the integral terms then move it toward the reference."""
        psi = np.zeros(4) if psi_rad is None else np.asarray(psi_rad, float)
        h = self.geometry.slide_min_mm if h_mm is None else float(h_mm)
        if psi.shape != (4,) or not np.isfinite(psi).all() or not math.isfinite(h):
            raise InvalidInputError("reset needs finite psi (4,) and h")
        # the tick's state in plain floats (4-lists): a dozen (4,) numpy operations a tick cost more
        # than the arithmetic they do
        self._seed: tuple[list[float], float] | None = (psi_to_u(psi).tolist(), h)
        self._du = [0.0] * 4
        self._dh = 0.0
        self._u_lag = psi_to_u(psi).tolist()
        self._x_ff: list[float] | None = None
        self._last_cmd = clamp_command(self.geometry, psi, h)
        self._last_h = h
        self._q_ext: np.ndarray | None = None  # previewed feed-forward cable goals of the last tick
        self._q_dir = np.zeros(self.geometry.n_cables)  # their direction of motion (0: unknown)
        self._prev_u_d: list[float] | None = None
        if not hasattr(self, "_t_bias"):
            self._t_bias = [0.0, 0.0]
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
    def _ff(self, ref: list[float]) -> tuple[list[float], float]:
        """Verticalised IK of a reference point: psi (theta1, phi1, theta2, phi2) rad and h mm."""
        th1, ph1, th2, ph2, h = self._ik.solve(ref[0], ref[1], ref[2])
        return [th1, ph1, th2, ph2], h

    def _task(self, u: np.ndarray, h: float) -> np.ndarray:
        """y = (tip xyz, tip tangent xy) of the model for (k, 4) u (scalar FK per row: cheaper
        than one batched numpy FK at this size)."""
        y = np.empty((len(u), 5))
        for i, row in enumerate(u.tolist()):
            _, tip, t = self._fk.tips_and_tangent(row, h)
            y[i] = (*tip, t[0], t[1])
        return y

    def _task_jacobian(
        self, u: np.ndarray | list[float], h: float, u_meas: np.ndarray | list[float]
    ) -> tuple[np.ndarray, np.ndarray]:
        """dy/d(u, h) at u (forward differences, step 1e-5) and the tangent xy of u_meas; plain
        floats (the same operations as the numpy form in the tests, ~5x cheaper per tick)."""
        eps = 1e-5
        fk = self._fk.tips_and_tangent
        u0 = u.tolist() if isinstance(u, np.ndarray) else list(u)
        _, p0, t0 = fk(u0, h)
        y0 = (p0[0], p0[1], p0[2], t0[0], t0[1])
        cols = []
        for i in range(4):
            ui = list(u0)
            ui[i] = ui[i] + eps
            _, p, t = fk(ui, h)
            cols.append([(a - b) / eps for a, b in zip((p[0], p[1], p[2], t[0], t[1]), y0, strict=True)])
        cols.append([0.0, 0.0, 1.0, 0.0, 0.0])  # d tip_z / d h
        _, _, tm = fk(u_meas.tolist() if isinstance(u_meas, np.ndarray) else list(u_meas), h)
        return np.array(cols).T, np.array((tm[0], tm[1]))

    # ---- main ---------------------------------------------------------------------------
    def update(
        self, ref_tip_mm: ArrayLike, ref_vel_mm_s: ArrayLike | None, state: TipState | None, now_s: float, dt_s: float
    ) -> ControlOutput:
        """One control tick toward ``ref_tip_mm`` (RCM frame, mm; velocity mm/s, may be None) at ``now_s``,
        ``dt_s`` s after the last; ``state`` None means no measurement. Returns the ControlOutput;
        raises InvalidInputError on a non-finite reference or a negative/non-finite ``dt_s``."""
        c, g = self.config, self.geometry
        ref = _finite_list(ref_tip_mm, 3)
        if ref is None:
            raise InvalidInputError(f"ref_tip_mm must be 3 finite numbers, got {ref_tip_mm!r}")
        if not (math.isfinite(dt_s) and dt_s >= 0 and math.isfinite(now_s)):
            raise InvalidInputError(f"dt_s must be finite >= 0 and now_s finite, got {dt_s!r}, {now_s!r}")
        vel = None if ref_vel_mm_s is None else _finite_list(ref_vel_mm_s, 3)
        psi_d, h_d = self._ff(ref)
        u_d = psi_to_u_floats(psi_d)
        lead = c.lead_at(dt_s)
        if lead > 0 and vel is not None and any(vel):
            psi_a, h_ff = self._ff([r + v * lead for r, v in zip(ref, vel, strict=True)])
            u_ff = psi_to_u_floats(psi_a)
        else:
            u_ff, h_ff = u_d, h_d
        # the reference's preview by the lag (the lag-inverted command leads it by about that much):
        # where the cable inverse takes the cable motion from, free of feedback and noise
        u_pre = u_ff
        if lead > 0 and c.inverts_lag:
            r = c.model_lag_s / lead
            u_pre = [f + (f - d) * r for f, d in zip(u_ff, u_d, strict=True)]
        adapt = c.mode == "closed" and c.law == "improved" and c.adapt
        if adapt:
            u_ff = self._model.invert(np.array(u_ff)).tolist()
        if self._x_ff is None:
            self._x_ff = list(u_ff)
        if self._seed is not None:  # first tick after reset: continue from the actual state
            if c.mode == "closed":
                self._du = [s0 - f for s0, f in zip(self._seed[0], u_ff, strict=True)]
                self._dh = self._seed[1] - h_ff
            self._seed = None

        bridged = self._bridged(state)
        age = self._age(state, bridged)
        degraded = "ok" if age <= c.max_age_hold_s else ("hold" if age <= c.max_age_pause_s else "pause")
        err_mm = [0.0, 0.0, 0.0]
        e_u = [0.0, 0.0, 0.0, 0.0]
        if c.mode == "closed" and degraded == "ok" and state is not None:
            tips = state.seg_tips_mm
            tip = tips[-1].tolist()
            err_mm = [r - t for r, t in zip(ref, tip, strict=True)]
            u_c_a = psi_to_u(measured_config(g, tips, self._last_h, self._chord))
            u_c = u_c_a.tolist()
            e_u = [d - m for d, m in zip(u_d, u_c, strict=True)]
            if adapt and not bridged:  # a bridged seg1_tip is the model itself: nothing to learn
                self._model.update(np.array(self._u_lag), u_c_a, c.reference_rate_hz * dt_s)
            du_old = list(self._du)
            if c.law == "paper":
                gain = c.gain_per_dt(self._kp, dt_s).tolist()
                self._du = [d + k * e for d, k, e in zip(self._du, gain, e_u, strict=True)]
                self._dh = self._dh + float(c.gain_per_dt(c.kz, dt_s)) * err_mm[2]
            else:
                u_now = [f + d for f, d in zip(u_ff, self._du, strict=True)]
                jac, t_cfg = self._task_jacobian(u_now, h_ff + self._dh, u_c)
                tx, ty = t_cfg.tolist()
                self._fuse_tangent(state, (tx, ty), dt_s)
                bx, by = self._t_bias
                e_y = np.array((err_mm[0], err_mm[1], err_mm[2], -(tx + bx), -(ty + by)))
                jt = jac.T
                step = np.linalg.solve(jt @ jac + self._damping_eye, jt @ e_y).tolist()
                k = c.task_gain(dt_s, state.frame_dt_s)
                self._du = [d + k * x for d, x in zip(self._du, step[:4], strict=True)]
                self._dh = self._dh + k * step[4]
            self._bound_integrators(du_old)

        if degraded == "pause" and c.mode == "closed":
            cmd = self._last_cmd
        else:
            u_lead = u_ff
            if c.inverts_lag and c.model_lag_s > 0 and dt_s > 0:
                # feed-forward only (the feedback loop must see the real lag, or it loses its margin):
                # choose it so the nominal lag x' = (u - x)/tau of the feed-forward reaches u_ff in one tick
                a = 1.0 - math.exp(-dt_s / c.model_lag_s)
                x = self._x_ff
                u_lead = [xi + (f - xi) / a for xi, f in zip(x, u_ff, strict=True)]
                self._x_ff = [xi + a * (ul - xi) for xi, ul in zip(x, u_lead, strict=True)]
            else:
                self._x_ff = list(u_ff)
            cmd = self._compose([ul + d for ul, d in zip(u_lead, self._du, strict=True)], h_ff + self._dh)
            if c.mode == "closed" and c.law == "improved" and cmd is not self._last_cmd and c.compensates_cables:
                u_pre_a = np.array(u_pre)
                cmd = self._compensate_cables(cmd, u_pre_a, self._model.invert(u_pre_a) if adapt else u_pre_a)
        # lag model for the estimator's occlusion bridging
        u_cmd = psi_to_u(cmd.psi_rad).tolist()
        if c.model_lag_s > 0:
            a = 1.0 - math.exp(-dt_s / c.model_lag_s)
            self._u_lag = [x + a * (uc - x) for x, uc in zip(self._u_lag, u_cmd, strict=True)]
        else:
            self._u_lag = u_cmd
        self._last_cmd, self._last_h = cmd, cmd.slide_mm
        kd = self._kdiag_f
        v = 0.5 * sum(e * k * e for e, k in zip(e_u, kd, strict=True))
        prev = self._prev_u_d
        psi_d_dot = [0.0] * 4 if prev is None or dt_s <= 0 else [d - p for d, p in zip(u_d, prev, strict=True)]
        lam = c.lambda_
        vdot = (1 - lam) * sum(e * k * p for e, k, p in zip(e_u, kd, psi_d_dot, strict=True)) - lam * sum(
            e * k * k * e for e, k in zip(e_u, kd, strict=True)
        )
        self._prev_u_d = u_d
        return ControlOutput(
            command=cmd,
            degraded=degraded,
            psi_desired=np.array(psi_d),
            h_desired_mm=float(h_d),
            error_mm=np.array(err_mm),
            error_psi=np.array(e_u),
            lyapunov_v=float(v),
            lyapunov_vdot_pred=float(vdot),
            age_s=float(age),
            law=c.law if c.mode == "closed" else "open",
            bridged=bridged,
        )

    def _fuse_tangent(self, state: TipState, t_cfg: tuple[float, float], dt_s: float) -> None:
        """The configuration's tangent is precise but biased (base offset, body not PCC); the nozzle
        markers' (state.tip_direction) is unbiased but noisy: complementary filter, bias low-passed
        over tangent_bias_tau_s."""
        d = state.tip_direction
        ages = [state.marker_age_s.get(m, math.inf) for m in ("tip_marker_1", "tip_marker_2")]
        if d is None or max(ages) > self.config.max_age_hold_s or not np.isfinite(d).all():
            return
        a = 1.0 - math.exp(-dt_s / self.config.tangent_bias_tau_s)
        dx, dy = float(d[0]), float(d[1])
        bx, by = self._t_bias
        self._t_bias = [bx + a * (dx - t_cfg[0] - bx), by + a * (dy - t_cfg[1] - by)]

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

    def _bound_integrators(self, du_old: list[float]) -> None:
        """Anti-windup: |du_k| may not grow beyond max_correction_rad (a larger seed may shrink)."""
        c = self.config
        du = self._du
        for k in (0, 2):
            n, n_old = math.hypot(du[k], du[k + 1]), math.hypot(du_old[k], du_old[k + 1])
            if n > c.max_correction_rad and n > n_old:
                f = max(c.max_correction_rad, n_old) / n
                du[k], du[k + 1] = du[k] * f, du[k + 1] * f
        self._dh = min(max(float(self._dh), -c.max_slide_correction_mm), c.max_slide_correction_mm)

    def _compose(self, u_cmd: list[float], h_cmd: float) -> Command:
        if not (all(map(math.isfinite, u_cmd)) and math.isfinite(h_cmd)):
            self._du, self._dh = [0.0] * 4, 0.0
            return self._last_cmd  # never forward a non-finite command
        return clamp_command(self.geometry, u_to_psi(np.array(u_cmd)), h_cmd)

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
        if not c.compensates_cables:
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


def _finite_list(x: ArrayLike, n: int) -> list[float] | None:
    """``x`` as n finite floats, or None (any shape that flattens to n values, like reshape(-1))."""
    try:
        v = (x if type(x) is np.ndarray else np.asarray(x, dtype=float)).reshape(-1).tolist()
    except (TypeError, ValueError):
        return None
    if len(v) != n:
        return None
    v = [float(a) for a in v]
    return v if all(map(math.isfinite, v)) else None
