"""Verticalised-tip inverse kinematics (Section III-C), exact and vectorised.

Strategy (24)-(25): theta_1 = ... = theta (all segments equal), phi_{k+1} = phi_k + pi (wrapped;
the paper's phi_2 = phi_1 - sgn(phi_1) pi, with sgn(0) taken as +1, which the literal formula
gets wrong at phi_1 = 0). Then R_tip = I exactly and, for any segment lengths (two segments),
the tip sits at radius  rho(theta) = L (1 - cos theta)/theta  and height  z_p(theta) = L sin theta/theta
above the proximal base, with L = L1 + L2. rho is strictly increasing on [0, theta_max] for
theta_max < 2.33 rad, so a target's theta follows from one monotone 1-D equation solved by
Newton (concave from the left: it never overshoots), phi_1 = atan2(y, x), and the slide makes up
the height: h = z - rcm_to_base - z_p(theta)  (eq. 26).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .config import RobotGeometry
from .errors import InvalidInputError, UnreachableError
from .kinematics import sin_over, versine_over
from .types import BoolArray, FloatArray

NEWTON_STEPS = 1  # after the polynomial seed


def _require_vertical_geometry(geometry: RobotGeometry) -> None:
    if geometry.n_segments != 2:
        raise InvalidInputError(f"the verticalised-tip strategy needs 2 segments, geometry has {geometry.n_segments}")
    if geometry.theta_max_rad >= 2.3:
        raise InvalidInputError("theta_max_rad must be < 2.3 rad for a monotone verticalised workspace")


def wrap_angle(a: ArrayLike) -> np.ndarray:
    """Wrap to (-pi, pi]."""
    a = np.asarray(a, dtype=float)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def _opposite_plane(phi1: np.ndarray) -> np.ndarray:
    """phi1 + pi wrapped to (-pi, pi], for phi1 already in [-pi, pi] (eq. 24, sgn(0) taken as +1)."""
    out: np.ndarray = np.where(phi1 > 0, phi1 - np.pi, phi1 + np.pi)
    return out


def vertical_psi(theta: ArrayLike, phi1: ArrayLike) -> np.ndarray:
    """psi = (theta, phi1, theta, phi1 + pi) for the two-segment verticalised strategy."""
    theta, phi1 = np.broadcast_arrays(np.asarray(theta, float), np.asarray(phi1, float))
    phi1 = wrap_angle(phi1)
    return np.stack([theta, phi1, theta, _opposite_plane(phi1)], axis=-1)


@functools.lru_cache(maxsize=8)
def _seed_coefficients(theta_max_rad: float) -> np.ndarray:
    """Least-squares polynomial q(c^2) with theta ~= c * q(c^2) for c = (1 - cos theta)/theta on
    [0, theta_max] (max error ~1e-7 rad at degree 12): a trig-free seed for one Newton step."""
    th = np.linspace(1e-6, theta_max_rad, 4001)
    c = 2.0 * np.sin(0.5 * th) ** 2 / th
    return np.polynomial.polynomial.polyfit(c * c, th / c, 12)


def theta_from_radius(geometry: RobotGeometry, rho_mm: ArrayLike) -> np.ndarray:
    """Solve L (1 - cos theta)/theta = rho for theta in [0, theta_max] (rho already in range).

    A polynomial seed (error ~1e-7 rad) refined by Newton on the half-angle form
    2 sin^2(t/2)/t (no cancellation near 0); Newton is quadratic, so after NEWTON_STEPS the
    residual is at machine precision. Trig calls dominate the cost, hence the seed.
    """
    c = np.asarray(rho_mm, dtype=float) / geometry.total_length_mm
    coef = _seed_coefficients(geometry.theta_max_rad)
    u = c * c
    acc = np.full_like(u, coef[-1])
    for a in coef[-2::-1]:
        acc = acc * u + a
    theta = c * acc
    for _ in range(NEWTON_STEPS):
        t = np.maximum(theta, 1e-150)
        sh = np.sin(0.5 * t)
        ch = np.cos(0.5 * t)
        f = 2.0 * sh * sh / t
        theta = theta - (f - c) * t / (2.0 * sh * ch - f)
    out: np.ndarray = np.clip(theta, 0.0, geometry.theta_max_rad)
    return out


@dataclass(frozen=True)
class PlaneReach:
    """Reachable annulus of the verticalised tip on the plane z = z_mm (RCM frame)."""

    z_mm: float
    theta_min_rad: float
    theta_max_rad: float
    rho_min_mm: float
    rho_max_mm: float

    @property
    def empty(self) -> bool:
        """True when no verticalised configuration reaches this plane."""
        return not self.theta_max_rad >= self.theta_min_rad


def _theta_for_height(geometry: RobotGeometry, zp_mm: float) -> float:
    """theta in [0, theta_max] with L sin(theta)/theta = zp (sin(x)/x decreasing)."""
    total = geometry.total_length_mm
    target = zp_mm / total
    if target >= 1.0:
        return 0.0
    if target <= float(sin_over(geometry.theta_max_rad)):
        return geometry.theta_max_rad
    lo, hi = 0.0, geometry.theta_max_rad
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if float(sin_over(mid)) > target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def plane_reach_mm(geometry: RobotGeometry, z_mm: float) -> PlaneReach:
    """Reachable radii on a work plane: theta such that h = z - rcm - L sinc(theta) is in travel."""
    _require_vertical_geometry(geometry)
    z = float(z_mm)
    if not math.isfinite(z):
        raise InvalidInputError(f"z_mm must be finite, got {z_mm!r}")
    total = geometry.total_length_mm
    zp_max = z - geometry.rcm_to_base_mm - geometry.slide_min_mm  # need L sinc(theta) <= this
    zp_min = z - geometry.rcm_to_base_mm - geometry.slide_max_mm  # and >= this
    sinc_lo = float(sin_over(geometry.theta_max_rad)) * total
    if zp_max < sinc_lo or zp_min > total:
        return PlaneReach(z, math.nan, math.nan, math.nan, math.nan)
    t_lo = _theta_for_height(geometry, zp_max) if zp_max < total else 0.0
    t_hi = _theta_for_height(geometry, zp_min) if zp_min > sinc_lo else geometry.theta_max_rad
    return PlaneReach(z, t_lo, t_hi, float(versine_over(t_lo)) * total, float(versine_over(t_hi)) * total)


@dataclass(frozen=True)
class IKResult:
    """Verticalised IK of (..., 3) targets. ``tip_mm`` is the (possibly projected) tip reached."""

    psi_rad: np.ndarray  # (..., 4)
    h_mm: np.ndarray  # (...,)
    tip_mm: np.ndarray  # (..., 3) RCM frame, exactly reachable
    reachable: np.ndarray  # (...,) bool: target reached without projection
    projection_mm: np.ndarray  # (...,) distance from target to tip_mm (0 where reachable)

    def report(self) -> dict[str, Any]:
        """JSON-ready summary: point count, unreachable indices and the largest projection (mm)."""
        idx = np.flatnonzero(~np.asarray(self.reachable).ravel())
        return {
            "n_points": int(np.asarray(self.reachable).size),
            "n_unreachable": int(idx.size),
            "unreachable_indices": idx[:50].tolist(),
            "max_projection_mm": float(np.max(self.projection_mm)) if np.size(self.projection_mm) else 0.0,
        }


def _check_points(points_mm: ArrayLike) -> np.ndarray:
    p = np.asarray(points_mm, dtype=float)
    if p.shape[-1:] != (3,):
        raise InvalidInputError(f"target points must have shape (..., 3) (x, y, z mm), got {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = np.argwhere(~np.isfinite(p).all(axis=-1))
        raise InvalidInputError(f"target points contain NaN/inf at index {bad[:5].tolist()}")
    return p


def _project(geometry: RobotGeometry, rho: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Nearest reachable (rho, z) by theta: 2-level grid search over theta (vectorised).
    For each theta the reachable heights form a segment [z0 + hmin, z0 + hmax]."""
    total = geometry.total_length_mm
    lo = np.zeros_like(rho)
    hi = np.full_like(rho, geometry.theta_max_rad)
    for _ in range(3):
        grid = lo[..., None] + (hi - lo)[..., None] * np.linspace(0.0, 1.0, 257)
        r = total * versine_over(grid)
        zb = geometry.rcm_to_base_mm + total * sin_over(grid)
        zc = np.clip(z[..., None], zb + geometry.slide_min_mm, zb + geometry.slide_max_mm)
        d = (r - rho[..., None]) ** 2 + (zc - z[..., None]) ** 2
        i = np.argmin(d, axis=-1)
        step = (hi - lo) / 256
        best = np.take_along_axis(grid, i[..., None], -1)[..., 0]
        lo = np.clip(best - step, 0.0, geometry.theta_max_rad)
        hi = np.clip(best + step, 0.0, geometry.theta_max_rad)
    out: np.ndarray = 0.5 * (lo + hi)
    return out


