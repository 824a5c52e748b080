"""Typed, frozen robot geometry and limits: the single source of truth.

Frames and units (see README): millimetres, radians, seconds. RCM frame: origin at the
remote centre of motion on the rigid shaft, +z along the shaft toward the work surface.
The proximal base sits at z = ``rcm_to_base_mm + h`` where h is the insertion slide.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, fields
from typing import Any

import numpy as np

from .errors import ConfigError
from .markers import MarkerLayout, layout_from_dict, layout_to_dict
from .validation import check, check_each, reject_unknown_keys, require

XI_RAD = 2.0 * math.pi / 3.0


def _from_mapping(cls: type[Cable] | type[RobotGeometry], data: Mapping[str, Any], where: str) -> set[str]:
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table/object, got {type(data).__name__}")
    known = {f.name for f in fields(cls)}
    reject_unknown_keys(where, data, known)
    return known


@dataclass(frozen=True)
class Cable:
    """One cable: where it sits around the backbone and where it ends.

    ``angle_rad`` is the cable's angular position around the backbone measured in each
    segment's local frame (constant along the body because the PCC frames do not twist).
    Eq. (6) numbers the paper's cables clockwise: cable i at -(i-1)*2pi/3, which gives
    q = -r*theta*cos(phi + (i-1)*xi) = -r*theta*cos(phi - angle).
    ``segment`` is the 0-based index of the segment whose distal disk the cable is tied
    to; the cable runs through every segment 0..segment.
    """

    angle_rad: float
    segment: int
    radius_mm: float = 3.15

    def __post_init__(self) -> None:
        check("cable.angle_rad", self.angle_rad)
        check("cable.radius_mm", self.radius_mm, gt=0)
        check("cable.segment", self.segment, ge=0, integer=True)


def paper_routing(radius_mm: float = 3.15, distal_offset_rad: float = 0.0) -> tuple[Cable, ...]:
    """Three cables per segment at -(i-1)*120 deg (eq. 6).

    With ``distal_offset_rad = 0`` the distal cables share the proximal cables' angles and
    the actuation Jacobian reduces to the paper's coupling matrix A of (30). The physical
    six-channel proximal segment passes the distal cables at a 60 deg offset: pass
    ``math.pi / 3``.
    """
    cables = []
    for seg, offset in ((0, 0.0), (1, distal_offset_rad)):
        for i in range(3):
            cables.append(Cable(angle_rad=-i * XI_RAD + offset, segment=seg, radius_mm=radius_mm))
    return tuple(cables)


@dataclass(frozen=True)
class RobotGeometry:
    """Geometry and limits of the two-segment robot on its insertion slide.

    Defaults are the paper's prototype (Section II, III-C, IV-A); the cable radius, modulus
    and body radii come from the first author's public code for the same robot.
    """

    segment_lengths_mm: tuple[float, ...] = (50.0, 50.0)
    outer_diameter_mm: float = 9.0
    suction_channel_mm: float = 3.6
    theta_max_rad: float = math.pi / 2
    rcm_to_base_mm: float = 50.0
    slide_min_mm: float = 0.0
    slide_max_mm: float = 80.0
    cables: tuple[Cable, ...] = field(default_factory=paper_routing)
    youngs_modulus_mpa: float = 0.8
    body_outer_radius_mm: float = 4.5
    body_inner_radius_mm: float = 1.8
    # Work plane used by the trajectory library (RCM z of the surface, +z toward it).
    work_plane_z_mm: float = 170.0
    # Cable displacement bound: |q| <= this (mm). Default covers theta_max on both segments.
    cable_travel_mm: float = 12.0
    # Markers on the body (positions, colours, radii): tracker, estimator, controller, renderer.
    markers: MarkerLayout = field(default_factory=MarkerLayout)

    def __post_init__(self) -> None:
        require(len(self.segment_lengths_mm) >= 1, "segment_lengths_mm", self.segment_lengths_mm, "at least one length")
        object.__setattr__(self, "segment_lengths_mm", check_each("segment_lengths_mm", self.segment_lengths_mm, gt=0))
        for name in (
            "outer_diameter_mm",
            "suction_channel_mm",
            "youngs_modulus_mpa",
            "body_outer_radius_mm",
            "body_inner_radius_mm",
            "cable_travel_mm",
        ):
            check(name, getattr(self, name), gt=0)
        # PCC inverse (5) is ambiguous at pi
        check("theta_max_rad", self.theta_max_rad, gt=0, le=math.pi * 0.99)
        for name in ("rcm_to_base_mm", "slide_min_mm", "slide_max_mm", "work_plane_z_mm"):
            check(name, getattr(self, name))
        require(
            self.slide_max_mm > self.slide_min_mm,
            "slide_max_mm",
            self.slide_max_mm,
            f"> slide_min_mm ({self.slide_min_mm})",
        )
        n = self.n_segments
        cables = tuple(self.cables)
        object.__setattr__(self, "cables", cables)
        for i, c in enumerate(cables):
            check(f"cables[{i}].segment", c.segment, ge=0, le=n - 1, integer=True)
        b = self.actuation_basis()
        if np.linalg.matrix_rank(b) < 2 * n:
            raise ConfigError(
                "cable routing cannot actuate every segment in 2 DOF "
                f"(rank {np.linalg.matrix_rank(b)} < {2 * n}); check angles and terminations"
            )

    # ---- derived -------------------------------------------------------------------
    @property
    def n_segments(self) -> int:
        """Number of continuum segments."""
        return len(self.segment_lengths_mm)

    @property
    def n_cables(self) -> int:
        """Number of cables (actuator channels), in ``cables`` order."""
        return len(self.cables)

    @property
    def total_length_mm(self) -> float:
        """Sum of the segment lengths, mm."""
        return float(sum(self.segment_lengths_mm))

    def actuation_basis(self) -> np.ndarray:
        """B (n_cables x 2n): q = -B @ u with u_k = r-free (theta_k cos phi_k, theta_k sin phi_k).

        Row j, columns 2k:2k+2 hold r_j*(cos a_j, sin a_j) where cable j runs through segment k
        (eq. 6 generalised to any routing: q_j = -sum_k r_j theta_k cos(phi_k - a_j)).
        """
        b = np.zeros((self.n_cables, 2 * self.n_segments))
        for j, c in enumerate(self.cables):
            for k in range(c.segment + 1):
                b[j, 2 * k] = c.radius_mm * math.cos(c.angle_rad)
                b[j, 2 * k + 1] = c.radius_mm * math.sin(c.angle_rad)
        return b

    # ---- (de)serialisation -----------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists for tuples), the inverse of :meth:`from_dict`."""
        d = asdict(self)
        d["segment_lengths_mm"] = list(self.segment_lengths_mm)
        d["cables"] = [asdict(c) for c in self.cables]
        d["markers"] = layout_to_dict(self.markers)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> RobotGeometry:
        """Build from a mapping (a TOML/JSON table); unknown keys raise ``ConfigError`` naming them."""
        _from_mapping(cls, data, "geometry")
        kw = dict(data)
        if "cables" in kw:
            cables = []
            for i, c in enumerate(kw["cables"]):
                _from_mapping(Cable, c, f"geometry.cables[{i}]")
                cables.append(Cable(**c))
            kw["cables"] = tuple(cables)
        if "segment_lengths_mm" in kw:
            kw["segment_lengths_mm"] = tuple(kw["segment_lengths_mm"])
        if "markers" in kw:
            kw["markers"] = layout_from_dict(kw["markers"])
        return cls(**kw)

    def replace(self, **changes: Any) -> RobotGeometry:
        """A copy with the given fields changed, validated again."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d.update(changes)
        return RobotGeometry(**d)


DEFAULT_GEOMETRY = RobotGeometry()
