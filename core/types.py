"""Typed values carried along one control tick (see ARCHITECTURE.md).

camera -> Frame -> tracker -> Measurement -> estimator -> TipState -> controller -> Command
All positions in the RCM frame, mm; angles rad unless the name says deg; times s.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
"""A float64 array; shapes and units are in each name or docstring."""
BoolArray = npt.NDArray[np.bool_]
"""A boolean mask array."""
IntArray = npt.NDArray[np.int_]
"""An integer array (ticks, indices, labels)."""

MARKERS: tuple[str, ...] = ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2")
"""Tracked points: segment-tip points of interest and the two blue tip markers (Section IV-A).
tip_marker_1 is the proximal one of the two, tip_marker_2 the distal one."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a colour(+aligned depth) stream, pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """The 3x3 pinhole camera matrix K, pixels."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


D435_640x480 = Intrinsics(width=640, height=480, fx=615.0, fy=615.0, cx=320.0, cy=240.0)
# the D435's 16:9 colour mode: the same vertical field and square pixels, wider
D435_848x480 = Intrinsics(width=848, height=480, fx=615.0, fy=615.0, cx=424.0, cy=240.0)
D435_PROFILES: dict[tuple[int, int], Intrinsics] = {(640, 480): D435_640x480, (848, 480): D435_848x480}


@dataclass(frozen=True)
class Frame:
    """One camera frame. ``depth_mm`` is aligned to colour (None for colour-only cameras)."""

    t_s: float
    seq: int
    color_rgb: np.ndarray  # (H, W, 3) uint8, RGB order
    depth_mm: np.ndarray | None  # (H, W) float32 mm, 0 = no depth
    intrinsics: Intrinsics


@dataclass(frozen=True)
class Measurement:
    """What the tracker saw in one frame: marker positions in the RCM frame (mm)."""

    t_s: float
    points_mm: dict[str, np.ndarray]  # name -> (3,), only for markers that were seen
    pixel_uv: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (2,) sub-pixel centroid

    def seen(self, name: str) -> bool:
        """Whether marker ``name`` was found in this frame."""
        return name in self.points_mm


@dataclass(frozen=True)
class TipState:
    """Estimator output: smoothed segment tips and tip angle, with the age of each marker."""

    t_s: float
    seg_tips_mm: np.ndarray  # (n_segments, 3) RCM frame
    seg_tip_vel_mm_s: np.ndarray  # (n_segments, 3)
    tip_angle_deg: float  # Θ: angle between tip direction and +z
    marker_age_s: dict[str, float]  # time since each marker was last measured
    valid: bool  # False until every marker has been seen once
    tip_direction: np.ndarray | None = None  # (3,) unit nozzle axis toward the tip markers (line fit of the three)
    frame_dt_s: float | None = None  # the camera's running frame interval the estimate is built on (s)

    @property
    def tip_mm(self) -> np.ndarray:
        """Distal tip position (3,) mm, RCM frame."""
        tip: np.ndarray = self.seg_tips_mm[-1]
        return tip

    @property
    def max_age_s(self) -> float:
        """Age of the stalest marker, s (inf when none has been seen)."""
        return max(self.marker_age_s.values()) if self.marker_age_s else float("inf")


@dataclass(frozen=True)
class Command:
    """What the controller wants sent, after clamping to limits (what was actually commanded)."""

    psi_rad: np.ndarray  # (2n,) theta1, phi1, theta2, phi2, ...
    cables_mm: np.ndarray  # (n_cables,) cable displacements, + = released, - = pulled (eq. 6)
    slide_mm: float  # insertion h
    pump_on: bool = False
    clamped: tuple[str, ...] = ()  # names of limits that were hit this tick
