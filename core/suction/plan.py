"""plan_suction: image -> blood region -> coverage path in pixels and RCM mm, with its report.

Calibrated planning happens on a rectified raster of the work plane (mm), so row spacing,
footprint, reachability and coverage are all exact in mm whatever the camera's perspective.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, TypeGuard, cast, overload

import cv2
import numpy as np
from scipy import ndimage

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.errors import InvalidInputError, UnreachableError

from . import level
from .homography import CalibrationRequiredError, PlaneHomography
from .image import DEFAULT_MAX_PIXELS, as_rgb_uint8, downscale, to_orig_px, to_work_px, work_scale
from .inblood import InBloodPath, path_over, plan_in_blood
from .planning import CoveragePath, coverage_fraction, plan_coverage
from .regions import Polygon, RegionSpec, Seed, select_region
from .segmentation import DEFAULT_PARAMS, SegmentParams, segment_blood
from .timing import time_path

MAX_RASTER_PX = 1_500_000

RegionArg = RegionSpec | Sequence[RegionSpec] | None


@dataclass(frozen=True)
class ClipReport:
    """The part of the region outside the reachable annulus (planned around, not dropped)."""

    area_mm2: float = 0.0
    fraction: float = 0.0
    centroid_mm: tuple[float, float] | None = None  # RCM (x, y)
    centroid_px: tuple[float, float] | None = None  # original image (x, y)
    bbox_mm: tuple[float, float, float, float] | None = None  # x_min, y_min, x_max, y_max
    max_radius_mm: float = 0.0
    reach_mm: tuple[float, float] = (0.0, 0.0)  # (rho_min, rho_max) on the work plane


@dataclass(frozen=True)
class SuctionPlan:
    """A suction plan. Arrays are read-only. Path arrays share one index; ``piece[k] == -1``
    marks the segment arriving at point k as a transit hop between pools (not sucking)."""

    path_px: np.ndarray  # (N, 2) original-image pixels (x, y)
    path_rcm_mm: np.ndarray | None  # (N, 3) RCM mm, z = work plane z; None when uncalibrated
    path_t_s: np.ndarray | None  # (N,) planned time at each point
    tip_z_setpoint_mm: np.ndarray | None  # (N,) level-following RCM z under the assumed depth
    piece: np.ndarray  # (N,) int
    mask: np.ndarray  # (H, W) bool region actually picked, original resolution
    calibrated: bool
    method: str
    region_area_mm2: float | None
    region_area_px: int
    reachable_fraction: float
    coverage: float  # fraction of reachable region within footprint/2 of the sucking path
    path_length_mm: float | None
    path_length_px: float
    tip_speed_mm_s: float | None
    estimated_time_s: float | None
    time_to_empty_s: float | None
    surface_fall_mm_s: float | None
    footprint_mm: float | None
    row_spacing_mm: float | None
    grid_shape: tuple[int, int]
    max_excursion_mm: float | None
    smoothing: dict[str, int] = field(default_factory=dict)
    clipped: ClipReport = field(default_factory=ClipReport)
    work_scale: float = 1.0
    warnings: tuple[str, ...] = ()
    path_over_blood: float = float("nan")  # fraction of sucking path length with the nozzle centre over the region
    narrow_area_mm2: float = 0.0  # region narrower than the nozzle: not planned (in-blood mode)
    stay_in_blood: bool = True  # False: the paper's Algorithm 2 path (may leave the region by a footprint radius)

    def robot_path_mm(self) -> np.ndarray:
        """The (N, 3) path in RCM mm (z = work plane); raises CalibrationRequiredError when uncalibrated."""
        if self.path_rcm_mm is None:
            raise CalibrationRequiredError(
                "this plan was made without an image-to-surface calibration; robot coordinates are refused"
            )
        return self.path_rcm_mm

    def to_dict(self, *, include_mask: bool = False) -> dict[str, Any]:
        """JSON-able summary (lists, floats); the mask only if asked."""

        def arr(a: np.ndarray | None) -> Any:
            return None if a is None else np.asarray(a).tolist()

        d = {
            k: getattr(self, k)
            for k in (
                "calibrated",
                "method",
                "region_area_mm2",
                "region_area_px",
                "reachable_fraction",
                "coverage",
                "path_length_mm",
                "path_length_px",
                "tip_speed_mm_s",
                "estimated_time_s",
                "time_to_empty_s",
                "surface_fall_mm_s",
                "footprint_mm",
                "row_spacing_mm",
                "max_excursion_mm",
                "work_scale",
                "path_over_blood",
                "narrow_area_mm2",
                "stay_in_blood",
            )
        }
        d.update(
            path_px=arr(self.path_px),
            path_rcm_mm=arr(self.path_rcm_mm),
            path_t_s=arr(self.path_t_s),
            tip_z_setpoint_mm=arr(self.tip_z_setpoint_mm),
            piece=arr(self.piece),
            grid_shape=list(self.grid_shape),
            smoothing=dict(self.smoothing),
            clipped=self.clipped.__dict__.copy(),
            warnings=list(self.warnings),
        )
        if include_mask:
            d["mask"] = arr(self.mask)
        return d


@overload
def _ro(a: None) -> None: ...
@overload
def _ro(a: np.ndarray) -> np.ndarray: ...
def _ro(a: np.ndarray | None) -> np.ndarray | None:
    if a is None:
        return None
    a = np.array(a)
    a.setflags(write=False)
    return a


def _scale_region(region: RegionArg, sxy: tuple[float, float], shape: tuple[int, int]) -> RegionArg:
    if region is None or sxy == (1.0, 1.0):
        return region
    if isinstance(region, (list, tuple)):
        return [cast(RegionSpec, _scale_region(r, sxy, shape)) for r in region]  # an item keeps its kind
    if isinstance(region, Seed):
        ((x, y),) = to_work_px(np.array([[region.x, region.y]], float), sxy)
        return Seed(float(x), float(y))
    if isinstance(region, Polygon):
        try:
            pts = np.asarray(region.points, float)
        except (TypeError, ValueError):
            return region
        if pts.ndim != 2 or pts.shape[1:] != (2,):
            return region
        return Polygon(tuple(map(tuple, to_work_px(pts, sxy))))
    if isinstance(region, np.ndarray) and region.ndim == 2:
        return np.asarray(
            cv2.resize(region.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
        )
    return region


def _only_masks(region: RegionArg) -> TypeGuard[np.ndarray | list[np.ndarray] | tuple[np.ndarray, ...]]:
    items = list(region) if isinstance(region, (list, tuple)) else [region]
    return region is not None and len(items) > 0 and all(isinstance(r, np.ndarray) for r in items)


def _reach(geometry: RobotGeometry, z_mm: float) -> tuple[float, float]:
    from vertip.core.ik import plane_reach_mm

    r = plane_reach_mm(geometry, z_mm)
    if r.empty or not math.isfinite(r.rho_max_mm):
        raise UnreachableError(
            f"no verticalised tip pose reaches the work plane z = {z_mm:.1f} mm "
            f"(slide travel {geometry.slide_min_mm}..{geometry.slide_max_mm} mm)"
        )
    return float(r.rho_min_mm), float(r.rho_max_mm)


def plan_suction(
    image_rgb: np.ndarray,
    *,
    region: RegionSpec | Sequence[RegionSpec] | None = None,
    homography: PlaneHomography | None = None,
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    method: str = "robust",
    grid: tuple[int, int] = (30, 40),
    footprint_mm: float | None = None,
    flow_ml_min: float = level.DEFAULT_FLOW_ML_MIN,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    initial_height_mm: float = 3.0,
    max_tip_speed_mm_s: float = 10.0,
    min_tip_speed_mm_s: float = 1.0,
    work_plane_z_mm: float | None = None,
    depth_mm: float = level.DEFAULT_DEPTH_MM,
    floor_margin_mm: float = level.DEFAULT_FLOOR_MARGIN_MM,
    allow_uncalibrated: bool = False,
    params: SegmentParams = DEFAULT_PARAMS,
    stay_in_blood: bool = True,
) -> SuctionPlan:
    """Plan suction of the blood in ``image_rgb`` (H, W, 3) uint8 RGB.

    region: None (all blood), Seed(x, y), Polygon(points), a bool (H, W) mask, or a list of these
    (their union; pools are swept one after the other). A mask region skips segmentation.
    homography: image -> work plane (RCM mm). Without it CalibrationRequiredError is raised,
    unless ``allow_uncalibrated`` (then a pixel-only preview on a ``grid`` = (U, V) pixelisation).
    footprint_mm: suction footprint diameter (default: geometry.suction_channel_mm); rows are
    spaced footprint / sqrt(2) so the swept band covers cell corners too.
    initial_height_mm: assumed liquid height (a monocular image cannot see it) for timing.
    stay_in_blood: keep the whole nozzle over the region (default); False plans the paper's
    Algorithm 2 path, which may leave the region by a footprint radius at row ends and turns.
    """
    img = as_rgb_uint8(image_rgb)
    if homography is None and not allow_uncalibrated:
        raise CalibrationRequiredError(
            "no image-to-work-surface calibration: pass homography= (fit_homography from >= 4 marked "
            "points, or homography_from_pose from camera intrinsics and pose); robot coordinates refused"
        )
    if homography is not None and not isinstance(homography, PlaneHomography):
        raise InvalidInputError(f"homography must be a PlaneHomography, got {type(homography).__name__}")
    for name, v in (
        ("flow_ml_min", flow_ml_min),
        ("max_tip_speed_mm_s", max_tip_speed_mm_s),
        ("min_tip_speed_mm_s", min_tip_speed_mm_s),
    ):
        if not (math.isfinite(float(v)) and v > 0):
            raise InvalidInputError(f"{name} must be > 0, got {v!r}")
    h0, w0 = img.shape[:2]
    scale = work_scale(img.shape, max_pixels)
    small = downscale(img, scale)
    warnings: list[str] = []
    if scale < 1.0:
        warnings.append(
            f"image {w0}x{h0} planned on a copy downscaled by {scale:.3f} ({small.shape[1]}x{small.shape[0]})"
        )
    sxy = (small.shape[1] / w0, small.shape[0] / h0)
    reg = _scale_region(region, sxy, small.shape[:2])
    if _only_masks(reg):
        blood = np.zeros(small.shape[:2], bool)
        for m in reg if isinstance(reg, (list, tuple)) else [reg]:
            if m.shape != blood.shape:
                raise InvalidInputError(f"region mask has shape {m.shape}, image is {blood.shape}")
            blood |= m.astype(bool)
    else:
        blood = segment_blood(small, method=method, params=params)
    picked = select_region(blood, reg)
    full_mask = (
        picked if scale == 1.0 else cv2.resize(picked.astype(np.uint8), (w0, h0), interpolation=cv2.INTER_NEAREST) > 0
    )
    if homography is None:
        return _plan_pixels(picked, full_mask, sxy, scale, grid, method, warnings)
    return _plan_metric(
        picked,
        full_mask,
        sxy,
        scale,
        homography.scaled_image(sxy),
        geometry,
        method,
        footprint_mm,
        flow_ml_min,
        initial_height_mm,
        max_tip_speed_mm_s,
        min_tip_speed_mm_s,
        work_plane_z_mm,
        depth_mm,
        floor_margin_mm,
        warnings,
        stay_in_blood,
    )


def _plan_pixels(
    picked: np.ndarray,
    full_mask: np.ndarray,
    sxy: tuple[float, float],
    scale: float,
    grid: tuple[int, int],
    method: str,
    warnings: list[str],
) -> SuctionPlan:
    u, v = int(grid[0]), int(grid[1])
    if u < 1 or v < 1:
        raise InvalidInputError(f"grid must be (U, V) >= 1, got {grid}")
    h, w = picked.shape
    cell = (h / u, w / v)
    tol = 0.5 * math.hypot(*cell)
    cp = plan_coverage(picked, cell, tol)
    suck = cp.piece >= 0
    cov = coverage_fraction(picked, cp.points, tol, suck)
    pts = to_orig_px(cp.points - 0.5, sxy)  # raster centres at +0.5 -> OpenCV pixel centres
    length = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0
    warnings.append("uncalibrated: pixel-only plan, no robot coordinates (fit a homography first)")
    return SuctionPlan(
        path_px=_ro(pts),
        path_rcm_mm=None,
        path_t_s=None,
        tip_z_setpoint_mm=None,
        piece=_ro(cp.piece),
        mask=_ro(full_mask),
        calibrated=False,
        method=method,
        region_area_mm2=None,
        region_area_px=int(full_mask.sum()),
        reachable_fraction=float("nan"),
        coverage=cov,
        path_length_mm=None,
        path_length_px=length,
        tip_speed_mm_s=None,
        estimated_time_s=None,
        time_to_empty_s=None,
        surface_fall_mm_s=None,
        footprint_mm=None,
        row_spacing_mm=None,
        grid_shape=tuple(cp.grid.shape),
        max_excursion_mm=None,
        smoothing=dict(spans=cp.spans_total, pchip=cp.spans_pchip, linear=cp.spans_linear),
        work_scale=scale,
        warnings=tuple(warnings),
    )


def _plan_metric(
    picked: np.ndarray,
    full_mask: np.ndarray,
    sxy: tuple[float, float],
    scale: float,
    hom: PlaneHomography,
    geometry: RobotGeometry,
    method: str,
    footprint_mm: float | None,
    flow_ml_min: float,
    initial_height_mm: float,
    v_max: float,
    v_min: float,
    work_plane_z_mm: float | None,
    depth_mm: float,
    floor_margin_mm: float,
    warnings: list[str],
    stay_in_blood: bool = True,
) -> SuctionPlan:
    z = geometry.work_plane_z_mm if work_plane_z_mm is None else float(work_plane_z_mm)
    fp = geometry.suction_channel_mm if footprint_mm is None else float(footprint_mm)
    if not (math.isfinite(fp) and fp > 0):
        raise InvalidInputError(f"footprint_mm must be > 0, got {footprint_mm!r}")
    rho_min, rho_max = _reach(geometry, z)
    spacing = fp / math.sqrt(2.0)
    # Rectified raster over the region's footprint on the plane (mm), cells of 8 raster px.
    ys, xs = np.nonzero(picked)
    corners = np.array(
        [[xs.min(), ys.min()], [xs.max() + 1, ys.min()], [xs.max() + 1, ys.max() + 1], [xs.min(), ys.max() + 1]], float
    )
    q = hom.to_plane(corners)
    lo, hi = q.min(axis=0) - fp, q.max(axis=0) + fp
    res = spacing / 8.0
    if (hi - lo).prod() / res**2 > MAX_RASTER_PX:
        res = math.sqrt((hi - lo).prod() / MAX_RASTER_PX)
        warnings.append(f"planning raster coarsened to {res:.3f} mm/px (region spans {hi - lo} mm)")
    k = spacing / res  # cell size in raster px
    wr, hr = int(math.ceil((hi[0] - lo[0]) / res)), int(math.ceil((hi[1] - lo[1]) / res))
    to_raster = np.array([[1 / res, 0, -lo[0] / res], [0, 1 / res, -lo[1] / res], [0, 0, 1.0]])
    warp = to_raster @ hom.H
    # Image pixels have their centres at integers (OpenCV); raster pixel j spans [j, j + 1).
    shift = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    region = (
        cv2.warpPerspective(picked.astype(np.uint8), np.linalg.inv(shift) @ warp, (wr, hr), flags=cv2.INTER_NEAREST) > 0
    )
    if not region.any():
        raise InvalidInputError("the picked region vanishes when mapped to the work plane (check the homography)")
    gx = lo[0] + (np.arange(wr) + 0.5) * res
    gy = lo[1] + (np.arange(hr) + 0.5) * res
    rho = np.hypot(gx[None, :], gy[:, None])
    disk = (rho >= rho_min) & (rho <= rho_max)
    reach_region = region & disk
    clipped = region & ~disk
    area_px = int(region.sum())
    area_mm2 = area_px * res * res
    reach_frac = float(reach_region.sum()) / area_px
    clip = ClipReport(reach_mm=(rho_min, rho_max))
    if clipped.any():
        cy, cx = np.nonzero(clipped)
        cmm = (float(gx[cx].mean()), float(gy[cy].mean()))
        cpx = to_orig_px(hom.to_image(np.array([cmm])), sxy)[0]
        clip = ClipReport(
            area_mm2=float(clipped.sum() * res * res),
            fraction=1.0 - reach_frac,
            centroid_mm=cmm,
            centroid_px=(float(cpx[0]), float(cpx[1])),
            bbox_mm=(float(gx[cx].min()), float(gy[cy].min()), float(gx[cx].max()), float(gy[cy].max())),
            max_radius_mm=float(rho[clipped].max()),
            reach_mm=(rho_min, rho_max),
        )
    if not reach_region.any():
        # region is non-empty, so all of it is clipped: clip has its centroid
        c_mm = cast(tuple[float, float], clip.centroid_mm)
        raise UnreachableError(
            f"region ({area_mm2:.0f} mm^2, radius {rho[region].min():.1f}..{rho[region].max():.1f} mm from the RCM "
            f"axis, centroid ({c_mm[0]:.1f}, {c_mm[1]:.1f}) mm) lies entirely outside the "
            f"reachable annulus rho in [{rho_min:.1f}, {rho_max:.1f}] mm on z = {z:.1f} mm"
        )
    if clipped.any():
        c_mm, c_px = cast(tuple[float, float], clip.centroid_mm), cast(tuple[float, float], clip.centroid_px)
        warnings.append(
            f"{100 * clip.fraction:.1f}% of the region ({clip.area_mm2:.0f} mm^2) is out of reach "
            f"(rho up to {clip.max_radius_mm:.1f} mm > {rho_max:.1f} mm) around ({c_mm[0]:.1f}, "
            f"{c_mm[1]:.1f}) mm = pixel ({c_px[0]:.0f}, {c_px[1]:.0f}); "
            "it is not planned"
        )
    tol = 0.5 * fp / res
    narrow_mm2, over_blood = 0.0, float("nan")
    cp: InBloodPath | CoveragePath
    if stay_in_blood:
        cp = plan_in_blood(region, tol, k, hard=disk)
        if not cp.safe.any():
            raise InvalidInputError(
                f"the region ({area_mm2:.0f} mm^2) is nowhere wider than the {fp:g} mm nozzle inside the reachable "
                "annulus: no path keeps the nozzle over the blood"
            )
        cov, over_blood = cp.coverage, cp.over_region
        narrow_mm2 = float(cp.narrow.sum() * res * res)
        if narrow_mm2 > 0.005 * area_mm2:
            warnings.append(
                f"{narrow_mm2:.0f} mm^2 ({100 * narrow_mm2 / area_mm2:.1f}%) of the region is narrower than "
                f"the {fp:g} mm nozzle (necks, vessels, corners): not planned, the nozzle stays in the blood"
            )
    else:  # the paper's Algorithm 2 path: may stray a footprint radius outside the region
        cp = plan_coverage(reach_region, (k, k), tol, hard=disk)
        cov = coverage_fraction(reach_region, cp.points, tol, cp.piece >= 0)
        over_blood = path_over(region, cp.points, cp.piece)
    suck = cp.piece >= 0
    xy = np.column_stack([lo[0] + cp.points[:, 0] * res, lo[1] + cp.points[:, 1] * res])
    # Numerical safety: never emit a point outside the reachable annulus.
    r = np.hypot(xy[:, 0], xy[:, 1])
    over = r > rho_max
    xy[over] *= (rho_max / r[over])[:, None]
    under = (r < rho_min) & (r > 0)
    xy[under] *= (rho_min / r[under])[:, None]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1) if len(xy) > 1 else np.zeros(0)
    length = float(seg.sum())
    suck_len = float(seg[suck[1:]].sum()) if len(seg) else 0.0
    # Per-pool areas (whole connected pool, reachable or not: it all drains through the tip).
    n_lab, lab = cv2.connectedComponents(region.astype(np.uint8), connectivity=8)
    _, (iy, ix) = ndimage.distance_transform_edt(~region, return_indices=True)
    areas = np.bincount(lab.ravel(), minlength=n_lab) * res * res
    pieces = np.unique(cp.piece[cp.piece >= 0]) if suck.any() else np.array([0])
    t_empty = level.time_to_empty_s(area_mm2, initial_height_mm, flow_ml_min)
    speed = float(np.clip(suck_len / t_empty if t_empty > 0 else v_max, v_min, v_max))
    piece_area = {}
    for p in pieces:
        first = int(np.flatnonzero(cp.piece == p)[0])
        i0 = int(np.clip(np.floor(cp.points[first, 1]), 0, hr - 1))
        j0 = int(np.clip(np.floor(cp.points[first, 0]), 0, wr - 1))
        piece_area[int(p)] = float(areas[lab[iy[i0, j0], ix[i0, j0]]])
    xy, piece, t, tip_z = time_path(
        xy,
        cp.piece,
        piece_area,
        speed_mm_s=speed,
        work_plane_z_mm=z,
        initial_height_mm=initial_height_mm,
        flow_ml_min=flow_ml_min,
        depth_mm=depth_mm,
        floor_margin_mm=floor_margin_mm,
    )
    px = to_orig_px(hom.to_image(xy), sxy)
    est = max(t_empty, float(t[-1]))
    if suck_len / v_max > t_empty * 1.05:
        warnings.append(
            f"the path needs {suck_len / v_max:.1f} s at {v_max:g} mm/s but the pool empties in "
            f"~{t_empty:.1f} s: the tip will finish the path in a drained region"
        )
    warnings.append(f"timing assumes {initial_height_mm:g} mm of liquid (a monocular image cannot measure depth)")
    if cp.spans_linear:
        warnings.append(
            f"{cp.spans_linear} of {cp.spans_total} spans fell back to straight lines to stay in the region"
        )
    if cov < 0.98:
        warnings.append(f"coverage {100 * cov:.1f}% of the reachable region (< 98%)")
    path_mm = np.column_stack([xy, np.full(len(xy), z)])
    return SuctionPlan(
        path_px=_ro(px),
        path_rcm_mm=_ro(path_mm),
        path_t_s=_ro(t),
        tip_z_setpoint_mm=_ro(tip_z),
        piece=_ro(piece),
        mask=_ro(full_mask),
        calibrated=True,
        method=method,
        region_area_mm2=area_mm2,
        region_area_px=int(full_mask.sum()),
        reachable_fraction=reach_frac,
        coverage=cov,
        path_length_mm=length,
        path_length_px=float(np.linalg.norm(np.diff(px, axis=0), axis=1).sum()) if len(px) > 1 else 0.0,
        tip_speed_mm_s=speed,
        estimated_time_s=est,
        time_to_empty_s=t_empty,
        surface_fall_mm_s=level.surface_fall_rate_mm_s(area_mm2, flow_ml_min),
        footprint_mm=fp,
        row_spacing_mm=spacing,
        grid_shape=tuple(region.shape),
        max_excursion_mm=cp.max_excursion * res,
        path_over_blood=over_blood,
        narrow_area_mm2=narrow_mm2,
        stay_in_blood=stay_in_blood,
        smoothing=dict(spans=cp.spans_total, pchip=getattr(cp, "spans_pchip", 0), linear=cp.spans_linear),
        clipped=clip,
        work_scale=scale,
        warnings=tuple(warnings),
    )
