"""A straight rigid suction tool through the same RCM, on the same insertion slide (paper Fig. 13).

The comparison the paper argues qualitatively: a rigid tool held at the remote centre of motion
can only pivot about it and slide along its own axis, so its tip points along the shaft. To put
the tip on an off-axis point of the work plane it must tilt, and the tip is then that many
degrees off vertical; points outside its pivot cone (or insertion range) cannot be reached at all.

Model (RCM frame, mm, rad; +z along the un-tilted shaft toward the work surface):
    tip = r * u,   u = (sin a cos b, sin a sin b, cos a),   r = rcm_to_base_mm + h + length_mm
with tilt a in [0, max_tilt_rad], azimuth b free, and the same slide travel h in
[slide_min_mm, slide_max_mm] as the soft robot. ``length_mm`` defaults to the soft robot's
straight length, so both tools reach the same depth on the axis. The tip's angle from vertical
is the tilt a (the soft robot's Θ is the angle of its distal tangent from +z).

The pivot-cone half-angle is an assumption about the surgical site (a port in a constrained
field); it is a parameter, and `vertip bench rigid` reports the reach at several values.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .config import DEFAULT_GEOMETRY, RobotGeometry
from .errors import InvalidInputError
from .validation import check, require

DEFAULT_MAX_TILT_DEG = 15.0


@dataclass(frozen=True)
class RigidTool:
    """A straight tool pivoting about the RCM. Lengths in mm, angles in rad."""

    length_mm: float  # from the slide's base mount to the tip (same as the soft robot's straight length)
    rcm_to_base_mm: float
    slide_min_mm: float
    slide_max_mm: float
    max_tilt_rad: float = math.radians(DEFAULT_MAX_TILT_DEG)  # pivot-cone half-angle about +z

    def __post_init__(self) -> None:
        for name in ("rcm_to_base_mm", "slide_min_mm", "slide_max_mm"):
            check(f"rigid_tool.{name}", getattr(self, name))
        check("rigid_tool.length_mm", self.length_mm, gt=0)
        check("rigid_tool.max_tilt_rad", self.max_tilt_rad, ge=0.0, lt=math.pi / 2)
        require(
            self.slide_max_mm > self.slide_min_mm,
            "rigid_tool.slide_max_mm",
            self.slide_max_mm,
            f"> slide_min_mm ({self.slide_min_mm})",
        )

    @classmethod
    def like(
        cls, geometry: RobotGeometry = DEFAULT_GEOMETRY, *, max_tilt_deg: float = DEFAULT_MAX_TILT_DEG
    ) -> RigidTool:
        """The rigid tool that replaces ``geometry``'s soft segments on the same slide."""
        return cls(
            length_mm=geometry.total_length_mm,
            rcm_to_base_mm=geometry.rcm_to_base_mm,
            slide_min_mm=geometry.slide_min_mm,
            slide_max_mm=geometry.slide_max_mm,
            max_tilt_rad=math.radians(max_tilt_deg),
        )

    @property
    def reach_min_mm(self) -> float:
        """Distance RCM -> tip with the slide retracted."""
        return self.rcm_to_base_mm + self.slide_min_mm + self.length_mm

    @property
    def reach_max_mm(self) -> float:
        """Largest tip distance from the RCM (along +z when straight), mm."""
        return self.rcm_to_base_mm + self.slide_max_mm + self.length_mm


@dataclass(frozen=True)
class RigidIK:
    """Rigid-tool IK of (..., 3) targets. ``tip_mm`` is the reached (possibly projected) tip."""

    tilt_rad: np.ndarray  # (...,) angle of the shaft (and tip) from +z = tip angle from vertical
    azimuth_rad: np.ndarray  # (...,)
    h_mm: np.ndarray  # (...,) slide position
    tip_mm: np.ndarray  # (..., 3) RCM frame
    reachable: np.ndarray  # (...,) bool: target reached exactly
    projection_mm: np.ndarray  # (...,) distance target -> reached tip (0 where reachable)

    @property
    def tip_angle_deg(self) -> np.ndarray:
        """Tilt of the tool axis from +z (the tip angle), degrees."""
        out: np.ndarray = np.degrees(self.tilt_rad)
        return out

    def direction(self) -> np.ndarray:
        """Unit shaft direction (..., 3) in the RCM frame."""
        a, b = self.tilt_rad, self.azimuth_rad
        return np.stack([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)], axis=-1)


