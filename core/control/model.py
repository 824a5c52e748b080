"""Pure helpers of the tip controller: u-coordinates, the command guard, the measured
configuration through (5) (with the two-arc chord correction) and the online plant map."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from ..config import RobotGeometry
from ..errors import InvalidInputError
from ..fastkin import TwoSegmentFK
from ..ik import wrap_angle
from ..kinematics import cables_from_config, config_from_cables, segment_config_from_position, segment_rotation
from ..types import Command


def psi_to_u_floats(psi: list[float]) -> list[float]:
    """``psi_to_u`` of one configuration as plain floats (the tick's form); ValueError on an infinite phi."""
    out: list[float] = []
    for i in range(0, len(psi) - 1, 2):
        out += (psi[i] * math.cos(psi[i + 1]), psi[i] * math.sin(psi[i + 1]))
    return out


def psi_to_u(psi: np.ndarray) -> np.ndarray:
    """(..., 2n) per-segment (theta, phi) rad -> u = (theta cos phi, theta sin phi) rad (continuous where phi wraps)."""
    if type(psi) is np.ndarray and psi.ndim == 1:  # the tick's case: floats beat four strided ufuncs 3x
        try:
            return np.array(psi_to_u_floats(psi.tolist()))
        except ValueError:  # cos(inf): numpy's NaN below, as before
            pass
    psi = np.asarray(psi, float)
    u = np.empty_like(psi)
    u[..., 0::2] = psi[..., 0::2] * np.cos(psi[..., 1::2])
    u[..., 1::2] = psi[..., 0::2] * np.sin(psi[..., 1::2])
    return u


def u_to_psi(u: np.ndarray) -> np.ndarray:
    """Inverse of ``psi_to_u``: (..., 2n) u rad -> (theta >= 0, phi in (-pi, pi]) rad."""
    if type(u) is np.ndarray and u.ndim == 1:
        v = u.tolist()
        out: list[float] = []
        for i in range(0, len(v) - 1, 2):
            out += (math.hypot(v[i], v[i + 1]), math.atan2(v[i + 1], v[i]))
        return np.array(out)
    u = np.asarray(u, float)
    psi = np.empty_like(u)
    psi[..., 0::2] = np.hypot(u[..., 0::2], u[..., 1::2])
    psi[..., 1::2] = np.arctan2(u[..., 1::2], u[..., 0::2])
    return psi


_BASES: dict[int, tuple[RobotGeometry, np.ndarray, tuple[tuple[float, ...], ...]]] = {}


def _basis_entry(geometry: RobotGeometry) -> tuple[RobotGeometry, np.ndarray, tuple[tuple[float, ...], ...]]:
    """(geometry, actuation_basis(), its rows as floats), computed once per geometry object (the
    tick's clamp needs it)."""
    hit = _BASES.get(id(geometry))
    if hit is None or hit[0] is not geometry:
        if len(_BASES) > 64:
            _BASES.clear()
        b = geometry.actuation_basis()
        hit = (geometry, b, tuple(tuple(float(x) for x in row) for row in b))
        _BASES[id(geometry)] = hit
    return hit


def _basis(geometry: RobotGeometry) -> np.ndarray:
    """geometry.actuation_basis(), cached (see ``_basis_entry``)."""
    return _basis_entry(geometry)[1]


def _clamp_floats(
    geometry: RobotGeometry, psi_rad: ArrayLike, h_mm: float, pump_on: bool, clamped: tuple[str, ...]
) -> Command | None:
    """``clamp_command`` in plain floats for a (2n,) array inside the cable travel (the tick's
    case, ~4x cheaper than the array form); None for anything else (the array form decides)."""
    if type(psi_rad) is not np.ndarray or psi_rad.shape != (2 * geometry.n_segments,):
        return None
    v = psi_rad.tolist()
    h = float(h_mm)
    if not (all(math.isfinite(x) for x in v) and math.isfinite(h)):
        return None  # the array form raises
    hit = list(clamped)
    th_max = geometry.theta_max_rad
    u: list[float] = []
    for i in range(0, len(v), 2):
        th, ph = v[i], v[i + 1]
        if th < 0:  # a negative bend is the same bend in the opposite plane
            th, ph = -th, ph + math.pi
        if th > th_max:
            th = th_max
            if "theta_max" not in hit:
                hit.append("theta_max")
        w = math.fmod(ph + math.pi, 2 * math.pi)  # wrap_angle: (-pi, pi]
        w = (w + 2 * math.pi if w < 0 else w) - math.pi
        ph = math.pi if w == -math.pi else w
        v[i], v[i + 1] = th, ph
        u += (th * math.cos(ph), th * math.sin(ph))
    travel = geometry.cable_travel_mm
    q = [-sum(b * x for b, x in zip(row, u, strict=True)) for row in _basis_entry(geometry)[2]]
    if any(abs(x) > travel for x in q):
        return None
    if h < geometry.slide_min_mm or h > geometry.slide_max_mm:
        hit.append("slide_travel")
        h = min(max(h, geometry.slide_min_mm), geometry.slide_max_mm)
    return Command(
        psi_rad=np.array(v), cables_mm=np.array(q), slide_mm=h, pump_on=bool(pump_on), clamped=tuple(dict.fromkeys(hit))
    )


def clamp_command(
    geometry: RobotGeometry, psi_rad: ArrayLike, h_mm: float, *, pump_on: bool = False, clamped: tuple[str, ...] = ()
) -> Command:
    """Pure last guard: theta in [0, theta_max], phi wrapped, |q| <= cable_travel_mm, h in slide travel.
    Raises InvalidInputError on NaN/inf (nothing non-finite is ever turned into a command)."""
    fast = _clamp_floats(geometry, psi_rad, h_mm, pump_on, clamped)
    if fast is not None:
        return fast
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
    if type(seg_tips_mm) is np.ndarray and seg_tips_mm.shape == (2, 3):  # the tick's case, in floats
        (x1, y1, z1), (x2, y2, z2) = seg_tips_mm.tolist()
        base_z = geometry.rcm_to_base_mm + float(h_mm)
        th1_f = float(fix(2.0 * math.atan2(math.hypot(x1, y1), z1 - base_z)))
        ph1_f = math.atan2(y1, x1)
        r00, r01, r02, r11, r12, r20, r21, r22 = TwoSegmentFK._rotation(
            math.cos(ph1_f), math.sin(ph1_f), math.cos(th1_f), math.sin(th1_f)
        )
        dx, dy, dz = x2 - x1, y2 - y1, z2 - z1  # in segment 1's tip frame: R1^T d (R1 symmetric off z: r10 = r01)
        px = r00 * dx + r01 * dy + r20 * dz
        py = r01 * dx + r11 * dy + r21 * dz
        pz = r02 * dx + r12 * dy + r22 * dz
        return np.array([th1_f, ph1_f, float(fix(2.0 * math.atan2(math.hypot(px, py), pz))), math.atan2(py, px)])
    base = np.array([0.0, 0.0, geometry.rcm_to_base_mm + h_mm])
    p1 = seg_tips_mm[0] - base
    th1_raw, ph1 = segment_config_from_position(p1)
    th1 = fix(float(th1_raw))
    r1 = segment_rotation(np.asarray(th1), ph1)
    th2, ph2 = segment_config_from_position(r1.T @ (seg_tips_mm[1] - seg_tips_mm[0]))
    return np.array([float(th1), float(ph1), fix(float(th2)), float(ph2)])


def _inverse_if_cond_le(m: np.ndarray, bound: float) -> np.ndarray | None:
    """m^-1 when cond_2(m) <= bound (deciding as np.linalg.cond(m) <= bound does), else None: the
    Frobenius product ||m||_F ||m^-1||_F >= cond_2 settles the usual near-identity case without an SVD."""
    try:
        inv = np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return None
    if not np.isfinite(inv).all():
        return None
    if float(np.sqrt((m * m).sum() * (inv * inv).sum())) <= bound or np.linalg.cond(m) <= bound:
        return inv
    return None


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
        self._inv_of: np.ndarray | None = None  # the theta whose M^-1 is cached
        self._m_inv: np.ndarray | None = None  # None: not invertible (or not well conditioned)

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

    def _inverse(self) -> np.ndarray | None:
        """M^-1 when M is finite and well conditioned, else None: once per map update (``invert``
        runs twice a tick on the same map; ``update`` makes a new theta array, so its identity
        keys the cache; one inverse instead of two solves a tick)."""
        if self._inv_of is not self.theta:
            m = self.theta[:4].T
            self._m_inv = _inverse_if_cond_le(m, 10.0) if np.isfinite(m).all() else None
            self._inv_of = self.theta
        return self._m_inv

    def invert(self, u_d: np.ndarray) -> np.ndarray:
        """The (4,) command u rad that the map says reaches ``u_d``; ``u_d`` itself until the map has
        20 samples (or a prior) and while it is ill-conditioned or the result is not finite."""
        if self.n < 20 and not self.has_prior:
            return u_d
        m_inv = self._inverse()
        if m_inv is None:
            return u_d
        u = m_inv @ (u_d - self.theta[4])
        return u if np.isfinite(u).all() else u_d
