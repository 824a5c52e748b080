"""Remaining blood measured from endoscope frames (pure; the same code on the simulator and the rig).

    mon = BloodMonitor(homography, frame_size=(640, 480))
    m = mon.update(frame_rgb, t_s, tip_mm=(x, y))   # -> BloodMeasurement

The frame is segmented (robust method) at ``scale`` of its size; pixel areas are converted to
work-plane mm^2 through the homography (each pixel's own scale, so perspective is honest).
The suction tube hides the blood under it: the disk of ``tip_radius_mm`` around the tip's
projection counts as blood in proportion to the blood in the ring around it (unknown under the
tube, assumed like its surroundings), and is reported as ``occluded_mm2``.
``remaining_fraction`` is the area now over the reference area (the first measurement after
``reset``, or ``set_reference``). A monocular image sees area, not depth: thin films count like
deep pools, and a film below about 0.05 mm is not seen.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .homography import PlaneHomography, apply_h
from .image import as_rgb_uint8
from .segmentation import SegmentParams, segment_blood

# A draining field leaves thin films on pale tissue, which the smoke (veil) compensation reads
# as haze and turns the whole view red: off for live measurement unless the site is smoky.
MONITOR_PARAMS = SegmentParams(smoke_compensation=False)


@dataclass(frozen=True)
class BloodMeasurement:
    """One measurement of the remaining blood (work-plane areas in mm^2)."""

    t_s: float  # time of the frame it was made from
    area_mm2: float  # blood seen, plus the estimate under the tube
    remaining_fraction: float  # area_mm2 / reference_area_mm2 (1.0 before a reference exists)
    reference_area_mm2: float
    roi_area_mm2: float  # blood inside the region of interest (the planned region, grown), or area_mm2
    outside_roi_mm2: float  # blood outside it (new bleeding, spreading): a re-plan cue
    occluded_mm2: float  # the tube's disk area counted as blood
    compute_s: float  # segmentation time (wall)
    mask: np.ndarray  # (h, w) bool at the monitor's scale, read-only
    opaque: np.ndarray | None = None  # (h, w) bool: blood dark enough to be deeper than a film (~0.5 mm)

    def to_dict(self) -> dict[str, Any]:
        """The scalar fields as a JSON-ready dict (finite floats rounded to 4 places; masks left out)."""
        return {
            k: (round(v, 4) if isinstance(v, float) and math.isfinite(v) else v)
            for k, v in self.__dict__.items()
            if k not in ("mask", "opaque")
        }


class BloodMonitor:
    """Stateful (reference area, ROI); call ``update`` from one thread (a few Hz)."""

    def __init__(
        self,
        homography: PlaneHomography,
        *,
        frame_size: tuple[int, int] = (640, 480),
        scale: float = 0.5,
        tip_radius_mm: float = 4.5,
        roi_grow_mm: float = 4.0,
        opaque_ratio: float = 0.7,
        params: SegmentParams = MONITOR_PARAMS,
    ):
        if not isinstance(homography, PlaneHomography):
            raise InvalidInputError("BloodMonitor needs a PlaneHomography (image -> work plane)")
        if not (0.1 <= scale <= 1.0):
            raise InvalidInputError(f"scale must be in [0.1, 1], got {scale}")
        self.hom, self.scale, self.params = homography, float(scale), params
        self.opaque_ratio = float(opaque_ratio)
        self.tip_radius_mm, self.roi_grow_mm = float(tip_radius_mm), float(roi_grow_mm)
        w, h = int(frame_size[0]), int(frame_size[1])
        self.frame_size = (w, h)
        self.small = (max(8, int(round(w * scale))), max(8, int(round(h * scale))))
        sx, sy = self.small[0] / w, self.small[1] / h
        uu, vv = np.meshgrid((np.arange(self.small[0]) + 0.5) / sx - 0.5, (np.arange(self.small[1]) + 0.5) / sy - 0.5)
        uv = np.column_stack([uu.ravel(), vv.ravel()])
        self.px_area_mm2 = (homography.mm_per_px(uv) ** 2 / (sx * sy)).reshape(self.small[1], self.small[0])
        self.plane_xy = apply_h(homography.H, uv).reshape(self.small[1], self.small[0], 2)
        self.reference_mm2: float | None = None
        self.roi: np.ndarray | None = None
        self.last: BloodMeasurement | None = None

    def reset(self) -> None:
        """Forget the reference and ROI: the next measurement becomes the reference."""
        self.reference_mm2, self.roi, self.last = None, None, None

    def set_reference(self, area_mm2: float) -> None:
        """Set the area (mm^2) ``remaining_fraction`` is relative to; raises InvalidInputError unless > 0."""
        if not (area_mm2 > 0 and math.isfinite(area_mm2)):
            raise InvalidInputError(f"reference area must be > 0, got {area_mm2}")
        self.reference_mm2 = float(area_mm2)

    def set_roi(self, mask_px: np.ndarray | None) -> None:
        """Region of interest (full-frame bool mask, e.g. the plan's region), grown by roi_grow_mm."""
        if mask_px is None:
            self.roi = None
            return
        m = np.asarray(mask_px, bool)
        if m.shape != (self.frame_size[1], self.frame_size[0]):
            raise InvalidInputError(f"roi mask shape {m.shape} != frame {(self.frame_size[1], self.frame_size[0])}")
        small = cv2.resize(m.astype(np.uint8), self.small, interpolation=cv2.INTER_NEAREST)
        r = max(1, int(round(self.roi_grow_mm / float(np.sqrt(np.median(self.px_area_mm2))))))
        self.roi = cv2.dilate(small, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))) > 0

    def update(self, frame_rgb: np.ndarray, t_s: float, *, tip_mm: Any = None) -> BloodMeasurement:
        """Measure the blood in one RGB frame at ``t_s`` (s); ``tip_mm`` (RCM mm) masks the tube's disk and
        counts it at the blood fraction of the ring around it. Returns work-plane areas (mm^2); the
        first non-empty one becomes the reference. Raises InvalidInputError on a bad image or a frame
        size other than the monitor's."""
        img = as_rgb_uint8(frame_rgb, name="frame")
        if (img.shape[1], img.shape[0]) != self.frame_size:
            raise InvalidInputError(f"frame is {img.shape[1]}x{img.shape[0]}, monitor expects {self.frame_size}")
        t0 = time.perf_counter()
        small = cv2.resize(img, self.small, interpolation=cv2.INTER_AREA) if self.scale < 1 else img
        mask = segment_blood(small, params=self.params)
        occluded, tube = 0.0, None
        if tip_mm is not None:
            d = np.hypot(self.plane_xy[..., 0] - float(tip_mm[0]), self.plane_xy[..., 1] - float(tip_mm[1]))
            tube = d <= self.tip_radius_mm * 1.15
            ring = (d > self.tip_radius_mm * 1.15) & (d <= self.tip_radius_mm * 1.15 + 3.0)
            if tube.any() and ring.any():
                occluded = float(mask[ring].mean()) * float(self.px_area_mm2[tube].sum())
                mask = mask & ~tube
        area = float(self.px_area_mm2[mask].sum()) + occluded
        if self.roi is not None:
            roi_area = float(self.px_area_mm2[mask & self.roi].sum()) + occluded
        else:
            roi_area = area
        if self.reference_mm2 is None and area > 0:
            self.reference_mm2 = area
        ref = self.reference_mm2 or 0.0
        # Blood absorbs: a film lets the tissue show through, a pool is dark. Opaque = blood darker
        # than opaque_ratio x the median brightness of the tissue around it.
        v = small.max(axis=2)
        tissue_v = float(np.median(v[~mask])) if (~mask).any() else 255.0
        opaque = mask & (v < self.opaque_ratio * tissue_v)
        mask.setflags(write=False)
        opaque.setflags(write=False)
        m = BloodMeasurement(
            t_s=float(t_s),
            area_mm2=area,
            remaining_fraction=area / ref if ref > 0 else 1.0,
            reference_area_mm2=ref,
            roi_area_mm2=roi_area,
            outside_roi_mm2=area - roi_area,
            occluded_mm2=occluded,
            compute_s=time.perf_counter() - t0,
            mask=mask,
            opaque=opaque,
        )
        self.last = m
        return m

    def full_mask(self, m: BloodMeasurement) -> np.ndarray:
        """The measurement's mask at the frame's size (for planning on it)."""
        return np.asarray(cv2.resize(m.mask.astype(np.uint8), self.frame_size, interpolation=cv2.INTER_NEAREST) > 0)
