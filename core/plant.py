"""Simulated plant: a cable-driven two-segment soft robot that is NOT the controller's PCC model.

Pure maths (no clock, no I/O): ``PcPlant.step(q_cmd_mm, h_mm, dt_s) -> PlantState``. Any model
with the same ``Plant`` protocol (e.g. a Cosserat rod) can replace it without touching the
controller, the sim drivers or the server.

Deviations from the model, in the order the signal meets them (all in ``PlantParams``):
1. actuator quantisation: XM430 4096 ticks/rev on a spool of ``spool_radius_mm``;
2. friction hysteresis: a backlash (play) operator of width ``hysteresis_mm`` per cable;
3. cable slack around pretension: a deadband of ``slack_mm`` per cable;
4. cable-radius mismatch: the plant inverts (6) with ``radius_scale`` x the model radius;
5. mechanical coupling: distal-cable tension also bends the proximal segment,
   u1 += ``coupling`` * u2 (u_k = theta_k (cos phi_k, sin phi_k)), which A in (30) ignores;
   with the verticalised strategy u2 ~ -u1, so the proximal segment under-bends and the tip tilts;
6. gravity sag on the inverted mount: theta_k -= ``gravity_rad`` * sin(tilt of segment k's mid-tangent)
   (the hanging body is pulled back toward the vertical);
7. viscoelastic first-order lag with time constant ``lag_s`` on u (singularity-free);
8. segment-length mismatch: true lengths = model lengths + ``length_delta_mm``; slide offset
   ``slide_offset_mm`` between commanded and real insertion.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Protocol

import numpy as np

from .config import RobotGeometry
from .errors import InvalidInputError
from .fastkin import TwoSegmentFK
from .kinematics import segment_position, segment_rotation

SCENARIOS = ("ideal", "paper", "harsh")

# Marker layout along the body (also used by the sim camera and the tracker's default specs).
NOZZLE_MARKER_OFFSETS_MM = (11.0, 27.0)  # tip_marker_1, tip_marker_2 along the tip tangent beyond seg2_tip


@dataclass(frozen=True)
class PlantParams:
    """Deviations of the simulated robot from the PCC model. Zero/one everywhere = ideal."""

    radius_scale: float = 1.0
    length_delta_mm: tuple[float, ...] = (0.0, 0.0)
    coupling: float = 0.0
    slack_mm: float = 0.0
    hysteresis_mm: float = 0.0
    lag_s: float = 0.0
    gravity_rad: float = 0.0
    spool_radius_mm: float = 10.0
    ticks_per_rev: int = 4096
    quantise: bool = True
    slide_offset_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in ("radius_scale", "coupling", "slack_mm", "hysteresis_mm", "lag_s", "gravity_rad",
                     "spool_radius_mm", "slide_offset_mm"):
            v = getattr(self, name)
            if not math.isfinite(float(v)):
                raise InvalidInputError(f"PlantParams.{name} must be finite, got {v!r}")
        if self.radius_scale <= 0 or self.spool_radius_mm <= 0 or self.ticks_per_rev < 1:
            raise InvalidInputError("radius_scale, spool_radius_mm and ticks_per_rev must be > 0")
        if min(self.slack_mm, self.hysteresis_mm, self.lag_s, self.gravity_rad) < 0:
            raise InvalidInputError("slack_mm, hysteresis_mm, lag_s, gravity_rad must be >= 0")

    @property
    def mm_per_tick(self) -> float:
        return 2.0 * math.pi * self.spool_radius_mm / self.ticks_per_rev


def scenario_params(name: str) -> PlantParams:
    """Named scenarios. ``paper``: open-loop tracking several mm and degrees off, like the hardware."""
    if name == "ideal":
        return PlantParams(quantise=False)
    if name == "paper":
        return PlantParams(radius_scale=1.05, length_delta_mm=(-1.5, 1.0), coupling=0.10, slack_mm=0.10,
                           hysteresis_mm=0.12, lag_s=0.12, gravity_rad=0.03, slide_offset_mm=0.8)
    if name == "harsh":
        return PlantParams(radius_scale=1.15, length_delta_mm=(-3.0, 2.5), coupling=0.22, slack_mm=0.25,
                           hysteresis_mm=0.3, lag_s=0.25, gravity_rad=0.07, slide_offset_mm=2.0)
    raise InvalidInputError(f"unknown scenario {name!r}; choose one of {SCENARIOS}")


@dataclass(frozen=True)
class PlantState:
    """True state of the robot (RCM frame, mm). ``markers_mm`` holds every marker centre."""

    t_s: float
    psi_true: np.ndarray  # (2n,)
    h_true_mm: float
    seg_tips_mm: np.ndarray  # (n, 3)
    tip_rotation: np.ndarray  # (3, 3)
    tip_angle_deg: float
    markers_mm: dict[str, np.ndarray]
    q_actual_mm: np.ndarray  # (n_cables,) quantised cable positions the servos hold
    geometry: RobotGeometry | None = None  # the plant's true geometry (for the backbone)

    @cached_property
    def backbone_mm(self) -> np.ndarray:
        """(k, 3) sampled centreline incl. nozzle, for rendering (computed on first use)."""
        return backbone_points(self.geometry, self.psi_true, self.h_true_mm)


class Plant(Protocol):
    geometry: RobotGeometry

    def reset(self, q_mm: np.ndarray | None = None, h_mm: float = 0.0) -> PlantState: ...
    def step(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> PlantState: ...
    @property
    def state(self) -> PlantState: ...


def _u_of(psi: np.ndarray) -> np.ndarray:
    u = np.empty_like(psi)
    u[0::2] = psi[0::2] * np.cos(psi[1::2])
    u[1::2] = psi[0::2] * np.sin(psi[1::2])
    return u


def _psi_of(u: np.ndarray) -> np.ndarray:
    psi = np.empty_like(u)
    psi[0::2] = np.hypot(u[0::2], u[1::2])
    psi[1::2] = np.arctan2(u[1::2], u[0::2])
    return psi


def backbone_points(geometry: RobotGeometry, psi: np.ndarray, h_mm: float, per_segment: int = 8) -> np.ndarray:
    """Centreline samples (k, 3) of every segment plus the nozzle, RCM frame."""
    fr = np.linspace(0.0, 1.0, per_segment + 1)[1:]
    base_p = np.array([0.0, 0.0, geometry.rcm_to_base_mm + h_mm])
    base_r = np.eye(3)
    pts = [base_p]
    for k in range(geometry.n_segments):
        th, ph = psi[2 * k], psi[2 * k + 1]
        # a sub-arc of fraction f has bending angle f*theta and length f*L
        local = segment_position(geometry.segment_lengths_mm[k] * fr, th * fr, np.full_like(fr, ph))
        pts.extend(base_p + local @ base_r.T)
        base_p = pts[-1]
        base_r = base_r @ segment_rotation(th, ph)
    pts.append(base_p + base_r[:, 2] * (NOZZLE_MARKER_OFFSETS_MM[-1] + 3.0))
    return np.array(pts)


class PcPlant:
    """Default plant: PCC kinematics with the true lengths, plus the deviations listed above."""

    def __init__(self, geometry: RobotGeometry, params: PlantParams | None = None):
        if geometry.n_segments != 2:
            raise InvalidInputError("the sim plant models the two-segment robot")
        self.geometry = geometry
        self.params = params or PlantParams()
        lengths = tuple(max(1.0, l + d) for l, d in zip(geometry.segment_lengths_mm, self.params.length_delta_mm))
        cables = tuple(replace(c, radius_mm=c.radius_mm * self.params.radius_scale) for c in geometry.cables)
        self.true_geometry = geometry.replace(segment_lengths_mm=lengths, cables=cables)
        self._pinv = -np.linalg.pinv(self.true_geometry.actuation_basis())
        self._fk = TwoSegmentFK(self.true_geometry)
        self.reset()

    # ---- internals ----------------------------------------------------------------------
    def _quantise(self, q: np.ndarray) -> np.ndarray:
        if not self.params.quantise:
            return q
        step = self.params.mm_per_tick
        return np.round(q / step) * step

    def _static_u(self, q_eff: np.ndarray) -> np.ndarray:
        u = self._pinv @ q_eff
        p = self.params
        u[0:2] = u[0:2] + p.coupling * u[2:4]
        if p.gravity_rad > 0:
            psi = _psi_of(u)
            tilt1 = psi[0] / 2
            # segment 2's mid tangent tilt: theta1 + (theta2/2) projected along phi2 relative to phi1
            tilt2 = abs(psi[0] + 0.5 * psi[2] * math.cos(psi[3]))
            for k, tilt in ((0, tilt1), (1, tilt2)):
                th = psi[2 * k]
                if th > 1e-9:
                    scale = max(0.0, th - p.gravity_rad * math.sin(min(abs(tilt), math.pi / 2))) / th
                    u[2 * k: 2 * k + 2] *= scale
        return u

    def _make_state(self) -> PlantState:
        g = self.true_geometry
        psi = _psi_of(self._u)
        h = self._h
        tips, r = self._fk.pose(self._u, h)  # = forward(g, psi, h) to ~1e-13 mm, without numpy overhead
        t = r[:, 2]
        markers = {
            "seg1_tip": tips[0].copy(),
            "seg2_tip": tips[1].copy(),
            "tip_marker_1": tips[1] + NOZZLE_MARKER_OFFSETS_MM[0] * t,
            "tip_marker_2": tips[1] + NOZZLE_MARKER_OFFSETS_MM[1] * t,
        }
        tip_angle_deg = math.degrees(math.atan2(math.hypot(t[0], t[1]), t[2]))
        return PlantState(t_s=self._t, psi_true=psi, h_true_mm=h, seg_tips_mm=tips, tip_rotation=r,
                          tip_angle_deg=tip_angle_deg, markers_mm=markers,
                          q_actual_mm=self._q_servo.copy(), geometry=g)

    # ---- public -------------------------------------------------------------------------
    def reset(self, q_mm: np.ndarray | None = None, h_mm: float = 0.0) -> PlantState:
        n = self.geometry.n_cables
        q = np.zeros(n) if q_mm is None else np.asarray(q_mm, float).copy()
        self._t = 0.0
        self._q_servo = self._quantise(q)
        self._q_play = self._q_servo.copy()
        self._u = self._static_u(self._eff(self._q_play))
        self._h = float(h_mm) + self.params.slide_offset_mm
        self._state = self._make_state()
        return self._state

    def _eff(self, q_play: np.ndarray) -> np.ndarray:
        s = self.params.slack_mm
        return np.sign(q_play) * np.maximum(np.abs(q_play) - s, 0.0)

    def step(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> PlantState:
        """Advance by dt_s holding the servo goal q_cmd_mm and the slide at h_cmd_mm."""
        q = np.asarray(q_cmd_mm, dtype=float)
        if q.shape != (self.geometry.n_cables,) or not np.all(np.isfinite(q)) or not math.isfinite(h_cmd_mm):
            raise InvalidInputError("plant input must be finite with one value per cable")
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise InvalidInputError(f"dt_s must be >= 0, got {dt_s}")
        self._q_servo = self._quantise(q)
        w = 0.5 * self.params.hysteresis_mm
        self._q_play = np.clip(self._q_play, self._q_servo - w, self._q_servo + w)
        target = self._static_u(self._eff(self._q_play))
        if self.params.lag_s > 0:
            a = 1.0 - math.exp(-dt_s / self.params.lag_s)
            self._u = self._u + a * (target - self._u)
        else:
            self._u = target
        self._h = float(h_cmd_mm) + self.params.slide_offset_mm
        self._t += dt_s
        self._state = self._make_state()
        return self._state

    @property
    def state(self) -> PlantState:
        return self._state
