"""The paper's trajectory library (Fig. 8, 9, S-spiral) and custom paths, resampled at constant
speed along arc length.

Shapes are defined in the work plane, centred on the RCM axis (x = y = 0), at
z = geometry.work_plane_z_mm (RCM frame, +z toward the surface), in mm. Parametric forms and
sizes follow the first author's later public code for this robot where it gives them; the
heart and the "polytechnic" pen path are designed here at a similar size. Every shape fits the
default verticalised reachable disk (radius 63.7 mm on z = 170 mm) unscaled.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .config import RobotGeometry
from .errors import InvalidInputError

TRAJECTORY_NAMES: tuple[str, ...] = ("oval", "square", "eight", "heart", "polytechnic", "star", "spiral")
PAPER_DURATIONS_S: dict[str, float] = {
    "oval": 20.0,
    "square": 16.0,
    "eight": 20.0,
    "heart": 20.0,
    "polytechnic": 60.0,
    "star": 22.45,
    "spiral": 30.0,
}
_DENSE = 20001


@dataclass(frozen=True)
class Trajectory:
    """Time-stamped waypoints in the RCM frame: ``points_mm[i]`` is due at ``t_s[i]``."""

    name: str
    t_s: np.ndarray  # (m,)
    points_mm: np.ndarray  # (m, 3)
    rate_hz: float

    @property
    def duration_s(self) -> float:
        """Time of the last waypoint, s."""
        return float(self.t_s[-1])

    @property
    def length_mm(self) -> float:
        """Path length along the waypoints, mm."""
        return float(np.sum(np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1)))

    @property
    def velocity_mm_s(self) -> np.ndarray:
        """Finite-difference reference velocity (m, 3), zero at the last point."""
        v = np.zeros_like(self.points_mm)
        v[:-1] = np.diff(self.points_mm, axis=0) * self.rate_hz
        return v


# ---- shapes (x, y in mm around the axis; z offset in mm, + toward the surface) -----------
_XYZ = tuple[np.ndarray, np.ndarray, np.ndarray]


def _oval(t: np.ndarray) -> _XYZ:
    return 35 * np.cos(t), 40 * np.sin(t), 0 * t


def _square(t: np.ndarray) -> _XYZ:  # a diamond |x| + |y| = 20
    return 20 * np.sign(np.cos(t)) * np.cos(t) ** 2, 20 * np.sign(np.sin(t)) * np.sin(t) ** 2, 0 * t


def _eight(t: np.ndarray) -> _XYZ:
    s = np.sign(np.cos(t))
    return 41 * s * np.sin(t) * np.cos(t) ** 2, 41 * s * np.cos(t) ** 2, 0 * t


def _heart(t: np.ndarray) -> _XYZ:
    x = 16 * np.sin(t) ** 3
    y = 13 * np.cos(t) - 5 * np.cos(2 * t) - 2 * np.cos(3 * t) - np.cos(4 * t)
    return 2.2 * x, 2.2 * (y + 2.5), 0 * t


def _star(t: np.ndarray) -> _XYZ:  # seven-point star as a hypotrochoid, t in [0, 10 pi]
    return 6 * (2 * np.cos(t) + 6 * np.cos(2 * t / 5)), 6 * (2 * np.sin(t) - 6 * np.sin(2 * t / 5)), 0 * t


def _spiral(t: np.ndarray) -> _XYZ:  # helical oval rising 1 mm/rad (toward the RCM, -z) over three turns
    return 30 * np.cos(t - 2), 35 * np.sin(t), -1.0 * t


_PARAM: dict[str, tuple[Callable[[np.ndarray], _XYZ], float, float]] = {
    "oval": (_oval, 0.0, 2 * math.pi),
    "square": (_square, 0.0, 2 * math.pi),
    "eight": (_eight, 0.0, 2 * math.pi),
    "heart": (_heart, 0.0, 2 * math.pi),
    "star": (_star, 0.0, 10 * math.pi),
    "spiral": (_spiral, 0.0, 6 * math.pi),
}

# Single-stroke letters in x-height units (baseline y = 0, x-height 1, ascender 1.6,
# descender -0.6); the pen never lifts: consecutive letters are joined by straight strokes.
_LETTERS = {
    "p": [(0, -0.6), (0, 1), (0.4, 1), (0.6, 0.75), (0.6, 0.25), (0.4, 0), (0, 0)],
    "o": [(0.3, 0), (0.55, 0.15), (0.6, 0.5), (0.55, 0.85), (0.3, 1), (0.05, 0.85), (0, 0.5), (0.05, 0.15), (0.3, 0)],
    "l": [(0.15, 0), (0.15, 1.6), (0.15, 0)],
    "y": [(0, 1), (0.3, 0.1), (0.6, 1), (0.15, -0.6)],
    "t": [(0.3, 0), (0.3, 1.4), (0.3, 1), (0, 1), (0.6, 1)],
    "e": [(0, 0.5), (0.6, 0.5), (0.55, 0.85), (0.3, 1), (0.05, 0.85), (0, 0.5), (0.05, 0.15), (0.3, 0), (0.6, 0.1)],
    "c": [(0.6, 0.85), (0.3, 1), (0.05, 0.85), (0, 0.5), (0.05, 0.15), (0.3, 0), (0.6, 0.15)],
    "h": [(0, 1.6), (0, 0), (0, 0.7), (0.3, 1), (0.6, 0.8), (0.6, 0)],
    "n": [(0, 1), (0, 0), (0, 0.7), (0.3, 1), (0.6, 0.8), (0.6, 0)],
    "i": [(0.3, 0), (0.3, 1), (0.3, 1.3)],
}


def pen_path(word: str, *, letter_mm: float = 10.0, advance: float = 0.85) -> np.ndarray:
    """One continuous polyline (k, 2) mm writing ``word`` centred on the origin."""
    pts: list[tuple[float, float]] = []
    for i, ch in enumerate(word.lower()):
        if ch not in _LETTERS:
            raise InvalidInputError(f"no stroke for {ch!r}; available letters: {''.join(sorted(_LETTERS))}")
        pts.extend((x + i * advance, y) for x, y in _LETTERS[ch])
    p = np.array(pts, dtype=float) * letter_mm
    p -= (p.max(axis=0) + p.min(axis=0)) / 2
    out: np.ndarray = p
    return out


def _dense_shape(name: str) -> np.ndarray:
    if name == "polytechnic":
        xy = pen_path("polytechnic")
        return np.column_stack([xy, np.zeros(len(xy))])
    f, t0, t1 = _PARAM[name]
    t = np.linspace(t0, t1, _DENSE)
    return np.column_stack(f(t))


def resample_constant_speed(points_mm: np.ndarray, *, duration_s: float, rate_hz: float) -> np.ndarray:
    """Waypoints at equal arc-length steps so the path is travelled at constant speed in
    ``duration_s``; returns (round(duration*rate) + 1, 3)."""
    p = np.asarray(points_mm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2:
        raise InvalidInputError(f"a path needs >= 2 points of shape (k, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise InvalidInputError("path points contain NaN or infinity")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise InvalidInputError(f"duration_s must be > 0, got {duration_s}")
    if not (math.isfinite(rate_hz) and 0 < rate_hz <= 1000):
        raise InvalidInputError(f"rate_hz must be in (0, 1000], got {rate_hz}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        raise InvalidInputError("path has zero length")
    m = int(round(duration_s * rate_hz)) + 1
    if m < 2:
        raise InvalidInputError(f"duration {duration_s} s at {rate_hz} Hz gives fewer than 2 waypoints")
    keep = np.concatenate([[True], seg > 0])  # drop repeated points so interp is well defined
    target = np.linspace(0.0, s[-1], m)
    return np.column_stack([np.interp(target, s[keep], p[keep, i]) for i in range(3)])


def make_trajectory(
    name: str, geometry: RobotGeometry, *, duration_s: float | None = None, rate_hz: float = 20.0
) -> Trajectory:
    """A named trajectory of the paper on the geometry's work plane."""
    if name not in TRAJECTORY_NAMES:
        raise InvalidInputError(f"unknown trajectory {name!r}; choose one of {list(TRAJECTORY_NAMES)}")
    duration_s = PAPER_DURATIONS_S[name] if duration_s is None else float(duration_s)
    dense = _dense_shape(name)
    dense[:, 2] += geometry.work_plane_z_mm
    pts = resample_constant_speed(dense, duration_s=duration_s, rate_hz=rate_hz)
    return Trajectory(name=name, t_s=np.arange(len(pts)) / rate_hz, points_mm=pts, rate_hz=rate_hz)


