"""Monitor-mask helpers of live suction (live.py, pure): areas, resizing, nearness, pools and catchments."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .monitor import BloodMonitor


@dataclass(frozen=True)
class TissueMap:
    """The empty site's tissue elevation (a scan before the bleeding; the simulator's field has one)."""

    floor_mm: np.ndarray
    """(R, C) tissue height above the work plane (mm, toward the camera) per cell; row i at y, column j at x."""
    origin_mm: tuple[float, float]
    """(x, y) of the grid's corner in the RCM frame (mm)."""
    cell_mm: float
    """Cell side (mm)."""

    def __post_init__(self) -> None:
        f = np.asarray(self.floor_mm, float)
        if f.ndim != 2 or min(f.shape) < 2 or not np.all(np.isfinite(f)):
            raise InvalidInputError(f"tissue map floor_mm must be a finite (R>=2, C>=2) grid, got shape {f.shape}")
        if not (math.isfinite(self.cell_mm) and self.cell_mm > 0):
            raise InvalidInputError(f"tissue map cell_mm must be > 0, got {self.cell_mm!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TissueMap:
        """From the console's ``{floor_mm, origin_mm, cell_mm}`` (server/sim_pool.py ``tissue_map``)."""
        o = d["origin_mm"]
        return cls(np.asarray(d["floor_mm"], float), (float(o[0]), float(o[1])), float(d["cell_mm"]))


def spot_plan_xy(mask: np.ndarray, monitor: BloodMonitor) -> np.ndarray | None:
    """Plane point of the largest measured blob (for slivers no in-blood path fits)."""
    n, lab, stats, cents = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 1:
        return None
    k = 1 + int(np.argmax(stats[1:, 4]))
    i, j = np.argwhere(lab == k)[len(np.argwhere(lab == k)) // 2]
    return np.asarray(monitor.plane_xy[i, j].copy())


def pool_of(
    mask: np.ndarray | None,
    tissue_px: np.ndarray,
    monitor: BloodMonitor,
    target_xy: np.ndarray | None,
    field: TissueMap,
) -> tuple[int, int] | None:
    """The lowest tissue cell of the measured pool under the target (or of the lowest pool)."""
    if mask is None or not mask.any():
        return None
    _, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if target_xy is None:
        i, j = np.unravel_index(np.argmin(np.where(mask, tissue_px, np.inf)), tissue_px.shape)
    else:  # the blood pixel nearest the target (the tube hides the blood under it)
        d = np.hypot(monitor.plane_xy[..., 0] - target_xy[0], monitor.plane_xy[..., 1] - target_xy[1])
        i, j = np.unravel_index(np.argmin(np.where(mask, d, np.inf)), d.shape)
    ii, jj = np.nonzero(lab == lab[i, j])
    k = int(np.argmin(tissue_px[ii, jj]))
    x, y = monitor.plane_xy[ii[k], jj[k]]
    r, c = field.floor_mm.shape
    return (
        int(np.clip((y - field.origin_mm[1]) // field.cell_mm, 0, r - 1)),
        int(np.clip((x - field.origin_mm[0]) // field.cell_mm, 0, c - 1)),
    )


def deep_elsewhere(
    opaque: np.ndarray | None, monitor: BloodMonitor, px_basin: np.ndarray, skip: set[int], min_mm2: float
) -> np.ndarray | None:
    """The deep (opaque) blood outside the catchments ``skip``, in the catchment that shows the most
    of it, if that is at least ``min_mm2``; else None."""
    if opaque is None:
        return None
    deep = opaque & ~np.isin(px_basin, list(skip)) & (px_basin >= 0)
    if not deep.any():
        return None
    area = np.bincount(px_basin[deep], weights=monitor.px_area_mm2[deep])
    k = int(np.argmax(area))
    return np.asarray(deep & (px_basin == k)) if area[k] >= min_mm2 else None


def area_mm2(monitor: BloodMonitor, mask_small: np.ndarray | None) -> float:
    return 0.0 if mask_small is None else float(monitor.px_area_mm2[mask_small].sum())


def full_mask(monitor: BloodMonitor, mask_small: np.ndarray) -> np.ndarray:
    return np.asarray(cv2.resize(mask_small.astype(np.uint8), monitor.frame_size, interpolation=cv2.INTER_NEAREST) > 0)


def small_mask(mask_full: np.ndarray, monitor: BloodMonitor) -> np.ndarray:
    return np.asarray(cv2.resize(mask_full.astype(np.uint8), monitor.small, interpolation=cv2.INTER_NEAREST) > 0)


def blood_within(mask_small: np.ndarray | None, monitor: BloodMonitor, xy: np.ndarray, radius_mm: float) -> bool:
    if mask_small is None or not mask_small.any():
        return False
    d = np.hypot(monitor.plane_xy[..., 0] - xy[0], monitor.plane_xy[..., 1] - xy[1])
    return bool((mask_small & (d <= radius_mm)).any())
