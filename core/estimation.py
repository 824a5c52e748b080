"""State estimator: a constant-velocity Kalman filter per marker, with occlusion bridging.

Each marker has state (p, v) in the RCM frame (mm, mm/s); the three axes share one 2x2
covariance (isotropic noise), so the filter is a few float operations per marker. Measurements
are taken at the frame's capture time and the output is predicted to ``now_s`` (compensates
camera latency).

Occlusion, the paper's main limitation, is bridged three ways, best first:
1. rigid-body constraint: seg2_tip, tip_marker_1 and tip_marker_2 sit on one straight nozzle at
   known offsets, so any two of them give the third (a pseudo-measurement);
2. model aiding: when the caller passes ``model_points_mm`` (marker positions predicted from the
   commanded configuration, e.g. :meth:`vertip.core.control.TipController.model_markers_mm`), the
   filter keeps the residual measured - model; an occluded marker is the model plus its last
   residual, so it follows the commanded motion instead of drifting straight on;
3. otherwise the constant-velocity prediction with the velocity decaying (time constant
   ``velocity_decay_s``), which stops it overshooting corners.
``marker_age_s`` always reports the time since a marker was really seen by the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import RobotGeometry
from .errors import InvalidInputError
from .tracking import tip_angle_from_markers_deg
from .types import MARKERS, Measurement, TipState

FRAME_DT_DEFAULT_S = 0.05  # until two frames were seen: a 20 fps camera (the paper's)
FRAME_DT_MIN_S, FRAME_DT_MAX_S = 1.0 / 240.0, 0.2  # beyond: a gap, not a frame interval


@dataclass(frozen=True)
class EstimatorConfig:
    """Tip estimator tuning: noise levels (mm, mm/s^2), the innovation gate (mm) and time constants (s)."""

    # White-acceleration process noise (mm/s^2). None: ``frame_velocity_sigma_mm_s`` divided by the
    # measured camera frame interval, so the filter follows the same number of frames at any camera
    # rate. Measured on the fast star (11.25 s, 47.6 mm/s, `paper` plant, ground truth): at 60 fps
    # a fixed 400 lagged the corners (0.71 mm / 0.58 deg), ~1300 gives 0.44 mm / 0.47 deg; at 20 fps
    # 1500 doubled the estimate's p95 error (1.07 -> 1.79 mm), ~440 keeps it.
    accel_sigma_mm_s2: float | None = None
    frame_velocity_sigma_mm_s: float = 22.0  # velocity random walk per camera frame
    meas_sigma_mm: float = 0.6
    pseudo_sigma_mm: float = 1.2  # rigid-body pseudo-measurements
    gate_mm: float = 8.0  # reject innovations larger than this (+ 4 sigma) while tracking
    velocity_decay_s: float = 0.3
    residual_alpha: float = 0.3  # low-pass of the model residual per measurement


class _Track:
    """One marker's filter in plain floats (3-lists): numpy's per-call cost on (3,) vectors was
    most of the estimator's time in the 100 Hz tick."""

    __slots__ = ("p", "v", "pxx", "pxv", "pvv", "t", "seen_t", "residual")

    def __init__(self) -> None:
        self.p: list[float] | None = None  # mm, RCM frame; None until the first measurement
        self.v = [0.0, 0.0, 0.0]  # mm/s
        self.pxx, self.pxv, self.pvv = 1e4, 0.0, 1e4
        self.t: float | None = None  # filter time (s) of p and v
        self.seen_t: float | None = None  # last real (not pseudo) measurement (s)
        self.residual: list[float] | None = None  # low-passed p - model (mm)

    def predict(self, t: float, q: float) -> None:
        if self.p is None or self.t is None:
            raise RuntimeError("predict on a track that has no measurement yet")
        dt = t - self.t
        if dt <= 0:
            return
        self.p = [p + v * dt for p, v in zip(self.p, self.v, strict=True)]
        pxx = self.pxx + 2 * dt * self.pxv + dt * dt * self.pvv + q * dt**4 / 4
        pxv = self.pxv + dt * self.pvv + q * dt**3 / 2
        pvv = self.pvv + q * dt * dt
        self.pxx, self.pxv, self.pvv, self.t = pxx, pxv, pvv, t

    def correct(self, z: list[float], r: float) -> None:
        if self.p is None:
            raise RuntimeError("correct on a track that has no measurement yet")
        s = self.pxx + r
        kx, kv = self.pxx / s, self.pxv / s
        innov = [zi - p for zi, p in zip(z, self.p, strict=True)]
        self.p = [p + kx * i for p, i in zip(self.p, innov, strict=True)]
        self.v = [v + kv * i for v, i in zip(self.v, innov, strict=True)]
        self.pxx, self.pxv, self.pvv = (1 - kx) * self.pxx, (1 - kx) * self.pxv, self.pvv - kv * self.pxv


