"""Piecewise-constant-curvature kinematics (paper Section III-A/B), vectorised.

Configuration psi = (theta_1, phi_1, ..., theta_n, phi_n) in rad, shape (..., 2n); theta_k >= 0
is the bending angle, phi_k the bending-plane angle measured in segment k's base frame
(segment k-1's tip frame). Positions in mm. Frame of segment k's tip relative to its base:
R = Rz(phi) Ry(theta) Rz(-phi) (eq. 12), which has no twist about the backbone.

The exact tip position (3) is evaluated through sinc functions, so it is exact and smooth at
theta -> 0 without the paper's Taylor form (4); (4) stays available as model="taylor".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .config import RobotGeometry
from .errors import InvalidInputError

MODELS = ("exact", "taylor")


# ---- scalar shape functions (stable at theta = 0) ---------------------------------------
def sin_over(theta: ArrayLike) -> np.ndarray:
    """sin(theta)/theta."""
    out: np.ndarray = np.sinc(np.asarray(theta) / np.pi)
    return out


def versine_over(theta: ArrayLike) -> np.ndarray:
    """(1 - cos theta)/theta = (theta/2) * sinc(theta/2)^2."""
    t = np.asarray(theta)
    out: np.ndarray = 0.5 * t * np.sinc(t / (2 * np.pi)) ** 2
    return out


def d_sin_over(theta: ArrayLike) -> np.ndarray:
    """d/dtheta of sin(theta)/theta = (cos theta - sin theta/theta)/theta (series near 0)."""
    t = np.asarray(theta, dtype=float)
    small = np.abs(t) < 1e-2
    safe = np.where(small, 1.0, t)
    direct = (np.cos(safe) - np.sin(safe) / safe) / safe
    t2 = t * t
    series = t * (-1.0 / 3.0 + t2 * (1.0 / 30.0 - t2 / 840.0))
    return np.where(small, series, direct)


def d_versine_over(theta: ArrayLike) -> np.ndarray:
    """d/dtheta of (1-cos theta)/theta = sin(theta)/theta - (1-cos theta)/theta^2."""
    t = np.asarray(theta)
    out: np.ndarray = sin_over(t) - 0.5 * np.sinc(t / (2 * np.pi)) ** 2
    return out


def _taylor_versine_over(t: np.ndarray) -> np.ndarray:
    out: np.ndarray = t * (t**4 - 30 * t**2 + 360) / 720.0
    return out


def _taylor_sin_over(t: np.ndarray) -> np.ndarray:
    out: np.ndarray = (t**4 - 20 * t**2 + 120) / 120.0
    return out


def _check_model(model: str) -> None:
    if model not in MODELS:
        raise InvalidInputError(f"model must be one of {MODELS}, got {model!r}")


# ---- one segment --------------------------------------------------------------------------
def segment_position(
    length_mm: float | np.ndarray, theta: ArrayLike, phi: ArrayLike, model: str = "exact"
) -> np.ndarray:
    """Tip position of one segment in its base frame, eq. (3) (exact) or (4) (taylor). (..., 3) mm."""
    _check_model(model)
    theta = np.asarray(theta, dtype=float)
    phi = np.asarray(phi, dtype=float)
    if model == "exact":
        radial, axial = versine_over(theta), sin_over(theta)
    else:
        radial, axial = _taylor_versine_over(theta), _taylor_sin_over(theta)
    radial, axial = np.broadcast_arrays(radial * length_mm, axial * length_mm)
    return np.stack([radial * np.cos(phi), radial * np.sin(phi), axial * np.ones_like(phi)], axis=-1)


def segment_rotation(theta: ArrayLike, phi: ArrayLike) -> np.ndarray:
    """R_k^{k-1} = Rz(phi) Ry(theta) Rz(-phi), eq. (12). (..., 3, 3)."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    r = np.empty(theta.shape + (3, 3))
    r[..., 0, 0] = cp * cp * ct + sp * sp
    r[..., 0, 1] = cp * sp * (ct - 1)
    r[..., 0, 2] = cp * st
    r[..., 1, 0] = cp * sp * (ct - 1)
    r[..., 1, 1] = sp * sp * ct + cp * cp
    r[..., 1, 2] = sp * st
    r[..., 2, 0] = -cp * st
    r[..., 2, 1] = -sp * st
    r[..., 2, 2] = ct
    return r


