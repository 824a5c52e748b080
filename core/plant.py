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
   ``slide_offset_mm`` between commanded and real insertion;
9. curvature non-uniformity: each segment is two equal-length arcs in one plane whose bending
   angles are theta (1 + ``curvature_skew``) / 2 and theta (1 - ``curvature_skew``) / 2 (> 0: the
   proximal half bends more, as tendon friction makes it); the tip orientation keeps theta.

Scenario names (``ideal``, ``paper``, ``harsh``, ``cosserat``, ``random:SEED``) resolve in
:mod:`vertip.core.plants.registry`.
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
from .markers import DEFAULT_MARKER_LAYOUT
from .validation import check, check_each

SCENARIOS = ("ideal", "paper", "harsh")

# Marker layout along the body (also used by the sim camera and the tracker's default specs).
NOZZLE_MARKER_OFFSETS_MM = DEFAULT_MARKER_LAYOUT.nozzle_offsets_mm  # the simulator paints the default layout


def body_markers(seg_tips_mm: np.ndarray, nozzle_axis: np.ndarray) -> dict[str, np.ndarray]:
    """Marker centres (mm) of a pose: the two segment tips and the nozzle markers at their offsets
    along the unit nozzle axis ``nozzle_axis`` (the distal tip frame's z), the default layout."""
    tip = seg_tips_mm[-1]
    return {
        "seg1_tip": seg_tips_mm[0].copy(),
        "seg2_tip": tip.copy(),
        "tip_marker_1": tip + NOZZLE_MARKER_OFFSETS_MM[0] * nozzle_axis,
        "tip_marker_2": tip + NOZZLE_MARKER_OFFSETS_MM[1] * nozzle_axis,
    }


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
    curvature_skew: float = 0.0

    def __post_init__(self) -> None:
        for name in ("radius_scale", "spool_radius_mm"):
            check(f"PlantParams.{name}", getattr(self, name), gt=0)
        for name in ("slack_mm", "hysteresis_mm", "lag_s", "gravity_rad"):
            check(f"PlantParams.{name}", getattr(self, name), ge=0)
        for name in ("coupling", "slide_offset_mm"):
            check(f"PlantParams.{name}", getattr(self, name))
        check("PlantParams.curvature_skew", self.curvature_skew, ge=-0.9, le=0.9)
        check("PlantParams.ticks_per_rev", self.ticks_per_rev, ge=1, integer=True)
        object.__setattr__(self, "length_delta_mm", check_each("PlantParams.length_delta_mm", self.length_delta_mm))

    @property
    def mm_per_tick(self) -> float:
        """Cable length per servo encoder tick, mm (spool circumference / ticks per revolution)."""
        return 2.0 * math.pi * self.spool_radius_mm / self.ticks_per_rev


def scenario_params(name: str) -> PlantParams:
    """Named scenarios. ``paper``: open-loop tracking several mm and degrees off, like the hardware."""
    if name == "ideal":
        return PlantParams(quantise=False)
    if name == "paper":
        return PlantParams(
            radius_scale=1.05,
            length_delta_mm=(-1.5, 1.0),
            coupling=0.10,
            slack_mm=0.10,
            hysteresis_mm=0.12,
            lag_s=0.12,
            gravity_rad=0.03,
            slide_offset_mm=0.8,
        )
    if name == "harsh":
        return PlantParams(
            radius_scale=1.15,
            length_delta_mm=(-3.0, 2.5),
            coupling=0.22,
            slack_mm=0.25,
            hysteresis_mm=0.3,
            lag_s=0.25,
            gravity_rad=0.07,
            slide_offset_mm=2.0,
        )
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
        if self.geometry is None:
            raise InvalidInputError("this plant state carries no geometry to sample the backbone from")
        return backbone_points(self.geometry, self.psi_true, self.h_true_mm)


