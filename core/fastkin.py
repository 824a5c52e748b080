"""Scalar forward kinematics of the two-segment robot from u-coordinates, for the control tick.

Same maths as :func:`vertip.core.kinematics.forward` (which stays the reference; the tests hold
the two together to ~1e-13 mm) with plain floats: one configuration costs ~2 us instead of
~120 us of numpy call overhead, and the controller evaluates several per tick (task Jacobian,
model markers). u_k = theta_k (cos phi_k, sin phi_k), so phi's sine and cosine are u_k / theta_k
(no atan2 round trip); theta = 0 is the straight segment whatever phi.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from .config import RobotGeometry
from .errors import InvalidInputError


class TwoSegmentFK:
    """``tips_and_tangent(u, h)`` -> (tip1 xyz, tip2 xyz, tip tangent xyz), RCM frame, mm;
    ``pose(u, h)`` -> (segment tips (2, 3), tip rotation (3, 3)) as arrays."""

    def __init__(self, geometry: RobotGeometry):
        if geometry.n_segments != 2:
            raise InvalidInputError("TwoSegmentFK is for the two-segment robot")
        self._l1, self._l2 = (float(x) for x in geometry.segment_lengths_mm)
        self._base_mm = float(geometry.rcm_to_base_mm)

    @staticmethod
    def _segment(a: float, b: float, length: float) -> tuple[float, ...]:
        th = math.hypot(a, b)
        if th > 0.0:
            sh = math.sin(0.5 * th)
            # (1 - cos)/theta in the half-angle form: no cancellation near theta = 0
            return a / th, b / th, math.cos(th), math.sin(th), length * 2.0 * sh * sh / th, length * math.sin(th) / th
        return 1.0, 0.0, 1.0, 0.0, 0.0, length

    @staticmethod
    def _rotation(cp: float, sp: float, ct: float, st: float) -> tuple[float, ...]:
        """Rz(phi) Ry(theta) Rz(-phi), eq. (12): r00, r01, r02, r11, r12, r20, r21, r22 (r10 = r01)."""
        vc = ct - 1.0
        return cp * cp * vc + 1.0, cp * sp * vc, cp * st, sp * sp * vc + 1.0, sp * st, -cp * st, -sp * st, ct

    def pose(self, u: ArrayLike, h_mm: float) -> tuple[np.ndarray, np.ndarray]:
        """Tip position (3,) mm in the RCM frame and tip rotation (3, 3) (RCM frame from tip frame) for
        curvature coordinates ``u`` = (a1, b1, a2, b2) rad and slide ``h_mm``."""
        tip1, tip2, _ = self.tips_and_tangent(u, h_mm)
        a1, b1, a2, b2 = (float(x) for x in np.asarray(u, float))
        r1 = self._rotation(*self._segment(a1, b1, self._l1)[:4])
        r2 = self._rotation(*self._segment(a2, b2, self._l2)[:4])
        m1 = np.array(((r1[0], r1[1], r1[2]), (r1[1], r1[3], r1[4]), (r1[5], r1[6], r1[7])))
        m2 = np.array(((r2[0], r2[1], r2[2]), (r2[1], r2[3], r2[4]), (r2[5], r2[6], r2[7])))
        return np.array((tip1, tip2)), m1 @ m2

    def tips_and_tangent(self, u: ArrayLike, h_mm: float) -> tuple[tuple[float, float, float], ...]:
        """Segment-1 tip, segment-2 tip (mm, RCM frame) and the unit tip tangent for ``u`` and ``h_mm``."""
        v = u if isinstance(u, list) else np.asarray(u, float).tolist()  # the tick passes lists of floats
        a1, b1, a2, b2 = (float(x) for x in v)
        if not all(map(math.isfinite, (a1, b1, a2, b2, h_mm))):
            raise InvalidInputError("u/h contains NaN or infinity")  # as forward() does
        cp, sp, ct, st, rad, ax = self._segment(a1, b1, self._l1)
        cq, sq, ct2, st2, rad2, ax2 = self._segment(a2, b2, self._l2)
        r00, r01, r02, r11, r12, r20, r21, r22 = self._rotation(cp, sp, ct, st)
        px, py, pz = rad2 * cq, rad2 * sq, ax2  # segment 2's tip in its base frame
        tx, ty, tz = cq * st2, sq * st2, ct2  # segment 2's tangent in its base frame
        zb = self._base_mm + float(h_mm)
        tip1 = (rad * cp, rad * sp, ax + zb)
        tip2 = (
            rad * cp + r00 * px + r01 * py + r02 * pz,
            rad * sp + r01 * px + r11 * py + r12 * pz,
            ax + r20 * px + r21 * py + r22 * pz + zb,
        )
        tangent = (r00 * tx + r01 * ty + r02 * tz, r01 * tx + r11 * ty + r12 * tz, r20 * tx + r21 * ty + r22 * tz)
        return tip1, tip2, tangent