def _unreachable(
    geometry: RobotGeometry, p: FloatArray, ok: BoolArray, rho: FloatArray, rho_max: float, h: FloatArray
) -> UnreachableError:
    """The error naming (up to five of) the targets outside the workspace, and why each is."""
    bad = [tuple(int(i) for i in idx) for idx in np.argwhere(~ok)]
    shown = []
    for idx in bad[:5]:
        x, y, z = (round(float(v), 3) for v in p[idx])
        if rho[idx] > rho_max:
            why = f"radius {float(rho[idx]):.2f} mm > {rho_max:.2f} mm"
        else:
            why = f"needs slide h {float(h[idx]):.2f} mm outside [{geometry.slide_min_mm}, {geometry.slide_max_mm}] mm"
        shown.append(f"#{idx[0] if len(idx) == 1 else list(idx)} ({x}, {y}, {z}) mm: {why}")
    more = f"; and {len(bad) - 5} more" if len(bad) > 5 else ""
    return UnreachableError(
        f"{len(bad)} target(s) outside the verticalised workspace (pass project=True to project them): "
        + "; ".join(shown)
        + more,
        indices=tuple(bad),
        points_mm=tuple((float(a), float(b), float(c)) for a, b, c in (p[i] for i in bad)),
    )


def ik_vertical(geometry: RobotGeometry, points_mm: ArrayLike, *, project: bool = False) -> IKResult:
    """Exact verticalised IK for tip targets ``points_mm`` (..., 3): x, y, z in mm, RCM frame.

    Returns the configuration ``psi_rad`` (..., 4) = (theta1, phi1, theta2, phi2) in rad (phi2
    in segment 1's tip frame) and the slide ``h_mm`` (...). By default a target outside the
    verticalised workspace (radius beyond theta_max, or a height the slide cannot reach) raises
    :class:`UnreachableError` naming the out-of-reach points: a surgical target is never moved
    silently. ``project=True`` instead projects each such target to the nearest reachable tip and
    flags it (``reachable`` False, ``projection_mm`` > 0, ``tip_mm`` the projected tip).
    """
    _require_vertical_geometry(geometry)
    p = _check_points(points_mm)
    total = geometry.total_length_mm
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    rho = np.sqrt(x * x + y * y)
    phi1 = np.arctan2(y, x)
    rho_max = total * float(versine_over(geometry.theta_max_rad))
    theta = theta_from_radius(geometry, np.minimum(rho, rho_max))
    t = np.maximum(theta, 1e-150)
    zp = total * np.sin(t) / t
    h = z - geometry.rcm_to_base_mm - zp
    tol = 1e-9
    ok = (rho <= rho_max + tol) & (h >= geometry.slide_min_mm - tol) & (h <= geometry.slide_max_mm + tol)
    all_ok = bool(np.all(ok))
    if not all_ok:
        if not project:
            raise _unreachable(geometry, p, ok, rho, rho_max, h)
        theta = np.where(ok, theta, _project(geometry, rho, z))
        zp = total * sin_over(theta)
        h = np.where(ok, h, z - geometry.rcm_to_base_mm - zp)
    h = np.clip(h, geometry.slide_min_mm, geometry.slide_max_mm)
    if all_ok:
        tip = p.copy()
        proj = np.zeros(rho.shape)
    else:
        r_reached = total * versine_over(theta)
        tip = np.stack([r_reached * np.cos(phi1), r_reached * np.sin(phi1), geometry.rcm_to_base_mm + h + zp], axis=-1)
        proj = np.where(ok, 0.0, np.linalg.norm(tip - p, axis=-1))
    psi = np.empty(theta.shape + (4,))
    psi[..., 0] = theta
    psi[..., 1] = phi1
    psi[..., 2] = theta
    psi[..., 3] = _opposite_plane(phi1)
    return IKResult(psi_rad=psi, h_mm=h, tip_mm=tip, reachable=ok, projection_mm=proj)


