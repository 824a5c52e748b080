"""Pure helpers of the tip controller: u-coordinates, the command guard, the measured
configuration through (5) (with the two-arc chord correction) and the online plant map."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from ..config import RobotGeometry
from ..errors import InvalidInputError
from ..ik import wrap_angle
from ..kinematics import cables_from_config, config_from_cables, segment_config_from_position, segment_rotation
from ..types import Command


def psi_to_u(psi: np.ndarray) -> np.ndarray:
    """(..., 2n) per-segment (theta, phi) rad -> u = (theta cos phi, theta sin phi) rad (continuous where phi wraps)."""
    psi = np.asarray(psi, float)
    u = np.empty_like(psi)
    u[..., 0::2] = psi[..., 0::2] * np.cos(psi[..., 1::2])
    u[..., 1::2] = psi[..., 0::2] * np.sin(psi[..., 1::2])
    return u


def u_to_psi(u: np.ndarray) -> np.ndarray:
    """Inverse of ``psi_to_u``: (..., 2n) u rad -> (theta >= 0, phi in (-pi, pi]) rad."""
    u = np.asarray(u, float)
    psi = np.empty_like(u)
    psi[..., 0::2] = np.hypot(u[..., 0::2], u[..., 1::2])
    psi[..., 1::2] = np.arctan2(u[..., 1::2], u[..., 0::2])
    return psi


_BASES: dict[int, tuple[RobotGeometry, np.ndarray]] = {}


def _basis(geometry: RobotGeometry) -> np.ndarray:
    """geometry.actuation_basis(), computed once per geometry object (the tick's clamp needs it)."""
    hit = _BASES.get(id(geometry))
    if hit is None or hit[0] is not geometry:
        if len(_BASES) > 64:
            _BASES.clear()
        hit = (geometry, geometry.actuation_basis())
        _BASES[id(geometry)] = hit
    return hit[1]


def clamp_command(
    geometry: RobotGeometry, psi_rad: ArrayLike, h_mm: float, *, pump_on: bool = False, clamped: tuple[str, ...] = ()
) -> Command:
    """Pure last guard: theta in [0, theta_max], phi wrapped, |q| <= cable_travel_mm, h in slide travel.
    Raises InvalidInputError on NaN/inf (nothing non-finite is ever turned into a command)."""
    psi = np.array(psi_rad, dtype=float).reshape(-1)
    if psi.shape != (2 * geometry.n_segments,) or not np.isfinite(psi).all() or not math.isfinite(float(h_mm)):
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
    q = -np.einsum("jc,...c->...j", _basis(geometry), psi_to_u(psi))  # cables_from_config (6), B cached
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


def chord_theta(theta_rad: ArrayLike, skew: float) -> np.ndarray:
    """The bend (5) reads from the tip position of a segment bent ``theta_rad`` as two equal-length
    arcs of theta (1 + skew) / 2 and theta (1 - skew) / 2 (PCC: skew = 0, the identity)."""
    th = np.asarray(theta_rad, float)
    a1, a2 = th * (1 + skew) / 2, th * (1 - skew) / 2

    def arc(
        al: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:  # in-plane displacement of a unit-length arc of angle al: (x, z)
        small = np.abs(al) < 1e-6
        al_s = np.where(small, 1.0, al)
        return (np.where(small, al / 2, (1 - np.cos(al_s)) / al_s), np.where(small, 1.0, np.sin(al_s) / al_s))

    x1, z1 = arc(a1)
    x2, z2 = arc(a2)
    x = x1 + x2 * np.cos(a1) + z2 * np.sin(a1)
    z = z1 - x2 * np.sin(a1) + z2 * np.cos(a1)
    out: np.ndarray = 2 * np.arctan2(x, z)
    return out


class ChordInverse:
    """theta from (5)'s chord reading on a two-arc segment of known skew (a monotone table)."""

    def __init__(self, skew: float):
        self.grid = np.linspace(0.0, math.pi, 721)
        self.chord = chord_theta(self.grid, skew)

    def __call__(self, theta_chord: float) -> float:
        return float(np.interp(theta_chord, self.chord, self.grid))


def measured_config(
    geometry: RobotGeometry, seg_tips_mm: np.ndarray, h_mm: float, chord_inverse: Callable[[float], float] | None = None
) -> np.ndarray:
    """psi_c from measured segment tips via (5): segment 1 in the base frame, segment 2 in
    segment 1's (measured) tip frame. ``chord_inverse`` (a ChordInverse) corrects each bend for
    a known curvature skew (the tip frame keeps the true bend)."""
    fix = chord_inverse or (lambda th: th)
    base = np.array([0.0, 0.0, geometry.rcm_to_base_mm + h_mm])
    p1 = seg_tips_mm[0] - base
    th1_raw, ph1 = segment_config_from_position(p1)
    th1 = fix(float(th1_raw))
    r1 = segment_rotation(np.asarray(th1), ph1)
    th2, ph2 = segment_config_from_position(r1.T @ (seg_tips_mm[1] - seg_tips_mm[0]))
    return np.array([float(th1), float(ph1), fix(float(th2)), float(ph2)])


def _cond_le(m: np.ndarray, bound: float) -> bool:
    """cond_2(m) <= bound, deciding as np.linalg.cond(m) <= bound does: the Frobenius product
    ||m||_F ||m^-1||_F >= cond_2 settles the usual near-identity case without an SVD."""
    try:
        inv = np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return False
    if np.isfinite(inv).all() and float(np.sqrt((m * m).sum() * (inv * inv).sum())) <= bound:
        return True
    return bool(np.linalg.cond(m) <= bound)


class OnlineModel:
    """Recursive least squares of the plant's static configuration map u_true ~ M u_cmd + b.

    Radius mismatch, inter-segment coupling and gravity sag are (nearly) linear in u, so the
    feed-forward can invert them: u_ff = M^-1 (u_d - b). One shared 5x5 covariance, exponential
    forgetting, a strong prior at M = I and bounded estimates keep it tame.
    """

    def __init__(self, forgetting: float, prior: float, coupling: float = 0.0):
        self.lam = float(forgetting)
        self.theta = np.vstack([np.eye(4), np.zeros((1, 4))])  # (5, 4): u_true' = x' theta, x = (u, 1)
        self.theta[2:4, 0:2] = coupling * np.eye(2)  # prior M: u1_true = u1 + coupling u2 (identified)
        self.has_prior = coupling != 0.0
        self.p = np.eye(5) / prior
        self.n = 0.0
        self._cond_of: np.ndarray | None = None
        self._cond_ok = False

    def update(self, u_cmd: np.ndarray, u_meas: np.ndarray, weight: float = 1.0) -> None:
        """One sample of weight ``weight`` (ticks at the reference rate it stands for): at 100 Hz
        each sample weighs 0.2 and forgetting is lam**0.2, so the memory is the same in seconds
        at any tick rate (per-update forgetting made it 5x shorter at 100 Hz)."""
        w = float(weight)
        lam = self.lam**w
        x = np.append(u_cmd, 1.0)
        px = self.p @ x
        k = w * px / (lam + w * (x @ px))
        self.theta = self.theta + np.outer(k, u_meas - x @ self.theta)
        self.p = (self.p - np.outer(k, px)) / lam
        self.n += w

    def predict(self, u_cmd: np.ndarray) -> np.ndarray:
        """The (4,) u rad the body reaches for command ``u_cmd`` under the learnt map (``u_cmd`` if not finite)."""
        out = np.append(u_cmd, 1.0) @ self.theta
        return out if np.isfinite(out).all() else u_cmd

    def _invertible(self) -> bool:
        """M finite and well conditioned: one SVD per map update (``invert`` runs twice a tick on
        the same map; ``update`` makes a new theta array, so its identity keys the cache)."""
        if self._cond_of is not self.theta:
            m = self.theta[:4].T
            self._cond_ok = bool(np.isfinite(m).all()) and _cond_le(m, 10.0)
            self._cond_of = self.theta
        return self._cond_ok

    def invert(self, u_d: np.ndarray) -> np.ndarray:
        """The (4,) command u rad that the map says reaches ``u_d``; ``u_d`` itself until the map has
        20 samples (or a prior) and while it is ill-conditioned or the solve is not finite."""
        if (self.n < 20 and not self.has_prior) or not self._invertible():
            return u_d
        m, b = self.theta[:4].T, self.theta[4]
        u = np.linalg.solve(m, u_d - b)
        return u if np.isfinite(u).all() else u_d