class Plant(Protocol):
    """What the simulator needs of a plant model (PCC :class:`PcPlant`, the Cosserat rod, ...)."""

    geometry: RobotGeometry

    def reset(self, q_mm: np.ndarray | None = None, h_mm: float = 0.0) -> PlantState:
        """Put the plant at cable displacements ``q_mm`` (mm) and slide ``h_mm`` (mm); returns its state."""
        ...

    def step(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> PlantState:
        """Advance by ``dt_s`` (s) under commanded cable displacements and slide (mm); returns the new state."""
        ...

    @property
    def state(self) -> PlantState:
        """The current state (cables mm, slide mm, segment tips and markers in the RCM frame, mm)."""
        ...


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
        lengths = tuple(
            max(1.0, length + d)
            for length, d in zip(geometry.segment_lengths_mm, self.params.length_delta_mm, strict=True)
        )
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
        out: np.ndarray = np.round(q / step) * step
        return out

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
                    u[2 * k : 2 * k + 2] *= scale
        out: np.ndarray = u
        return out

    def _make_state(self) -> PlantState:
        g = self.true_geometry
        psi = _psi_of(self._u)
        h = self._h
        if self.params.curvature_skew:
            tips, r = self._skewed_pose(psi, h)
        else:
            tips, r = self._fk.pose(self._u, h)  # = forward(g, psi, h) to ~1e-13 mm, without numpy overhead
        t = r[:, 2]
        markers = body_markers(tips, t)
        tip_angle_deg = math.degrees(math.atan2(math.hypot(t[0], t[1]), t[2]))
        return PlantState(
            t_s=self._t,
            psi_true=psi,
            h_true_mm=h,
            seg_tips_mm=tips,
            tip_rotation=r,
            tip_angle_deg=tip_angle_deg,
            markers_mm=markers,
            q_actual_mm=self._q_servo.copy(),
            geometry=g,
        )

    def _skewed_pose(self, psi: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
        """Segment tips and tip rotation when each segment is two unequal arcs (item 9); scalar
        maths (this runs in every identification fit's inner loop)."""
        a = self.params.curvature_skew
        seg, rot = TwoSegmentFK._segment, TwoSegmentFK._rotation
        p = [0.0, 0.0, self.true_geometry.rcm_to_base_mm + h]
        r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        tips = []
        for k, length in enumerate(self.true_geometry.segment_lengths_mm):
            th, ph = float(psi[2 * k]), float(psi[2 * k + 1])
            c, s_ = math.cos(ph), math.sin(ph)
            for frac in (0.5 * (1.0 + a), 0.5 * (1.0 - a)):
                cp, sp, ct, st, rad, ax = seg(th * frac * c, th * frac * s_, 0.5 * length)
                loc = (rad * cp, rad * sp, ax)
                p = [p[i] + r[i][0] * loc[0] + r[i][1] * loc[1] + r[i][2] * loc[2] for i in range(3)]
                r00, r01, r02, r11, r12, r20, r21, r22 = rot(cp, sp, ct, st)
                m = ((r00, r01, r02), (r01, r11, r12), (r20, r21, r22))
                r = [[sum(r[i][q] * m[q][j] for q in range(3)) for j in range(3)] for i in range(3)]
            tips.append(p)
        return np.array(tips), np.array(r)

    # ---- public -------------------------------------------------------------------------
    def reset(self, q_mm: np.ndarray | None = None, h_mm: float = 0.0) -> PlantState:
        """Put the plant at cable displacements ``q_mm`` (mm, default all zero) and slide ``h_mm`` (mm), at rest."""
        n = self.geometry.n_cables
        q = np.zeros(n) if q_mm is None else np.asarray(q_mm, float).copy()
        self._t = 0.0
        self._q_servo = self._quantise(q)
        self._q_play = self._q_servo.copy()
        self._u = self._static_u(self._eff(self._q_play))
        self._h = float(h_mm) + self.params.slide_offset_mm
        state = self._make_state()
        self._state: PlantState | None = state
        return state

    def _eff(self, q_play: np.ndarray) -> np.ndarray:
        s = self.params.slack_mm
        out: np.ndarray = np.sign(q_play) * np.maximum(np.abs(q_play) - s, 0.0)
        return out

    def step(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> PlantState:
        """Advance by dt_s holding the servo goal q_cmd_mm and the slide at h_cmd_mm."""
        q = np.asarray(q_cmd_mm, dtype=float)
        if q.shape != (self.geometry.n_cables,) or not np.all(np.isfinite(q)) or not math.isfinite(h_cmd_mm):
            raise InvalidInputError("plant input must be finite with one value per cable")
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise InvalidInputError(f"dt_s must be >= 0, got {dt_s}")
        self.advance(q, h_cmd_mm, dt_s)
        return self.state

    def advance(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> None:
        """``step`` without input checks and without building the state (it is built on first
        access of ``state``): the identification fit's inner loop."""
        self._q_servo = self._quantise(q_cmd_mm)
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
        self._state = None

    @property
    def state(self) -> PlantState:
        """The current state (cables mm, slide mm, segment tips and markers in the RCM frame, mm)."""
        state = self._state
        if state is None:
            state = self._state = self._make_state()
        return state