class TipEstimator:
    """``update(meas | None, now_s, model_points_mm=None) -> TipState``."""

    def __init__(
        self, geometry: RobotGeometry, *, config: EstimatorConfig | None = None, markers: tuple[str, ...] = MARKERS
    ):
        self.geometry = geometry
        self.config = config or EstimatorConfig()
        self.markers = tuple(markers)
        self.rejected = 0
        self.frame_dt_s: float | None = None  # running camera frame interval (s), from the frames' times
        self._last_meas_t: float | None = None
        self.reset()

    def reset(self, state: TipState | dict[str, np.ndarray] | None = None, now_s: float | None = None) -> None:
        """Forget everything, or re-seed from a TipState / dict of marker positions (age 0)."""
        self._tracks = {m: _Track() for m in self.markers}
        self._last_theta = 0.0
        if state is None:
            return
        pts = (
            state if isinstance(state, dict) else {"seg1_tip": state.seg_tips_mm[0], "seg2_tip": state.seg_tips_mm[-1]}
        )
        t0 = float(now_s if now_s is not None else getattr(state, "t_s", 0.0))
        for m, p in pts.items():
            if m in self._tracks:
                tr = self._tracks[m]
                tr.p, tr.t, tr.seen_t = np.asarray(p, float).reshape(3).tolist(), t0, t0
                tr.pxx, tr.pxv, tr.pvv = self.config.meas_sigma_mm**2, 0.0, 100.0

    # ---- helpers ------------------------------------------------------------------------
    def _observe_frame(self, t_meas: float) -> None:
        last, self._last_meas_t = self._last_meas_t, t_meas
        if last is None or not (0.0 < t_meas - last <= FRAME_DT_MAX_S):  # first frame, or a gap/occlusion
            return
        dt = t_meas - last
        self.frame_dt_s = dt if self.frame_dt_s is None else self.frame_dt_s + 0.05 * (dt - self.frame_dt_s)

    def accel_sigma_mm_s2(self) -> float:
        """The process noise in use (mm/s^2): the configured one, else per-frame velocity sigma / frame interval."""
        c = self.config
        if c.accel_sigma_mm_s2 is not None:
            return float(c.accel_sigma_mm_s2)
        dt = self.frame_dt_s if self.frame_dt_s is not None else FRAME_DT_DEFAULT_S
        return c.frame_velocity_sigma_mm_s / min(max(dt, FRAME_DT_MIN_S), FRAME_DT_MAX_S)

    @staticmethod
    def _finite_points(meas: Measurement | None) -> dict[str, list[float]]:
        if meas is None:
            return {}
        out = {}
        for k, v in meas.points_mm.items():
            a = np.asarray(v, float)
            if a.shape == (3,):
                xyz = a.tolist()
                if all(map(math.isfinite, xyz)):
                    out[k] = xyz
        return out

    def _pseudo(self, pts: dict[str, list[float]]) -> dict[str, list[float]]:
        """Complete the nozzle triple seg2_tip - tip_marker_1 - tip_marker_2 from any two."""
        o1, o2 = self.geometry.markers.nozzle_offsets_mm
        s, m1, m2 = pts.get("seg2_tip"), pts.get("tip_marker_1"), pts.get("tip_marker_2")
        if s is None and m1 is not None and m2 is not None:
            return {"seg2_tip": _along(m1, m2, -o1)}
        if m1 is None and s is not None and m2 is not None:
            return {"tip_marker_1": _along(s, m2, o1)}
        if m2 is None and s is not None and m1 is not None:
            return {"tip_marker_2": _along(s, m1, o2)}
        return {}

    # ---- public -------------------------------------------------------------------------
    def update(
        self, meas: Measurement | None, now_s: float, *, model_points_mm: dict[str, np.ndarray] | None = None
    ) -> TipState:
        """Fold one measurement (RCM frame, mm) taken at ``now_s`` (s) into the estimate; ``None`` = no frame.

        Returns the tip state: positions (mm, RCM frame), velocities (mm/s) and per-marker ages (s).
        ``model_points_mm`` (marker name -> RCM mm) fills markers the camera did not see."""
        if not math.isfinite(now_s):
            raise InvalidInputError(f"now_s must be finite, got {now_s!r}")
        c = self.config
        pts = self._finite_points(meas)
        t_meas = float(meas.t_s) if meas is not None and math.isfinite(meas.t_s) else now_s
        if pts:
            self._observe_frame(t_meas)
        q = self.accel_sigma_mm_s2() ** 2
        pseudo = self._pseudo(pts)
        for name, tr in self._tracks.items():
            z, r, real = pts.get(name), c.meas_sigma_mm**2, True
            if z is None and name in pseudo:
                z, r, real = pseudo[name], c.pseudo_sigma_mm**2, False
            if z is None:
                continue
            if tr.p is None or tr.t is None:
                tr.p, tr.v, tr.t = list(z), [0.0, 0.0, 0.0], t_meas
                tr.pxx, tr.pxv, tr.pvv = r, 0.0, 1e4
            else:
                if t_meas < tr.t:  # out-of-order frame: ignore
                    continue
                tr.predict(t_meas, q)
                tracking = tr.seen_t is not None and t_meas - tr.seen_t < 0.2
                gap = math.hypot(z[0] - tr.p[0], z[1] - tr.p[1], z[2] - tr.p[2])
                if tracking and gap > c.gate_mm + 4 * math.sqrt(tr.pxx + r):
                    self.rejected += 1
                    continue
                tr.correct(z, r)
            if real:
                tr.seen_t = t_meas
            if model_points_mm is not None and name in model_points_mm:
                mp = np.asarray(model_points_mm[name], float).tolist()
                res = [p - m for p, m in zip(tr.p, mp, strict=True)]
                old, a = tr.residual, c.residual_alpha
                tr.residual = res if old is None else [o + a * (x - o) for o, x in zip(old, res, strict=True)]
        return self._output(now_s, model_points_mm)

    def _output(self, now_s: float, model: dict[str, np.ndarray] | None) -> TipState:
        c = self.config
        est: dict[str, list[float]] = {}
        vel: dict[str, list[float]] = {}
        ages: dict[str, float] = {}
        tau = c.velocity_decay_s
        for name, tr in self._tracks.items():
            if tr.p is None or tr.t is None:  # set together by the first measurement
                ages[name] = math.inf
                continue
            age = now_s - tr.seen_t if tr.seen_t is not None else math.inf
            ages[name] = max(0.0, age)
            dt = max(0.0, now_s - tr.t)
            p, v = tr.p, tr.v
            if model is not None and name in model and tr.residual is not None and age > 0.15:
                est[name] = [m + r for m, r in zip(np.asarray(model[name], float).tolist(), tr.residual, strict=True)]
                f = math.exp(-age / tau)
                vel[name] = [x * f for x in v]
            elif age < 0.1:  # normal latency compensation
                est[name], vel[name] = [pi + vi * dt for pi, vi in zip(p, v, strict=True)], list(v)
            else:  # coasting: the velocity decays, so the position converges
                g, f = tau * (1.0 - math.exp(-dt / tau)), math.exp(-dt / tau)
                est[name], vel[name] = [pi + vi * g for pi, vi in zip(p, v, strict=True)], [x * f for x in v]
        n = self.geometry.n_segments
        seg_names = ("seg1_tip", "seg2_tip")[:n]
        nan3, zero3 = [math.nan] * 3, [0.0] * 3
        tips = np.array([est.get(m, nan3) for m in seg_names])
        vels = np.array([vel.get(m, zero3) for m in seg_names])
        direction = None
        if "tip_marker_1" in est and "tip_marker_2" in est:
            direction = self._nozzle_direction(est)
            if direction is not None:  # Θ of the fitted nozzle axis: the markers' Θ with less noise
                self._last_theta = tip_angle_from_markers_deg(np.zeros(3), direction)
        valid = all(self._tracks[m].p is not None for m in self.markers) and bool(np.isfinite(tips).all())
        if not valid:
            tips = np.nan_to_num(tips, nan=0.0)
        return TipState(
            t_s=now_s,
            seg_tips_mm=tips,
            seg_tip_vel_mm_s=vels,
            tip_angle_deg=self._last_theta,
            marker_age_s=ages,
            valid=valid,
            tip_direction=direction,
            frame_dt_s=self.frame_dt_s,
        )

    def _nozzle_direction(self, est: dict[str, list[float]]) -> np.ndarray | None:
        """Unit nozzle axis: least-squares line through seg2_tip, tip_marker_1 and tip_marker_2 at
        their known offsets 0, o1, o2 along it (the rigid nozzle of bridging rule 1). The lever of
        the three (their offsets' spread) is 1.7x that of the two blue markers alone, so the
        direction's noise is ~0.6x; without seg2_tip it is the two-marker direction."""
        o1, o2 = self.geometry.markers.nozzle_offsets_mm
        offs = {"seg2_tip": 0.0, "tip_marker_1": o1, "tip_marker_2": o2}
        names = ("seg2_tip", "tip_marker_1", "tip_marker_2") if "seg2_tip" in est else ("tip_marker_1", "tip_marker_2")
        w_mean = sum(offs[m] for m in names) / len(names)
        p_mean = [sum(est[m][i] for m in names) / len(names) for i in range(3)]
        # the slope of the fit (times sum w^2)
        d = [sum((offs[m] - w_mean) * (est[m][i] - p_mean[i]) for m in names) for i in range(3)]
        nd = math.hypot(*d)
        return np.array(d) / nd if nd > 1e-6 and all(map(math.isfinite, d)) else None

    def markers_mm(self) -> dict[str, np.ndarray]:
        """Last filtered position of every marker (at its own filter time)."""
        return {m: np.array(tr.p) for m, tr in self._tracks.items() if tr.p is not None}


def _along(a: list[float], b: list[float], offset: float) -> list[float]:
    """The point ``offset`` mm from ``a`` along the unit direction a -> b."""
    d = [y - x for x, y in zip(a, b, strict=True)]
    n = max(math.hypot(*d), 1e-9)
    return [x + offset * di / n for x, di in zip(a, d, strict=True)]
