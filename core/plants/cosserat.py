"""Quasi-static Cosserat-rod plant of the two tendon-driven segments (Rucker & Webster, T-RO 2011).

Pure maths (no clock, no I/O), behind the same ``Plant`` protocol as :class:`~vertip.core.plant.PcPlant`:
``CosseratPlant.step(q_cmd_mm, h_mm, dt_s) -> PlantState``.

Model (body frame of the rod, arc length s from the proximal base, +z of the RCM frame = down):
- Cosserat rod with bending, torsion, shear and extension: u = -K_bt^-1 m, v = e3 - K_se^-1 n, where
  n, m are the force and moment the proximal material exerts on the distal part at s. Agilus30:
  E from the geometry (0.8 MPa), G = E / (2 (1 + nu)), the paper's hollow section (4.5 / 1.8 mm).
- Tendons with general routing r_i(s) (here the paper's straight channels, r_i constant in the body
  frame at the geometry's cable radius and angle; every tendon runs from the base to the distal disk
  of its segment). Cutting rod *and* tendons at s (the free-body form of Rucker & Webster's
  eqs. 10-17), the tendons' load on the distal part is their tension at the cut along their own
  tangent t_i = (v + u x r_i) / |v + u x r_i|: m = sum T_i(s) r_i x t_i - M_ext, n = sum T_i(s) t_i - F_ext.
  For straight routing without external load this gives a constant curvature per segment, i.e.
  PCC is the exact limit (weightless, frictionless, inextensible body, rigid tendons).
- Tendon tension loss along the channels: capstan friction, T_i(s) = T_i(0) exp(-sigma_i mu beta_i(s)),
  beta the bending angle accumulated along the path; sigma_i in [-1, 1] is a Dahl-type friction
  state that turns with the tendon's sliding over ``friction_turn_mm`` (hysteresis that holds at rest).
- Tendons are elastic (``cable_ea_n`` over the channel plus ``shaft_cable_mm`` of free cable) with a
  pretension; a tendon whose path is shorter than its rest length goes slack (T = 0).
- Gravity on the inverted mount (along +z): the body's weight and a nozzle mass beyond the tip.
- Viscoelastic (Kelvin-Voigt) body: K (u - u*) + C du/dt, integrated implicitly (backward Euler),
  so each step is a static solve with stiffness K + C/dt.

Axial stiffness (an assumption, stated): a solid 0.8 MPa section (EA = 43 N) would shorten by ~20 %
under the ~5-10 N of tendon tension that the star's 90-degree S-bends need; under displacement
control every 1 % of shortening costs delta/r ~ 0.2 rad of bend, so that body could not reach the
paper's star, which the paper's robot does. The body's axial and shear stiffness are therefore 100x
the solid section's (``axial_stiffness_scale``: disks, the suction line in the channel); bending
and torsion keep the material's E and G.

Solve: the element curvatures/strains and the six tendon tensions, by a damped fixed point on the
shape combined with an active-set Newton step on the tensions (analytic Jacobian of the tendon path
lengths in the tensions). Each step is warm-started from the last one, so 2-3 iterations per 25 ms
sim step suffice; the first state is solved to convergence. Solve time: see the note of issue 13 and
``tests/test_plants_cosserat.py`` (a few ms per step on the shared CI machine).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..config import RobotGeometry
from ..errors import InvalidInputError
from ..kinematics import segment_config_from_position, segment_rotation
from ..plant import NOZZLE_MARKER_OFFSETS_MM, PlantState, body_markers

GRAVITY_MM_S2 = 9810.0


@dataclass(frozen=True)
class RodParams:
    """Material, tendon and solver parameters of :class:`CosseratPlant` (units in the names)."""

    poisson: float = 0.5  # Agilus30 is nearly incompressible
    density_g_mm3: float = 1.15e-3
    nozzle_mass_g: float = 1.5  # nozzle, markers and the suction line's share, 15 mm beyond the tip
    gravity_mm_s2: float = GRAVITY_MM_S2  # along +z_RCM (inverted mount); 0: weightless
    cable_ea_n: float = 8000.0  # tendon axial stiffness (0.4 mm braided UHMWPE line), N
    shaft_cable_mm: float = 150.0  # free cable between spool and base (adds compliance)
    pretension_n: float = 0.5
    friction_mu: float = 0.12  # capstan coefficient per rad of accumulated bending
    friction_turn_mm: float = 0.15  # sliding needed to reverse the friction direction
    viscosity_mpa_s: float = 1.0  # Kelvin-Voigt viscosity of the body (N s / mm^2)
    axial_stiffness_scale: float = 100.0  # x the solid section's EA, GA (module doc; 1e6: PCC limit)
    tip_force_n: tuple[float, float, float] = (0.0, 0.0, 0.0)  # external load at the tip, RCM frame
    modulus_scale: float = 1.0  # x E (material batch spread)
    length_delta_mm: tuple[float, float] = (0.0, 0.0)
    radius_scale: float = 1.0  # x the geometry's cable radius
    elements_per_segment: int = 8
    iterations: int = 2  # tension/strain iterations per step (warm-started)
    spool_radius_mm: float = 10.0
    ticks_per_rev: int = 4096
    quantise: bool = True
    slide_offset_mm: float = 0.0

    def __post_init__(self) -> None:
        for name in (
            "poisson",
            "density_g_mm3",
            "nozzle_mass_g",
            "gravity_mm_s2",
            "cable_ea_n",
            "shaft_cable_mm",
            "pretension_n",
            "friction_mu",
            "friction_turn_mm",
            "viscosity_mpa_s",
            "axial_stiffness_scale",
            "modulus_scale",
            "radius_scale",
            "spool_radius_mm",
            "slide_offset_mm",
        ):
            v = getattr(self, name)
            if not math.isfinite(float(v)):
                raise InvalidInputError(f"RodParams.{name} must be finite, got {v!r}")
        for name in (
            "cable_ea_n",
            "friction_turn_mm",
            "axial_stiffness_scale",
            "modulus_scale",
            "radius_scale",
            "spool_radius_mm",
        ):
            if getattr(self, name) <= 0:
                raise InvalidInputError(f"RodParams.{name} must be > 0")
        if (
            min(
                self.density_g_mm3,
                self.nozzle_mass_g,
                self.pretension_n,
                self.friction_mu,
                self.viscosity_mpa_s,
                self.shaft_cable_mm,
            )
            < 0
        ):
            raise InvalidInputError("densities, masses, pretension, friction, viscosity must be >= 0")
        if not (-1.0 < self.poisson < 0.5 + 1e-12):
            raise InvalidInputError(f"poisson must be in (-1, 0.5], got {self.poisson}")
        if self.elements_per_segment < 2 or self.iterations < 1 or self.ticks_per_rev < 1:
            raise InvalidInputError("elements_per_segment >= 2, iterations >= 1, ticks_per_rev >= 1")
        if len(self.tip_force_n) != 3 or len(self.length_delta_mm) != 2:
            raise InvalidInputError("tip_force_n needs 3 values, length_delta_mm 2")

    @property
    def mm_per_tick(self) -> float:
        """Cable travel per motor tick (mm): spool circumference over ``ticks_per_rev``."""
        return 2.0 * math.pi * self.spool_radius_mm / self.ticks_per_rev


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (np.cross is slow on small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _expm_so3_batch(w: np.ndarray) -> np.ndarray:
    """Rodrigues exp(hat(w)) for (n, 3) rotation vectors -> (n, 3, 3)."""
    a = np.sqrt(np.einsum("ni,ni->n", w, w))
    small = a < 1e-6
    a_safe = np.where(small, 1.0, a)
    c1 = np.where(small, 1.0 - a * a / 6.0, np.sin(a_safe) / a_safe)
    c2 = np.where(small, 0.5 - a * a / 24.0, (1.0 - np.cos(a_safe)) / (a_safe * a_safe))
    k = np.zeros((len(w), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    out: np.ndarray = np.eye(3) + c1[:, None, None] * k + c2[:, None, None] * (k @ k)
    return out


@dataclass(frozen=True)
class RodPlantState(PlantState):
    """PlantState with the rod's own sampled centreline (not the PCC arcs of ``psi_true``)."""

    centreline_mm: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    tensions_n: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @cached_property
    def backbone_mm(self) -> np.ndarray:
        """(K, 3) rod centreline, RCM frame mm, with one point past the distal nozzle marker along the tip axis."""
        t = self.tip_rotation[:, 2]
        return np.vstack([self.centreline_mm, self.seg_tips_mm[-1] + t * (NOZZLE_MARKER_OFFSETS_MM[-1] + 3.0)])


