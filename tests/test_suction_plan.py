"""plan_suction end to end: robot coordinates, reach clipping, calibration gate, downscaling, regions."""

import cv2
import numpy as np
import pytest

from vertip.core.config import RobotGeometry
from vertip.core.errors import InvalidInputError, UnreachableError
from vertip.core.ik import plane_reach_mm
from vertip.core.suction import (
    CalibrationRequiredError,
    Polygon,
    Seed,
    homography_from_pose,
    plan_suction,
    top_view_pose,
)
from vertip.core.suction.scenes import make_scene
from vertip.core.types import D435_640x480, Intrinsics

GEOM = RobotGeometry()
RHO_MAX = plane_reach_mm(GEOM, GEOM.work_plane_z_mm).rho_max_mm


def _hom(centre=(0.0, 0.0), k=D435_640x480):
    r, t = top_view_pose(120.0, GEOM.work_plane_z_mm, centre_mm=centre)
    return homography_from_pose(k, r, t, GEOM.work_plane_z_mm)


def _disks(centres, radius=40, size=(640, 480)):
    img = np.full((size[1], size[0], 3), (205, 125, 110), np.uint8)
    for c in centres:
        cv2.circle(img, c, radius, (130, 18, 20), -1)
    return img


def test_plan_on_a_scene_covers_and_stays_in_reach():
    sc = make_scene(4)
    hom = _hom()
    plan = plan_suction(sc.image_rgb, homography=hom)
    xyz = plan.robot_path_mm()
    assert xyz.shape[1] == 3 and np.allclose(xyz[:, 2], GEOM.work_plane_z_mm)
    assert np.all(np.hypot(xyz[:, 0], xyz[:, 1]) <= RHO_MAX + 1e-9)
    assert plan.coverage >= 0.98 and plan.reachable_fraction == 1.0
    assert plan.row_spacing_mm == pytest.approx(GEOM.suction_channel_mm / np.sqrt(2))
    assert plan.max_excursion_mm <= plan.footprint_mm / 2 + 0.2
    assert np.all(np.diff(plan.path_t_s) >= 0) and plan.path_length_mm > 0
    assert np.all(plan.tip_z_setpoint_mm <= GEOM.work_plane_z_mm - 0.5 + 1e-9)
    # the pixel path maps onto the mm path through the homography
    assert np.allclose(hom.to_plane(plan.path_px), xyz[:, :2], atol=1e-6)
    assert plan.path_rcm_mm.flags.writeable is False
    d = plan.to_dict()
    assert d["calibrated"] and len(d["path_px"]) == len(plan.path_px) and "mask" not in d


def test_without_calibration_robot_coordinates_are_refused():
    img = _disks([(320, 240)])
    with pytest.raises(CalibrationRequiredError, match="calibration"):
        plan_suction(img)
    preview = plan_suction(img, allow_uncalibrated=True, grid=(20, 20))
    assert not preview.calibrated and preview.path_rcm_mm is None and len(preview.path_px) > 10
    assert preview.coverage >= 0.98
    with pytest.raises(CalibrationRequiredError):
        preview.robot_path_mm()


def test_region_partly_out_of_reach_is_clipped_and_reported():
    # Camera centred 55 mm off the RCM axis: the right-hand pool is beyond the reachable disk.
    hom = _hom(centre=(55.0, 0.0))
    img = _disks([(200, 240), (560, 240)], radius=50)
    plan = plan_suction(img, homography=hom)
    assert 0.0 < plan.clipped.fraction < 0.6 and plan.clipped.area_mm2 > 0
    assert plan.clipped.centroid_mm[0] > RHO_MAX - 10 and plan.clipped.centroid_px[0] > 450
    assert plan.clipped.max_radius_mm > RHO_MAX
    assert any("out of reach" in w for w in plan.warnings)
    xyz = plan.robot_path_mm()
    assert np.all(np.hypot(xyz[:, 0], xyz[:, 1]) <= RHO_MAX + 1e-9)
    assert plan.reachable_fraction == pytest.approx(1.0 - plan.clipped.fraction)


def test_region_entirely_out_of_reach_raises_unreachable():
    hom = _hom(centre=(150.0, 0.0))
    with pytest.raises(UnreachableError, match="reachable annulus"):
        plan_suction(_disks([(320, 240)]), homography=hom)


def test_seed_polygon_mask_and_union_regions():
    hom = _hom()
    img = _disks([(160, 240), (480, 240)], radius=50)
    one = plan_suction(img, homography=hom, region=Seed(160, 240))
    assert one.mask[240, 160] and not one.mask[240, 480]
    both = plan_suction(img, homography=hom, region=[Seed(160, 240), Seed(480, 240)])
    assert (both.piece == -1).sum() >= 1 and both.region_area_mm2 == pytest.approx(2 * one.region_area_mm2, rel=0.05)
    half = plan_suction(img, homography=hom, region=Polygon(((100, 150), (160, 150), (160, 330), (100, 330))))
    assert half.region_area_mm2 < 0.6 * one.region_area_mm2
    m = np.zeros(img.shape[:2], bool)
    m[200:280, 300:340] = True
    direct = plan_suction(img, homography=hom, region=m)  # a mask region skips segmentation
    assert direct.region_area_px == m.sum()
    with pytest.raises(InvalidInputError, match="background"):
        plan_suction(img, homography=hom, region=Seed(320, 20))
    with pytest.raises(InvalidInputError, match="self-intersecting"):
        plan_suction(img, homography=hom, region=Polygon(((10, 10), (300, 300), (300, 10), (10, 300))))


def test_no_blood_in_the_image():
    img = np.full((240, 320, 3), (205, 125, 110), np.uint8)
    with pytest.raises(InvalidInputError, match="no blood"):
        plan_suction(img, homography=_hom(k=Intrinsics(320, 240, 307.5, 307.5, 160, 120)))


def test_large_image_is_planned_on_a_downscaled_copy():
    k = Intrinsics(width=1920, height=1440, fx=1845.0, fy=1845.0, cx=960.0, cy=720.0)
    img = cv2.resize(_disks([(320, 240)], radius=60), (1920, 1440), interpolation=cv2.INTER_NEAREST)
    plan = plan_suction(img, homography=_hom(k=k), max_pixels=200_000, region=Seed(960, 720))
    assert plan.work_scale < 0.5 and plan.mask.shape == (1440, 1920)
    assert any("downscaled" in w for w in plan.warnings)
    # the path, in original pixels, lies on the pool
    inside = plan.mask[
        np.clip(np.round(plan.path_px[:, 1]).astype(int), 0, 1439),
        np.clip(np.round(plan.path_px[:, 0]).astype(int), 0, 1919),
    ]
    assert inside.mean() > 0.9


def test_bad_parameters():
    img = _disks([(320, 240)])
    with pytest.raises(InvalidInputError, match="footprint"):
        plan_suction(img, homography=_hom(), footprint_mm=0.0)
    with pytest.raises(InvalidInputError, match="flow"):
        plan_suction(img, homography=_hom(), flow_ml_min=-1.0)
    with pytest.raises(InvalidInputError, match="PlaneHomography"):
        plan_suction(img, homography=np.eye(3))
    with pytest.raises(InvalidInputError):
        plan_suction(np.zeros((10, 10), np.uint8), homography=_hom())