class PointIK:
    """Scalar fast path of :func:`ik_vertical` for one reachable target per call (plain math)."""

    def __init__(self, geometry: RobotGeometry):
        _require_vertical_geometry(geometry)
        self._g = geometry
        self._total = geometry.total_length_mm
        self._rho_max = self._total * float(versine_over(geometry.theta_max_rad))
        self._coef = [float(a) for a in _seed_coefficients(geometry.theta_max_rad)[::-1]]

    def _projected(self, x_mm: float, y_mm: float, z_mm: float) -> tuple[float, float, float, float, float]:
        r = ik_vertical(self._g, [x_mm, y_mm, z_mm], project=True)
        t1, p1, t2, p2 = (float(v) for v in r.psi_rad)
        return t1, p1, t2, p2, float(r.h_mm)

    def solve(self, x_mm: float, y_mm: float, z_mm: float) -> tuple[float, float, float, float, float]:
        """(theta1, phi1, theta2, phi2) rad and h mm for a tip target (x, y, z) mm in the RCM frame.

        An unreachable target is projected (``ik_vertical(..., project=True)``): callers that must
        refuse one check reachability first (:func:`plane_reach_mm`).
        """
        rho = math.hypot(x_mm, y_mm)
        if not (rho <= self._rho_max) or not math.isfinite(z_mm):
            return self._projected(x_mm, y_mm, z_mm)
        c = rho / self._total
        u = c * c
        acc = 0.0
        for a in self._coef:
            acc = acc * u + a
        t = c * acc
        if t > 1e-4:  # one Newton step on the half-angle form (seed error ~1e-7 rad)
            sh, ch = math.sin(0.5 * t), math.cos(0.5 * t)
            f = 2.0 * sh * sh / t
            t -= (f - c) * t / (2.0 * sh * ch - f)
        t = min(max(t, 0.0), self._g.theta_max_rad)
        zp = self._total * (math.sin(t) / t if t > 1e-8 else 1.0 - t * t / 6)
        h = z_mm - self._g.rcm_to_base_mm - zp
        if not (self._g.slide_min_mm - 1e-9 <= h <= self._g.slide_max_mm + 1e-9):
            return self._projected(x_mm, y_mm, z_mm)
        phi1 = math.atan2(y_mm, x_mm)
        phi2 = phi1 + math.pi if phi1 <= 0 else phi1 - math.pi
        if phi2 == -math.pi:
            phi2 = math.pi
        return (t, phi1, t, phi2, h)