class CosseratPlant:
    """Two tendon-driven Cosserat segments on the insertion slide (see the module docstring)."""

    # solver state, set by reset()
    _t: float
    _h: float
    _u: np.ndarray
    _v: np.ndarray
    _sigma: np.ndarray
    _tension: np.ndarray
    _rest_len: np.ndarray
    _q_servo: np.ndarray
    _pts: np.ndarray
    _rot_end: np.ndarray
    _path_excess: np.ndarray
    _state: RodPlantState

    def __init__(self, geometry: RobotGeometry, params: RodParams | None = None):
        if geometry.n_segments != 2:
            raise InvalidInputError("the Cosserat plant models the two-segment robot")
        self.geometry = geometry
        self.params = p = params or RodParams()
        lengths = tuple(max(5.0, ln + d) for ln, d in zip(geometry.segment_lengths_mm, p.length_delta_mm, strict=False))
        self.lengths_mm = lengths
        ne = p.elements_per_segment
        self._ds = np.repeat(np.array(lengths) / ne, ne)  # (n_el,)
        self._seg_of = np.repeat(np.arange(2), ne)
        e = geometry.youngs_modulus_mpa * p.modulus_scale
        g_mod = e / (2.0 * (1.0 + p.poisson))
        ro, ri = geometry.body_outer_radius_mm, geometry.body_inner_radius_mm
        area = math.pi * (ro**2 - ri**2)
        inertia = math.pi / 4.0 * (ro**4 - ri**4)
        self._k_bt = np.array([e * inertia, e * inertia, g_mod * 2 * inertia])
        self._c_bt = p.viscosity_mpa_s * np.array([inertia, inertia, 2 * inertia])
        s = p.axial_stiffness_scale
        self._k_se = s * np.array([g_mod * area * 5 / 6, g_mod * area * 5 / 6, e * area])
        self._c_se = p.viscosity_mpa_s * area * np.array([1 / 3, 1 / 3, 1.0])  # nu = 1/2: shear viscosity eta/3
        self._r = np.array(
            [
                [
                    c.radius_mm * p.radius_scale * math.cos(c.angle_rad),
                    c.radius_mm * p.radius_scale * math.sin(c.angle_rad),
                    0.0,
                ]
                for c in geometry.cables
            ]
        )
        self._pass = np.array([[c.segment >= k for c in geometry.cables] for k in self._seg_of], float)  # (n_el, 6)
        self._rest_path = self._pass.T @ self._ds  # straight, unstrained path length per tendon
        self._free_len = self._rest_path + p.shaft_cable_mm
        self._k_cable = p.cable_ea_n / self._free_len  # N per mm of stretch
        w = p.density_g_mm3 * 1e-3 * area * p.gravity_mm_s2 * 1e-3  # N per mm of body
        self._w_el = w * self._ds
        self._w_tip = p.nozzle_mass_g * 1e-3 * p.gravity_mm_s2 * 1e-3
        self.reset()

    # ---- shape ----------------------------------------------------------------------------
    def _integrate(self, u: np.ndarray, v: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Node positions (n_el+1, 3), element mid-frames (n_el, 3, 3), end rotation (RCM frame).
        Each element has constant u, v: its frame turns by exp(u ds); its chord (exact for a
        circular arc) lies along the mid-frame's v."""
        ds = self._ds
        half = _expm_so3_batch(u * (0.5 * ds)[:, None])
        a = np.sqrt(np.einsum("ni,ni->n", u, u)) * ds
        chord = ds * np.sinc(a / (2 * np.pi))  # sin(a/2)/(a/2)
        n = len(ds)
        mids = np.empty((n, 3, 3))
        rot = np.eye(3)
        for j in range(n):
            rm = rot @ half[j]
            mids[j] = rm
            rot = rm @ half[j]
        steps = np.einsum("nij,nj->ni", mids, v) * chord[:, None]
        pts = np.empty((n + 1, 3))
        pts[0] = (0.0, 0.0, self.geometry.rcm_to_base_mm + h)
        pts[1:] = pts[0] + np.cumsum(steps, axis=0)
        return pts, mids, rot

    def _tendons(
        self, u: np.ndarray, v: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For the given strains: |v + u x r_i| per element and tendon (n_el, 6), and each tendon's
        unit-tension moment and force on the distal part at each element (body frame, (n_el, 6, 3))
        with the capstan factor T_ij / T_i included; also the tangents' r_i x t_ij (for the Jacobian)."""
        t_vec = v[:, None, :] + _cross(u[:, None, :], self._r[None, :, :])
        t_norm = np.sqrt(np.einsum("eik,eik->ei", t_vec, t_vec))
        t_dir = t_vec / t_norm[..., None]
        # capstan loss along the path: accumulated bending angle up to each element's midpoint
        bend = np.hypot(u[:, 0], u[:, 1]) * self._ds
        beta = np.cumsum(bend) - 0.5 * bend
        loss = np.exp(-self._sigma[None, :] * self.params.friction_mu * beta[:, None]) * self._pass
        rxt = _cross(self._r[None, :, :], t_dir) * self._pass[..., None]
        return (
            t_norm * self._pass,
            rxt,
            t_dir[..., 2] * self._pass,
            loss[..., None] * rxt,
            loss * t_dir[..., 2],
            loss[..., None] * t_dir,
        )

    def _external(self, pts: np.ndarray, mids: np.ndarray, rot_end: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """External moment and force on the distal part at each element midpoint (body frame):
        gravity (+z) on every element beyond the midpoint (half of its own), the nozzle mass
        15 mm beyond the tip, and the tip force."""
        mid_pts = 0.5 * (pts[:-1] + pts[1:])
        tip = pts[-1]
        nozzle = tip + rot_end[:, 2] * 15.0
        wz = self._w_el
        n = len(wz)
        w_beyond = np.cumsum(wz[::-1])[::-1] - 0.5 * wz
        wp = np.cumsum((wz[:, None] * mid_pts)[::-1], axis=0)[::-1] - 0.5 * wz[:, None] * mid_pts
        f_tip = np.array(self.params.tip_force_n, float)
        f_dist = np.tile(f_tip, (n, 1))
        f_dist[:, 2] += w_beyond + self._w_tip
        lever = wp - w_beyond[:, None] * mid_pts + self._w_tip * (nozzle - mid_pts)  # sum_k w_k (p_k - p_j)
        m_ext = np.stack([lever[:, 1], -lever[:, 0], np.zeros(n)], axis=1)  # lever x (0, 0, 1)
        m_ext += _cross(tip - mid_pts, f_tip[None, :])
        return np.einsum("eji,ej->ei", mids, m_ext), np.einsum("eji,ej->ei", mids, f_dist)

    def _solve(
        self, q_mm: np.ndarray, h: float, dt_s: float, iterations: int, *, outer: int = 1, relax: float = 1.0
    ) -> None:
        """Advance the rod to equilibrium at cable goals q_mm (implicit Kelvin-Voigt over dt_s).
        The external loads are evaluated on the shape at the start of each of ``outer`` passes (the
        weight's share changes slowly); the tendon tensions and strains are iterated inside.
        ``relax`` < 1 under-relaxes the passes (static solves: the weight's geometric stiffness can
        exceed the soft body's, which makes the plain fixed point oscillate)."""
        visc = dt_s > 0 and self.params.viscosity_mpa_s > 0
        k_bt = self._k_bt + (self._c_bt / dt_s if visc else 0.0)
        k_se = self._k_se + (self._c_se / dt_s if visc else 0.0)
        u_prev, v_prev = self._u, self._v
        rest = self._rest_len + q_mm
        u, v, tension = self._u, self._v, self._tension
        e3 = np.array([0.0, 0.0, 1.0])
        for _ in range(outer):
            u0, v0 = u, v
            m_ext, f_ext = self._external(*self._integrate(u, v, h))
            for _ in range(iterations):
                t_norm, rxt, tz, mt, ntz, nt = self._tendons(u, v)
                path = self._ds @ t_norm
                # Jacobian of the path lengths in the proximal tensions through each element's u and v:
                # d|path_ij|/du_j = ds (r_i x t_ij), du_j/dT_k = -K^-1 (r_k x t_kj) loss_kj; axial alike
                jac = -np.einsum("eia,eka->ik", rxt * (self._ds[:, None] / k_bt)[:, None, :], mt)
                jac -= (tz * (self._ds / k_se[2])[:, None]).T @ ntz
                tension = self._newton_tension(tension, path - rest, jac)
                m_body = np.einsum("eik,i->ek", mt, tension) - m_ext
                n_body = np.einsum("eik,i->ek", nt, tension) - f_ext
                # constitutive law (implicit Kelvin-Voigt: K_eff x = -load + C x_prev / dt)
                if visc:
                    u = (-m_body + self._c_bt / dt_s * u_prev) / k_bt
                    v = (self._k_se * e3 - n_body + self._c_se / dt_s * v_prev) / k_se
                else:
                    u = -m_body / k_bt
                    v = e3 - n_body / k_se
            u, v = u0 + relax * (u - u0), v0 + relax * (v - v0)
            if outer > 1 and np.abs(u - u0).max() < 1e-9 and np.abs(v - v0).max() < 1e-9:
                break  # static solve converged (curvature change below 1e-9 per mm)
        self._u, self._v, self._tension = u, v, tension
        self._pts, _, self._rot_end = self._integrate(u, v, h)
        self._path_excess = self._ds @ self._tendons(u, v)[0] - rest

    def _newton_tension(self, tension: np.ndarray, excess: np.ndarray, jac: np.ndarray) -> np.ndarray:
        """Active-set Newton step for T = k max(0, path(T) - rest), the path linearised as
        path + J (T' - T): taut tendons satisfy it with T' >= 0, slack ones have T' = 0 and a
        predicted path below their rest length (a complementarity problem; J is negative definite)."""
        k = self._k_cable
        active = (excess > 0) | (tension > 0)
        new = np.zeros_like(tension)
        for _ in range(8):
            d = np.where(active, k, 0.0)
            new = np.linalg.solve(np.eye(len(k)) - d[:, None] * jac, d * (excess - jac @ tension))
            predicted = excess + jac @ (new - tension)
            drop = active & (new < 0)
            add = ~active & (predicted > 0)
            if not (drop.any() or add.any()):
                break
            active = (active & ~drop) | add
        out: np.ndarray = np.maximum(new, 0.0)
        return out

    # ---- state ----------------------------------------------------------------------------
    def _quantise(self, q: np.ndarray) -> np.ndarray:
        if not self.params.quantise:
            return q
        step = self.params.mm_per_tick
        out: np.ndarray = np.round(q / step) * step
        return out

    def _make_state(self) -> RodPlantState:
        ne = self.params.elements_per_segment
        pts, rot = self._pts, self._rot_end
        tips = np.array([pts[ne], pts[2 * ne]])
        t = rot[:, 2]
        h = self._h
        base = np.array([0.0, 0.0, self.geometry.rcm_to_base_mm + h])
        th1, ph1 = segment_config_from_position(tips[0] - base)
        r1 = segment_rotation(float(th1), float(ph1))
        th2, ph2 = segment_config_from_position(r1.T @ (tips[1] - tips[0]))
        psi = np.array([float(th1), float(ph1), float(th2), float(ph2)])
        markers = body_markers(tips, t)
        tip_angle_deg = math.degrees(math.atan2(math.hypot(t[0], t[1]), t[2]))
        return RodPlantState(
            t_s=self._t,
            psi_true=psi,
            h_true_mm=h,
            seg_tips_mm=tips,
            tip_rotation=rot.copy(),
            tip_angle_deg=tip_angle_deg,
            markers_mm=markers,
            q_actual_mm=self._q_servo.copy(),
            geometry=self.geometry,
            centreline_mm=pts.copy(),
            tensions_n=self._tension.copy(),
        )

    def reset(self, q_mm: np.ndarray | None = None, h_mm: float = 0.0) -> RodPlantState:
        """Static equilibrium (solved to convergence) at cable goals q_mm and slide h_mm."""
        n_el = len(self._ds)
        q = np.zeros(self.geometry.n_cables) if q_mm is None else np.asarray(q_mm, float).copy()
        self._t = 0.0
        self._u = np.zeros((n_el, 3))
        self._v = np.tile([0.0, 0.0, 1.0], (n_el, 1))
        self._sigma = np.zeros(self.geometry.n_cables)
        self._q_servo = self._quantise(q)
        self._h = float(h_mm) + self.params.slide_offset_mm
        # rest lengths: the body at q = 0 (straight up to its own weight) holds every tendon at the
        # pretension: solve the shape at fixed tensions, then set rest = path - stretch
        t0 = self.params.pretension_n
        self._tension = np.full(self.geometry.n_cables, t0)
        e3 = np.array([0.0, 0.0, 1.0])
        for _ in range(60):
            m_ext, f_ext = self._external(*self._integrate(self._u, self._v, self._h))
            t_norm, _, _, mt, _, nt = self._tendons(self._u, self._v)
            u_new = -(np.einsum("eik,i->ek", mt, self._tension) - m_ext) / self._k_bt
            v_new = e3 - (np.einsum("eik,i->ek", nt, self._tension) - f_ext) / self._k_se
            self._u = self._u + 0.3 * (u_new - self._u)
            self._v = self._v + 0.3 * (v_new - self._v)
        path0 = self._ds @ t_norm
        self._rest_len = path0 - t0 / self._k_cable
        self._solve(self._q_servo, self._h, 0.0, 4, outer=80, relax=0.3)
        self._state = self._make_state()
        return self._state

    def step(self, q_cmd_mm: np.ndarray, h_cmd_mm: float, dt_s: float) -> RodPlantState:
        """Advance by dt_s holding the servo goal q_cmd_mm and the slide at h_cmd_mm."""
        q = np.asarray(q_cmd_mm, dtype=float)
        if q.shape != (self.geometry.n_cables,) or not np.all(np.isfinite(q)) or not math.isfinite(h_cmd_mm):
            raise InvalidInputError("plant input must be finite with one value per cable")
        if not (dt_s >= 0 and math.isfinite(dt_s)):
            raise InvalidInputError(f"dt_s must be >= 0, got {dt_s}")
        q = self._quantise(q)
        # friction direction: pulling in (q falling) slides the tendon toward the base; loss distally
        self._sigma = np.clip(self._sigma - (q - self._q_servo) / self.params.friction_turn_mm, -1.0, 1.0)
        self._q_servo = q
        self._h = float(h_cmd_mm) + self.params.slide_offset_mm
        if dt_s > 0:
            self._solve(q, self._h, dt_s, self.params.iterations)
        self._t += dt_s
        self._state = self._make_state()
        return self._state

    @property
    def state(self) -> RodPlantState:
        """The plant state after the last step (RCM frame, mm, rad)."""
        return self._state

    @property
    def tensions_n(self) -> np.ndarray:
        """A copy of the cable tensions (N), one per cable."""
        return self._tension.copy()