def trajectory_from_points(
    points_mm: ArrayLike, *, duration_s: float, rate_hz: float = 20.0, name: str = "custom"
) -> Trajectory:
    """A custom path (k, 3) in the RCM frame (mm) or (k, 2) on the work plane, resampled."""
    p = np.asarray(points_mm, dtype=float)
    if p.ndim == 2 and p.shape[1] == 2:
        raise InvalidInputError("2-D points need a z: use trajectory_from_points(np.column_stack([xy, z]))")
    pts = resample_constant_speed(p, duration_s=duration_s, rate_hz=rate_hz)
    return Trajectory(name=name, t_s=np.arange(len(pts)) / rate_hz, points_mm=pts, rate_hz=rate_hz)


def trajectory_from_csv(
    text: str, *, duration_s: float, rate_hz: float = 20.0, z_mm: float | None = None, name: str = "csv"
) -> Trajectory:
    """CSV text with columns x,y[,z] in mm (a header line is allowed). Without z, ``z_mm`` is used."""
    rows = []
    for n, line in enumerate(text.strip().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        cells = [c.strip() for c in line.replace(";", ",").split(",")]
        try:
            rows.append([float(c) for c in cells])
        except ValueError:
            if not rows and n == 1:
                continue  # header
            raise InvalidInputError(f"CSV line {n}: expected numbers x,y[,z], got {line!r}") from None
    if not rows:
        raise InvalidInputError("CSV holds no points")
    widths = {len(r) for r in rows}
    if len(widths) != 1 or widths.pop() not in (2, 3):
        raise InvalidInputError("every CSV row needs the same 2 (x,y) or 3 (x,y,z) columns")
    p = np.array(rows)
    if p.shape[1] == 2:
        if z_mm is None:
            raise InvalidInputError("CSV has only x,y: give z_mm (the work plane)")
        p = np.column_stack([p, np.full(len(p), float(z_mm))])
    return trajectory_from_points(p, duration_s=duration_s, rate_hz=rate_hz, name=name)