def _rotation_partials(theta: ArrayLike, phi: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """dR/dtheta and dR/dphi of eq. (12). Each (..., 3, 3)."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    dt = np.empty(theta.shape + (3, 3))
    dt[..., 0, 0] = -cp * cp * st
    dt[..., 0, 1] = -cp * sp * st
    dt[..., 0, 2] = cp * ct
    dt[..., 1, 0] = -cp * sp * st
    dt[..., 1, 1] = -sp * sp * st
    dt[..., 1, 2] = sp * ct
    dt[..., 2, 0] = -cp * ct
    dt[..., 2, 1] = -sp * ct
    dt[..., 2, 2] = -st
    r = segment_rotation(theta, phi)
    sz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    dp = sz @ r - r @ sz  # R = Rz(phi) Ry Rz(-phi)  =>  dR/dphi = [ez]x R - R [ez]x
    return dt, dp


def segment_config_from_position(p_mm: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Inverse (5): (theta, phi) from a segment tip position in its base frame.

    theta = 2*atan2(rho, z) is the same as 2*arccos(|z|/|p|) for z > 0 but keeps full precision
    near theta = 0; phi = atan2(y, x) (the paper's arctan(y/x) loses the quadrant).
    """
    p = np.asarray(p_mm, dtype=float)
    if p.shape[-1:] != (3,):
        raise InvalidInputError(f"position must have shape (..., 3), got {p.shape}")
    rho = np.hypot(p[..., 0], p[..., 1])
    return 2.0 * np.arctan2(rho, p[..., 2]), np.arctan2(p[..., 1], p[..., 0])


def segment_position_jacobian(length_mm: float, theta: ArrayLike, phi: ArrayLike) -> np.ndarray:
    """d p_k^{k-1} / d(theta, phi), (..., 3, 2). Exact derivative of (3)."""
    theta, phi = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi, float))
    g, dg, ds = versine_over(theta), d_versine_over(theta), d_sin_over(theta)
    cp, sp = np.cos(phi), np.sin(phi)
    j = np.empty(theta.shape + (3, 2))
    j[..., 0, 0] = length_mm * dg * cp
    j[..., 1, 0] = length_mm * dg * sp
    j[..., 2, 0] = length_mm * ds
    j[..., 0, 1] = -length_mm * g * sp
    j[..., 1, 1] = length_mm * g * cp
    j[..., 2, 1] = 0.0
    return j


