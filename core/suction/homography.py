"""Image <-> work-surface homography.

Plane coordinates are RCM-frame (x, y) in mm on the work plane z = const (+z toward the
surface). ``H`` maps homogeneous image pixels (u, v, 1) to plane (x, y, 1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import numpy as np

from vertip.core.errors import InvalidInputError
from vertip.core.types import Intrinsics


class CalibrationRequiredError(InvalidInputError):
    """Robot coordinates were asked for but no image-to-surface calibration was given."""


@dataclass(frozen=True)
class PlaneHomography:
    """Image (u, v) px -> work-plane (x, y) mm in the RCM frame, with its fit quality."""

    H: np.ndarray  # (3, 3) image -> plane
    rms_px: float = 0.0  # reprojection RMS in the image (plane points mapped through H^-1)
    rms_mm: float = 0.0  # transfer RMS on the plane (image points mapped through H)
    max_px: float = 0.0
    n_points: int = 0

    def __post_init__(self) -> None:
        h = np.asarray(self.H, float)
        if h.shape != (3, 3) or not np.all(np.isfinite(h)):
            raise InvalidInputError(f"homography must be a finite 3x3 matrix, got shape {h.shape}")
        if abs(np.linalg.det(h)) < 1e-12 * max(1.0, np.abs(h).max() ** 3):
            raise InvalidInputError("homography is singular")
        object.__setattr__(self, "H", h / h[2, 2] if abs(h[2, 2]) > 1e-12 else h)

    @property
    def H_inv(self) -> np.ndarray:
        """(3, 3) inverse map: work-plane (x, y, 1) RCM mm -> image (u, v, 1) px."""
        return np.linalg.inv(self.H)

    def to_plane(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) pixels -> (N, 2) plane mm."""
        return apply_h(self.H, uv)

    def to_image(self, xy_mm: np.ndarray) -> np.ndarray:
        """(N, 2) plane mm -> (N, 2) pixels."""
        return apply_h(self.H_inv, xy_mm)

    def scaled_image(self, sxy: float | tuple[float, float]) -> PlaneHomography:
        """Same mapping for the image resized by ``sxy`` (pixel centres at integers in both)."""
        # np.isscalar also takes numpy scalars; its TypeGuard would widen sx, sy to every scalar type
        sx, sy = cast(tuple[float, float], (sxy, sxy) if np.isscalar(sxy) else sxy)
        a = np.array([[1 / sx, 0, 0.5 / sx - 0.5], [0, 1 / sy, 0.5 / sy - 0.5], [0, 0, 1.0]])
        return PlaneHomography(
            self.H @ a,
            self.rms_px * float(np.sqrt(sx * sy)),
            self.rms_mm,
            self.max_px * float(np.sqrt(sx * sy)),
            self.n_points,
        )

    def mm_per_px(self, uv: np.ndarray) -> np.ndarray:
        """Local linear scale (sqrt of the Jacobian determinant) at pixels ``uv``, mm/px."""
        uv = np.atleast_2d(np.asarray(uv, float))
        e = 0.5
        dx = self.to_plane(uv + [e, 0]) - self.to_plane(uv - [e, 0])
        dy = self.to_plane(uv + [0, e]) - self.to_plane(uv - [0, e])
        return np.asarray(np.sqrt(np.abs(dx[:, 0] * dy[:, 1] - dx[:, 1] * dy[:, 0])) / (2 * e))