def rigid_ik(tool: RigidTool, points_mm: ArrayLike) -> RigidIK:
    """Pivot + insertion for targets (..., 3) in the RCM frame; unreachable ones are projected to
    the nearest reachable tip (tilt clamped to the cone, insertion to the slide) and flagged."""
    p = np.asarray(points_mm, dtype=float)
    if p.shape[-1:] != (3,):
        raise InvalidInputError(f"target points must have shape (..., 3) (x, y, z mm), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("target points contain NaN or infinity")
    r = np.linalg.norm(p, axis=-1)
    rho = np.hypot(p[..., 0], p[..., 1])
    tilt = np.arctan2(rho, p[..., 2])
    azim = np.arctan2(p[..., 1], p[..., 0])
    tol = 1e-9
    ok = (tilt <= tool.max_tilt_rad + tol) & (r >= tool.reach_min_mm - tol) & (r <= tool.reach_max_mm + tol)
    tilt_c = np.minimum(tilt, tool.max_tilt_rad)
    # nearest point on the ray at tilt_c (same azimuth) is at r cos(tilt - tilt_c), then the slide bounds
    r_c = np.clip(r * np.cos(tilt - tilt_c), tool.reach_min_mm, tool.reach_max_mm)
    u = np.stack([np.sin(tilt_c) * np.cos(azim), np.sin(tilt_c) * np.sin(azim), np.cos(tilt_c)], axis=-1)
    tip = np.where(ok[..., None], p, r_c[..., None] * u)
    h = np.where(ok, r, r_c) - tool.rcm_to_base_mm - tool.length_mm
    proj = np.where(ok, 0.0, np.linalg.norm(tip - p, axis=-1))
    return RigidIK(tilt_rad=tilt_c, azimuth_rad=azim, h_mm=h, tip_mm=tip, reachable=ok, projection_mm=proj)


def soft_tool_summary(geometry: RobotGeometry, points_mm: ArrayLike) -> dict[str, float]:
    """Reach and tip angle of the soft robot's verticalised IK on a path (forward kinematics of the
    IK solution, so Θ is what the model's tip does, not what the IK intends)."""
    from .ik import ik_vertical
    from .kinematics import forward

    p = np.asarray(points_mm, float)
    sol = ik_vertical(geometry, p, project=True)
    pose = forward(geometry, sol.psi_rad, sol.h_mm)
    return _summary(sol.reachable, pose.tip_angle_deg, np.linalg.norm(pose.tip_mm - p, axis=-1))


def rigid_tool_summary(tool: RigidTool, points_mm: ArrayLike) -> dict[str, float]:
    """Reach fraction, tip angle (deg) and projection distance (mm) statistics of ``tool`` on a path (RCM mm)."""
    sol = rigid_ik(tool, points_mm)
    return _summary(sol.reachable, sol.tip_angle_deg, sol.projection_mm)


def _summary(reachable: ArrayLike, theta_deg: ArrayLike, err_mm: ArrayLike) -> dict[str, float]:
    th = np.asarray(theta_deg, float)
    e = np.asarray(err_mm, float)
    return {
        "reachable_fraction": float(np.mean(np.asarray(reachable, float))),
        "theta_rms_deg": float(np.sqrt(np.mean(th**2))),
        "theta_max_deg": float(np.max(th)),
        "position_rmse_mm": float(np.sqrt(np.mean(e**2))),
        "n_points": int(th.size),
    }


def field_reach_fraction(
    reachable_fn: Callable[[np.ndarray], ArrayLike], radius_mm: float, z_mm: float, n: int = 201
) -> float:
    """Fraction of a work-plane disk (centred on the axis) that ``reachable_fn(points) -> bool``
    reaches, on an n x n grid."""
    g = np.linspace(-radius_mm, radius_mm, n)
    x, y = np.meshgrid(g, g)
    inside = x * x + y * y <= radius_mm * radius_mm
    pts = np.stack([x[inside], y[inside], np.full(int(inside.sum()), z_mm)], axis=-1)
    return float(np.mean(np.asarray(reachable_fn(pts), float)))