def segment_velocity(
    length_mm: float, theta: ArrayLike, phi: ArrayLike, theta_dot: ArrayLike, phi_dot: ArrayLike
) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular tip velocity of one segment in its base frame (mm/s, rad/s).

    Linear: exact time derivative of (3) (the paper's (17) is the derivative of the Taylor form
    and has a typo in v_y's theta^3 term). Angular: the full angular velocity of the frame (12),
    omega = phi_dot (e_z - T) + theta_dot (-sin phi, cos phi, 0). The paper's (18) is its part
    normal to the tangent T, i.e. T x dT/dt (eq. 15); it misses phi_dot (cos theta - 1) T, which
    the recursion (22)-(23) needs to stay consistent with (20).
    """
    j = segment_position_jacobian(length_mm, theta, phi)
    v = j[..., 0] * np.asarray(theta_dot)[..., None] + j[..., 1] * np.asarray(phi_dot)[..., None]
    theta, phi, theta_dot, phi_dot = np.broadcast_arrays(
        *(np.asarray(a, float) for a in (theta, phi, theta_dot, phi_dot))
    )
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    w = np.stack(
        [
            -theta_dot * sp - phi_dot * cp * st,
            theta_dot * cp - phi_dot * sp * st,
            phi_dot * (1.0 - ct),
        ],
        axis=-1,
    )
    return v, w


def tangent_angular_velocity_paper(
    theta: ArrayLike, phi: ArrayLike, theta_dot: ArrayLike, phi_dot: ArrayLike
) -> np.ndarray:
    """Eq. (18): T x dT/dt, the torsion-free part of the angular velocity (for comparison)."""
    theta, phi, theta_dot, phi_dot = np.broadcast_arrays(
        *(np.asarray(a, float) for a in (theta, phi, theta_dot, phi_dot))
    )
    ct, st, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    return np.stack(
        [
            -theta_dot * sp - phi_dot * cp * ct * st,
            theta_dot * cp - phi_dot * ct * sp * st,
            phi_dot * st * st,
        ],
        axis=-1,
    )


# ---- whole robot ---------------------------------------------------------------------------
def check_psi(geometry: RobotGeometry, psi: ArrayLike) -> np.ndarray:
    """Validate a configuration array (..., 2n): finite, theta >= 0."""
    psi = np.asarray(psi, dtype=float)
    n2 = 2 * geometry.n_segments
    if psi.shape[-1:] != (n2,):
        raise InvalidInputError(f"psi must have shape (..., {n2}) = (theta1, phi1, ...), got {psi.shape}")
    if not np.all(np.isfinite(psi)):
        raise InvalidInputError("psi contains NaN or infinity")
    if np.any(psi[..., 0::2] < 0):
        raise InvalidInputError("bending angles theta_k must be >= 0 (direction is carried by phi_k)")
    return psi


@dataclass(frozen=True)
class RobotPose:
    """Forward kinematics result. Positions in the RCM frame (mm)."""

    seg_tips_mm: np.ndarray  # (..., n, 3) tip of every segment
    seg_rotations: np.ndarray  # (..., n, 3, 3) R_k^0 (base frame = RCM orientation)
    base_z_mm: np.ndarray  # (...,) proximal base z = rcm_to_base + h

    @property
    def tip_mm(self) -> np.ndarray:
        """Distal tip (..., 3) mm, RCM frame."""
        return self.seg_tips_mm[..., -1, :]

    @property
    def tip_rotation(self) -> np.ndarray:
        """Distal tip frame R (..., 3, 3), RCM orientation; its z column is the tip tangent."""
        return self.seg_rotations[..., -1, :, :]

    @property
    def tip_angle_deg(self) -> np.ndarray:
        """Θ: angle between the tip tangent (third column of R) and +z, degrees."""
        t = self.tip_rotation[..., :, 2]
        out: np.ndarray = np.degrees(np.arctan2(np.hypot(t[..., 0], t[..., 1]), t[..., 2]))
        return out

    def transform(self, k: int = -1) -> np.ndarray:
        """H_k^RCM as (..., 4, 4) homogeneous matrices, eq. (21) shifted by the shaft."""
        r = self.seg_rotations[..., k, :, :]
        h = np.zeros(r.shape[:-2] + (4, 4))
        h[..., :3, :3] = r
        h[..., :3, 3] = self.seg_tips_mm[..., k, :]
        h[..., 3, 3] = 1.0
        return h


def _chain(
    geometry: RobotGeometry, psi: np.ndarray, model: str
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
    """Recursion (19)-(20) in the proximal base frame. Returns local pieces and globals."""
    n = geometry.n_segments
    p_loc, r_loc = [], []
    for k in range(n):
        th, ph = psi[..., 2 * k], psi[..., 2 * k + 1]
        p_loc.append(segment_position(geometry.segment_lengths_mm[k], th, ph, model))
        r_loc.append(segment_rotation(th, ph))
    p_glob, r_glob = [p_loc[0]], [r_loc[0]]
    for k in range(1, n):
        p_glob.append(p_glob[-1] + np.einsum("...ij,...j->...i", r_glob[-1], p_loc[k]))
        r_glob.append(r_glob[-1] @ r_loc[k])
    return p_loc, r_loc, p_glob, r_glob


def forward(geometry: RobotGeometry, psi: ArrayLike, h_mm: ArrayLike = 0.0, *, model: str = "exact") -> RobotPose:
    """Forward kinematics in the RCM frame: tip = (0, 0, rcm_to_base + h) + p_n^0 (eq. 26)."""
    _check_model(model)
    psi = check_psi(geometry, psi)
    h = np.asarray(h_mm, dtype=float)
    if not np.all(np.isfinite(h)):
        raise InvalidInputError("h_mm contains NaN or infinity")
    _, _, p_glob, r_glob = _chain(geometry, psi, model)
    base_z = geometry.rcm_to_base_mm + h
    tips = np.stack(p_glob, axis=-2)
    tips = tips + np.stack([np.zeros_like(base_z), np.zeros_like(base_z), base_z], axis=-1)[..., None, :]
    return RobotPose(
        seg_tips_mm=tips, seg_rotations=np.stack(r_glob, axis=-3), base_z_mm=np.broadcast_to(base_z, tips.shape[:-2])
    )


def tip_jacobians(geometry: RobotGeometry, psi: ArrayLike) -> np.ndarray:
    """d(segment tip k position)/d psi for every k: (..., n, 3, 2n), RCM frame (h not included;
    d tip/d h = e_z for every tip)."""
    psi = check_psi(geometry, psi)
    n = geometry.n_segments
    p_loc, r_loc, p_glob, r_glob = _chain(geometry, psi, "exact")
    jac = np.zeros(psi.shape[:-1] + (n, 3, 2 * n))
    for k in range(n):  # contributions of segment k's own (theta, phi)
        th, ph = psi[..., 2 * k], psi[..., 2 * k + 1]
        jp = segment_position_jacobian(geometry.segment_lengths_mm[k], th, ph)
        dr_t, dr_p = _rotation_partials(th, ph)
        r_before = r_glob[k - 1] if k > 0 else None
        for m in range(k, n):
            if m == k:
                d = jp
            else:
                # tip m = p_k^0 + R_k^0 (p_m^0 - p_k^0 in k's frame): only R_k^{k-1} depends on psi_k
                rel = np.einsum("...ji,...j->...i", r_glob[k], p_glob[m] - p_glob[k])
                d = (
                    np.stack(
                        [np.einsum("...ij,...j->...i", dr_t, rel), np.einsum("...ij,...j->...i", dr_p, rel)], axis=-1
                    )
                    + jp
                )
            if r_before is not None:
                d = r_before @ d
            jac[..., m, :, 2 * k : 2 * k + 2] = d
    return jac


def tip_velocity(
    geometry: RobotGeometry, psi: ArrayLike, psi_dot: ArrayLike, h_dot_mm_s: ArrayLike = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Linear and angular velocity of the last tip in the RCM frame via recursion (22)-(23)."""
    psi = check_psi(geometry, psi)
    psi_dot = np.asarray(psi_dot, dtype=float)
    n = geometry.n_segments
    p_loc, r_loc, p_glob, r_glob = _chain(geometry, psi, "exact")
    v = w = np.zeros(3)  # both set from segment 0 on the first pass
    for k in range(n):
        vk, wk = segment_velocity(
            geometry.segment_lengths_mm[k],
            psi[..., 2 * k],
            psi[..., 2 * k + 1],
            psi_dot[..., 2 * k],
            psi_dot[..., 2 * k + 1],
        )
        if k == 0:
            v, w = vk, wk
        else:
            rprev = r_glob[k - 1]
            # R_dot p = w x (R p) with w the previous frame's angular velocity in the base frame
            v = (
                v
                + np.cross(w, np.einsum("...ij,...j->...i", rprev, p_loc[k]))
                + np.einsum("...ij,...j->...i", rprev, vk)
            )
            w = w + np.einsum("...ij,...j->...i", rprev, wk)
    v = v + np.asarray(h_dot_mm_s)[..., None] * np.array([0.0, 0.0, 1.0])
    return v, w


# ---- actuation (cables) ----------------------------------------------------------------------
def _u(psi: np.ndarray) -> np.ndarray:
    th, ph = psi[..., 0::2], psi[..., 1::2]
    u = np.empty(psi.shape)
    u[..., 0::2] = th * np.cos(ph)
    u[..., 1::2] = th * np.sin(ph)
    return u


def cables_from_config(geometry: RobotGeometry, psi: ArrayLike) -> np.ndarray:
    """Cable displacements q (..., n_cables) mm, eq. (6) generalised to any routing:
    q_j = -sum_{k through which cable j runs} r_j theta_k cos(phi_k - a_j). Negative = pulled."""
    psi = check_psi(geometry, psi)
    out: np.ndarray = -np.einsum("jc,...c->...j", geometry.actuation_basis(), _u(psi))
    return out


def config_from_cables(geometry: RobotGeometry, q_mm: ArrayLike) -> np.ndarray:
    """Inverse of (6) for any routing: least squares on the linear map q = -B u, then
    theta_k = |u_k|, phi_k = atan2 (generalises (10)-(11)). Returns psi (..., 2n)."""
    q = np.asarray(q_mm, dtype=float)
    if q.shape[-1:] != (geometry.n_cables,):
        raise InvalidInputError(f"q_mm must have shape (..., {geometry.n_cables}), got {q.shape}")
    if not np.all(np.isfinite(q)):
        raise InvalidInputError("q_mm contains NaN or infinity")
    u = np.einsum("cj,...j->...c", -np.linalg.pinv(geometry.actuation_basis()), q)
    psi = np.empty(u.shape)
    psi[..., 0::2] = np.hypot(u[..., 0::2], u[..., 1::2])
    psi[..., 1::2] = np.arctan2(u[..., 1::2], u[..., 0::2])
    return psi


def config_from_cables_paper(q3_mm: ArrayLike, radius_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Eqs. (10)-(11) verbatim for one segment with cables at 0, -120, -240 deg."""
    q = np.asarray(q3_mm, dtype=float)
    q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
    theta = 2 * np.sqrt(np.maximum(q1**2 + q2**2 + q3**2 - q1 * q2 - q1 * q3 - q2 * q3, 0)) / (3 * radius_mm)
    phi = np.arctan2(3 * (q2 - q3), np.sqrt(3) * (q2 + q3 - 2 * q1))
    return theta, phi


def actuation_jacobian(geometry: RobotGeometry, psi: ArrayLike) -> np.ndarray:
    """J_q_psi = dq/dpsi (..., n_cables, 2n); for the paper routing it is A diag(J1, J2) of (30)
    (rows ordered proximal cables first, so A = [[I, 0], [I, I]])."""
    psi = check_psi(geometry, psi)
    b = geometry.actuation_basis()
    th, ph = psi[..., 0::2], psi[..., 1::2]
    n = geometry.n_segments
    jac = np.zeros(psi.shape[:-1] + (geometry.n_cables, 2 * n))
    for k in range(n):
        bc, bs = b[:, 2 * k], b[:, 2 * k + 1]
        c, s, t = np.cos(ph[..., k])[..., None], np.sin(ph[..., k])[..., None], th[..., k][..., None]
        jac[..., :, 2 * k] = -(bc * c + bs * s)
        jac[..., :, 2 * k + 1] = -t * (-bc * s + bs * c)
    return jac
