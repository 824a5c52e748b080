"""The in-blood path: the nozzle's centre stays in the region eroded by the nozzle, covers what it can reach."""

import cv2
import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.suction import homography_from_pose, plan_suction, top_view_pose
from vertip.core.suction.inblood import path_over, plan_in_blood, safe_set
from vertip.core.types import D435_640x480


def _region():
    """A blob with a tissue island and a thin vessel-like tail (narrower than the nozzle)."""
    m = np.zeros((160, 220), np.uint8)
    cv2.ellipse(m, (100, 80), (70, 50), 15, 0, 360, 1, -1)
    cv2.circle(m, (95, 78), 16, 0, -1)  # island
    cv2.line(m, (165, 80), (215, 60), 1, 4)  # tail 4 px wide
    return m.astype(bool)


def test_path_stays_inside_the_eroded_region_and_covers_the_reachable_part():
    region = _region()
    radius, cell = 6.0, 6.0 * np.sqrt(2)
    p = plan_in_blood(region, radius, cell)
    suck = p.piece >= 0
    safe = safe_set(region, radius)
    dist_out = cv2.distanceTransform((~safe).astype(np.uint8), cv2.DIST_L2, 5)
    j = np.clip(p.points[suck, 0].astype(int), 0, region.shape[1] - 1)
    i = np.clip(p.points[suck, 1].astype(int), 0, region.shape[0] - 1)
    assert dist_out[i, j].max() <= 1.5  # never more than raster rounding outside the safe set
    assert p.over_region == pytest.approx(1.0, abs=1e-9)
    assert p.coverage >= 0.98
    assert p.narrow[:, 170:].sum() > 0.8 * region[:, 170:].sum()  # the tail is reported, not visited
    assert not p.narrow[70:90, 90:100].any()  # the island is not blood: nothing to report there


def test_islands_contour_is_swept():
    region = _region()
    p = plan_in_blood(region, 6.0, 8.5)
    d = np.hypot(p.points[:, 0] - 95, p.points[:, 1] - 78)
    assert ((d > 16 + 5) & (d < 16 + 8)).sum() > 20  # the nozzle runs around the island, just clear of it


def test_the_paper_path_leaves_the_blood_where_the_in_blood_path_does_not():
    z = DEFAULT_GEOMETRY.work_plane_z_mm
    r, t = top_view_pose(120.0, z)
    hom = homography_from_pose(D435_640x480, r, t, z)
    mask = np.zeros((480, 640), np.uint8)
    cv2.ellipse(mask, (330, 250), (110, 60), 30, 0, 360, 1, -1)
    cv2.ellipse(mask, (390, 200), (50, 70), 0, 0, 360, 1, -1)
    cv2.circle(mask, (320, 250), 22, 0, -1)
    img = np.zeros((480, 640, 3), np.uint8)
    ours = plan_suction(img, region=mask.astype(bool), homography=hom)
    paper = plan_suction(img, region=mask.astype(bool), homography=hom, stay_in_blood=False)
    assert ours.path_over_blood >= 0.999 and ours.coverage >= 0.98
    assert paper.path_over_blood < 0.99
    # measured independently in the image: every sucking path point over the mask
    suck = ours.piece >= 0
    assert path_over(mask.astype(bool), ours.path_px[:] + 0.5, np.where(suck, 0, -1)) >= 0.99


def test_flow_changes_the_time_estimate_and_schedule():
    z = DEFAULT_GEOMETRY.work_plane_z_mm
    r, t = top_view_pose(120.0, z)
    hom = homography_from_pose(D435_640x480, r, t, z)
    mask = np.zeros((480, 640), bool)
    cv2.circle(mask.view(np.uint8), (320, 240), 150, 1, -1)
    img = np.zeros((480, 640, 3), np.uint8)
    fast = plan_suction(img, region=mask, homography=hom, flow_ml_min=80.0)
    slow = plan_suction(img, region=mask, homography=hom, flow_ml_min=2.0)
    assert slow.time_to_empty_s == pytest.approx(fast.time_to_empty_s * 40, rel=1e-6)  # V / Q
    assert slow.time_to_empty_s == pytest.approx(slow.region_area_mm2 * 3.0 / (2.0 * 1000 / 60), rel=1e-6)
    assert slow.estimated_time_s > 1.5 * fast.estimated_time_s  # the pool, not the path, sets the time
    assert not np.allclose(slow.tip_z_setpoint_mm[:50], fast.tip_z_setpoint_mm[:50])  # slower level fall


def test_region_narrower_than_the_nozzle_everywhere_is_refused():
    from vertip.core.errors import InvalidInputError

    z = DEFAULT_GEOMETRY.work_plane_z_mm
    r, t = top_view_pose(120.0, z)
    hom = homography_from_pose(D435_640x480, r, t, z)
    mask = np.zeros((480, 640), np.uint8)
    cv2.line(mask, (200, 240), (440, 240), 1, 3)  # a 3 px (~0.6 mm) vessel-thin streak
    with pytest.raises(InvalidInputError, match="nozzle"):
        plan_suction(np.zeros((480, 640, 3), np.uint8), region=mask.astype(bool), homography=hom)