def apply_h(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply homography ``h`` to (N, 2) points, returning (N, 2) (units of its target side).

    Raises InvalidInputError on a non-(N, 2) input or a point mapped to infinity."""
    p = np.asarray(pts, float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise InvalidInputError(f"points must be (N, 2), got shape {p.shape}")
    q = p @ h[:, :2].T + h[:, 2]
    w = q[:, 2:3]
    if np.any(np.abs(w) < 1e-12):
        raise InvalidInputError("point maps to infinity (on the horizon line of the homography)")
    return np.asarray(q[:, :2] / w)


def _normaliser(p: np.ndarray) -> np.ndarray:
    """Hartley: move the centroid to 0 and scale mean distance to sqrt(2)."""
    c = p.mean(axis=0)
    d = np.sqrt(((p - c) ** 2).sum(axis=1)).mean()
    s = np.sqrt(2) / d if d > 0 else 1.0
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def fit_homography(image_px: np.ndarray, plane_mm: np.ndarray) -> PlaneHomography:
    """Normalised DLT from >= 4 correspondences (no three of them collinear in general)."""
    a = np.asarray(image_px, float)
    b = np.asarray(plane_mm, float)
    if a.ndim != 2 or a.shape[1] != 2 or a.shape != b.shape:
        raise InvalidInputError(f"need matching (N, 2) point arrays, got {a.shape} and {b.shape}")
    if len(a) < 4:
        raise InvalidInputError(f"a homography needs >= 4 correspondences, got {len(a)}")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise InvalidInputError("correspondences must be finite")
    for name, p in (("image", a), ("plane", b)):
        sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
        if sv[-1] < 1e-6 * max(sv[0], 1e-12):
            raise InvalidInputError(f"{name} points are collinear; the homography is undetermined")
    ta, tb = _normaliser(a), _normaliser(b)
    an = apply_h(ta, a)
    bn = apply_h(tb, b)
    n = len(a)
    m = np.zeros((2 * n, 9))
    m[0::2, 0:2], m[0::2, 2] = an, 1
    m[0::2, 6:8], m[0::2, 8] = -bn[:, :1] * an, -bn[:, 0]
    m[1::2, 3:5], m[1::2, 5] = an, 1
    m[1::2, 6:8], m[1::2, 8] = -bn[:, 1:] * an, -bn[:, 1]
    _, sv, vt = np.linalg.svd(m)
    if n == 4 and sv[-2] < 1e-9:
        raise InvalidInputError("correspondences are degenerate (three points collinear?)")
    hn = vt[-1].reshape(3, 3)
    h = np.linalg.inv(tb) @ hn @ ta
    hom = PlaneHomography(h)
    err_mm = np.linalg.norm(hom.to_plane(a) - b, axis=1)
    err_px = np.linalg.norm(hom.to_image(b) - a, axis=1)
    return PlaneHomography(
        hom.H, float(np.sqrt(np.mean(err_px**2))), float(np.sqrt(np.mean(err_mm**2))), float(err_px.max()), n
    )


def homography_from_pose(
    intrinsics: Intrinsics, R_cam_from_rcm: np.ndarray, t_cam_from_rcm_mm: np.ndarray, plane_z_mm: float
) -> PlaneHomography:
    """From a pinhole camera whose pose maps RCM points into camera coordinates:
    X_cam = R X_rcm + t. Plane points (x, y, z0) project with K [r1 r2 z0 r3 + t]."""
    r = np.asarray(R_cam_from_rcm, float)
    t = np.asarray(t_cam_from_rcm_mm, float).reshape(3)
    if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise InvalidInputError("R_cam_from_rcm must be a proper 3x3 rotation")
    plane_to_img = intrinsics.matrix() @ np.column_stack([r[:, 0], r[:, 1], plane_z_mm * r[:, 2] + t])
    return PlaneHomography(np.linalg.inv(plane_to_img))


def top_view_pose(
    height_mm: float, plane_z_mm: float, centre_mm: tuple[float, float] = (0.0, 0.0), yaw_rad: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """(R_cam_from_rcm, t) of a camera looking along +z (down at the surface) from
    ``height_mm`` above the plane, centred on ``centre_mm``; image x follows RCM x at yaw 0."""
    if height_mm <= 0:
        raise InvalidInputError(f"camera height must be > 0, got {height_mm}")
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    r = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # camera z = RCM +z
    centre = np.array([centre_mm[0], centre_mm[1], plane_z_mm - height_mm])
    return r, -r @ centre
