"""Pool model, renderer and a full pure simulated suction run."""

import numpy as np
import pytest

from vertip.core.errors import InvalidInputError
from vertip.core.suction import homography_from_pose, plan_suction, top_view_pose
from vertip.core.suction.pool import make_pool, pool_from_image_mask, render_top_view, step_pool
from vertip.core.suction.scenes import make_scene, tissue_background
from vertip.core.suction.sim import simulate_suction
from vertip.core.types import D435_640x480

Z = 170.0


def _hom():
    r, t = top_view_pose(120.0, Z)
    return homography_from_pose(D435_640x480, r, t, Z)


def _square_pool(**kw):
    basin = np.zeros((60, 60), bool)
    basin[10:50, 10:50] = True  # 20 x 20 mm at 0.5 mm cells
    return make_pool(basin, origin_mm=(-15.0, -15.0), cell_mm=0.5, initial_height_mm=3.0, **kw)


def test_relaxation_conserves_volume_without_suction():
    p = _square_pool()
    v0 = p.volume_mm3
    assert v0 == pytest.approx(400 * 3.0)
    for _ in range(20):
        p = step_pool(p, tip_mm=np.array([0.0, 0.0, Z - 2.0]), dt_s=0.05, work_plane_z_mm=Z, suction_on=False)
    assert p.volume_mm3 == pytest.approx(v0) and p.removed_mm3 == 0.0


def test_immersed_tip_removes_the_pump_flow():
    p = _square_pool()
    p1 = step_pool(p, tip_mm=np.array([0.0, 0.0, Z - 2.0]), dt_s=0.1, work_plane_z_mm=Z, flow_ml_min=60.0)
    assert p1.removed_mm3 == pytest.approx(100.0)  # 60 mL/min = 1000 mm^3/s
    assert p.volume_mm3 - p1.volume_mm3 == pytest.approx(100.0)
    assert p1.last_immersion_mm == pytest.approx(1.0, abs=0.05) and p1.time_immersed_s == pytest.approx(0.1)


def test_tip_above_the_surface_removes_nothing():
    p = _square_pool()
    p1 = step_pool(p, tip_mm=np.array([0.0, 0.0, Z - 5.0]), dt_s=0.1, work_plane_z_mm=Z)
    assert p1.removed_mm3 == 0.0 and p1.last_immersion_mm < 0
    p2 = step_pool(p, tip_mm=np.array([100.0, 0.0, Z - 2.0]), dt_s=0.1, work_plane_z_mm=Z)
    assert p2.removed_mm3 == 0.0


def test_bowl_floor_levels_to_a_flat_surface():
    basin = np.ones((40, 40), bool)
    yy, xx = np.mgrid[0:40, 0:40]
    floor = 0.02 * np.hypot(xx - 20, yy - 20)
    p = make_pool(basin, origin_mm=(-10, -10), cell_mm=0.5, initial_height_mm=0.5, floor_mm=floor)
    for _ in range(30):
        p = step_pool(p, tip_mm=np.array([0.0, 0.0, Z]), dt_s=0.05, work_plane_z_mm=Z, suction_on=False)
    wet = p.depth_mm > 1e-6
    surface = (p.floor_mm + p.depth_mm)[wet]
    assert surface.max() - surface.min() < 1e-3 and not wet.all()


def test_bad_pool_inputs():
    with pytest.raises(InvalidInputError):
        make_pool(np.zeros((5, 5), bool), origin_mm=(0, 0), cell_mm=0.5, initial_height_mm=1.0)
    with pytest.raises(InvalidInputError):
        step_pool(_square_pool(), tip_mm=np.array([np.nan, 0, 0]), dt_s=0.1, work_plane_z_mm=Z)
    with pytest.raises(InvalidInputError):
        step_pool(_square_pool(), tip_mm=np.zeros(3), dt_s=0.0, work_plane_z_mm=Z)


def test_full_simulated_suction_run_drains_the_pool():
    sc = make_scene(6)
    hom = _hom()
    plan = plan_suction(sc.image_rgb, homography=hom, initial_height_mm=3.0)
    pool = pool_from_image_mask(sc.mask_gt, hom, initial_height_mm=3.0)
    res = simulate_suction(plan, pool, dt_s=0.05)
    assert res.fraction_removed >= 0.95
    assert res.fraction_in_band >= 0.95
    assert res.volume_mm3[-1] < 0.05 * pool.initial_volume_mm3
    assert np.all(np.diff(res.volume_mm3) <= 1e-9)  # liquid only ever leaves


def test_render_top_view_shows_the_pool_shrink():
    sc = make_scene(6)
    hom = _hom()
    pool = pool_from_image_mask(sc.mask_gt, hom, initial_height_mm=3.0, basin_mm=1.5)
    bg = tissue_background(1)
    before = render_top_view(pool, hom, background=bg)
    assert before.shape == (480, 640, 3) and before.dtype == np.uint8

    def red(im):
        return ((im[:, :, 0].astype(int) - im[:, :, 1]) > 90).sum()

    assert red(before) > 0.5 * sc.mask_gt.sum()
    p = pool
    c = np.mean(np.argwhere(p.depth_mm > 0), axis=0)[::-1] * p.cell_mm + p.origin_mm
    for _ in range(20):
        p = step_pool(p, tip_mm=np.array([c[0], c[1], Z - 0.6]), dt_s=0.05, work_plane_z_mm=Z)
    after = render_top_view(p, hom, background=bg, tip_mm=np.array([c[0], c[1], Z]))
    assert red(after) < red(before)
    with pytest.raises(InvalidInputError):
        render_top_view(pool, hom, background=np.zeros((10, 10, 3), np.uint8))
