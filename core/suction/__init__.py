"""Automated suction planning (paper Section V-C, Algorithm 2), pure computation.

Public entry points (the server calls these):
- ``decode_image(bytes, max_bytes=, max_pixels=) -> (H, W, 3) uint8 RGB``
- ``segment_blood(image_rgb, method="robust"|"paper") -> bool mask``
- ``fit_homography(image_px, plane_mm) -> PlaneHomography``; ``homography_from_pose(...)``
- ``plan_suction(image_rgb, region=Seed|Polygon|mask|[...], homography=..., ...) -> SuctionPlan``
- ``tip_depth_setpoint(...)``, ``time_to_empty_s(...)`` (level following)
- ``pool_from_image_mask / make_pool / step_pool / render_top_view`` (pool model for the simulator)
- ``simulate_suction(plan, pool)`` (a pure ideal-tip run: fraction removed, time in depth band)
"""

from .homography import CalibrationRequiredError, PlaneHomography, fit_homography, homography_from_pose, top_view_pose
from .image import as_rgb_uint8, decode_image
from .level import LevelSetpoint, liquid_height_mm, surface_fall_rate_mm_s, time_to_empty_s, tip_depth_setpoint
from .plan import ClipReport, SuctionPlan, plan_suction
from .planning import CoveragePath, coverage_fraction, plan_coverage
from .pool import PoolState, make_pool, pool_from_image_mask, render_top_view, step_pool
from .regions import Polygon, Seed, select_region
from .segmentation import METHODS, SegmentParams, iou, segment_blood
from .sim import SimResult, simulate_suction

__all__ = [
    "CalibrationRequiredError",
    "PlaneHomography",
    "fit_homography",
    "homography_from_pose",
    "top_view_pose",
    "as_rgb_uint8",
    "decode_image",
    "LevelSetpoint",
    "liquid_height_mm",
    "surface_fall_rate_mm_s",
    "time_to_empty_s",
    "tip_depth_setpoint",
    "ClipReport",
    "SuctionPlan",
    "plan_suction",
    "CoveragePath",
    "coverage_fraction",
    "plan_coverage",
    "Polygon",
    "Seed",
    "select_region",
    "METHODS",
    "SegmentParams",
    "iou",
    "segment_blood",
    "PoolState",
    "make_pool",
    "pool_from_image_mask",
    "render_top_view",
    "step_pool",
    "SimResult",
    "simulate_suction",
]
