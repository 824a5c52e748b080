"""The simulated surgical field, the blood monitor on its rendered frames, and live suction on it."""

import numpy as np
import pytest

from vertip.core.errors import InvalidInputError
from vertip.core.suction import PlaneHomography
from vertip.core.suction.field import Source, fill_basin, highest_tissue_mm, make_field, step_field
from vertip.core.suction.field_scenes import SCENES, FieldRenderer, make_field_scene
from vertip.core.suction.monitor import BloodMonitor

S = 0.25
HOM = PlaneHomography(np.array([[S, 0, -319.5 * S], [0, S, -239.5 * S], [0, 0, 1.0]]))
Z = 170.0


def _bowl(n=30):
    y, x = np.mgrid[0:n, 0:n] - n / 2 + 0.5
    return 0.02 * (x**2 + y**2)


def test_volume_is_conserved_with_inflow_spreading_and_suction():
    floor = _bowl()
    depth = fill_basin(floor, (15, 15), 800.0, 1.0)
    f = make_field(floor, depth, origin_mm=(0, 0), cell_mm=1.0, sources=(Source(8.0, 8.0, 20.0),))
    for k in range(40):
        f = step_field(f, dt_s=0.05, tip_mm=np.array([15.0, 15.0, Z - 0.5]), pump_on=k % 2 == 0, work_plane_z_mm=Z)
    assert f.inflow_mm3 == pytest.approx(20 * 1000 / 60 * 2.0, rel=1e-6)
    assert f.volume_mm3 + f.removed_mm3 == pytest.approx(f.initial_mm3 + f.inflow_mm3, rel=1e-9)
    assert f.removed_mm3 > 0 and f.depth_mm.min() >= 0


def test_liquid_runs_downhill_and_levels_without_a_checkerboard():
    floor = _bowl()
    depth = np.zeros_like(floor)
    depth[3:6, 3:6] = 3.0  # a puddle up the bowl's wall
    f = make_field(floor, depth, origin_mm=(0, 0), cell_mm=1.0)
    for _ in range(60):
        f = step_field(f, dt_s=0.05)
    y, x = np.mgrid[0:30, 0:30] - 14.5

    def dist(d):
        return float((np.hypot(x, y) * d).sum() / d.sum())  # mass-weighted distance from the bottom

    assert dist(f.depth_mm) < 0.6 * dist(depth)  # it ran down toward the bottom
    assert f.depth_mm.max() < 3.0  # explicit scheme stays stable (an instability grows spikes)


def test_pulsatile_source_and_tip_in_air_removes_nothing():
    src = Source(0.0, 0.0, 12.0, pulse_hz=1.0, pulse_amplitude=1.0)
    q = [src.rate_mm3_s(t) for t in np.linspace(0, 1, 101)]
    assert max(q) == pytest.approx(2 * 200.0, rel=1e-3) and min(q) == pytest.approx(0.0, abs=1e-9)
    floor = _bowl()
    f = make_field(floor, fill_basin(floor, (15, 15), 500.0, 1.0), origin_mm=(0, 0), cell_mm=1.0)
    high = step_field(f, dt_s=0.1, tip_mm=np.array([15.0, 15.0, Z - 10.0]), pump_on=True, work_plane_z_mm=Z)
    assert high.removed_mm3 == 0.0 and high.last_immersion_mm < 0
    low = step_field(f, dt_s=0.1, tip_mm=np.array([15.0, 15.0, Z - 0.5]), pump_on=True, work_plane_z_mm=Z)
    assert low.removed_mm3 == pytest.approx(80 * 1000 / 60 * 0.1, rel=1e-6) and low.last_clearance_mm > 0
    with pytest.raises(InvalidInputError):
        make_field(floor, -np.ones_like(floor), origin_mm=(0, 0), cell_mm=1.0)


def test_named_scenes_have_the_stated_volumes():
    for name, sc in SCENES.items():
        f = make_field_scene(name)
        assert f.volume_mm3 == pytest.approx(sc.volume_ml * 1000, rel=0.02), name
    with pytest.raises(InvalidInputError, match="unknown field scene"):
        make_field_scene("nope")


def test_monitor_measures_the_rendered_blood_and_sees_a_clear_field_as_clear():
    f = make_field_scene("pool")
    r = FieldRenderer(f, HOM)
    mon = BloodMonitor(HOM)
    truth = r.truth_mask(f.depth_mm).sum() * S * S
    m0 = mon.update(r.render(f.depth_mm, None), 0.0)
    assert m0.area_mm2 == pytest.approx(truth, rel=0.12) and m0.remaining_fraction == 1.0
    tip = np.array([20.0, 12.0, Z - 3.0])  # the tube hides blood: counted from its surroundings
    m1 = mon.update(r.render(f.depth_mm, tip), 0.5, tip_mm=tip[:2])
    assert m1.occluded_mm2 > 30 and m1.area_mm2 == pytest.approx(m0.area_mm2, rel=0.06)
    m2 = mon.update(r.render(np.zeros_like(f.depth_mm), tip), 1.0, tip_mm=tip[:2])
    assert m2.area_mm2 < 5.0 and m2.remaining_fraction < 0.01
    half = np.where(np.arange(f.depth_mm.shape[1])[None, :] < f.depth_mm.shape[1] // 2 + 2, f.depth_mm, 0.0)
    m3 = mon.update(r.render(half, None), 1.5)
    assert 0.2 < m3.remaining_fraction < 0.8


def test_live_mode_drains_each_pool_from_its_lowest_point_with_the_nozzle_immersed():
    from vertip.core.suction.live import LiveConfig, run_live

    res = run_live(make_field_scene("pool"), HOM, work_plane_z_mm=Z, config=LiveConfig(mode="live", t_max_s=6.0))
    kinds = [e["kind"] for e in res.events]
    assert kinds[:2] == ["plan", "drain"] and "clear" in kinds
    assert res.path_over_blood_fraction >= 0.98 and res.coverage_fraction >= 0.98
    # 4 mL at 80 mL/min is 3 s of pumping; the last film comes in pulses (measured 5.55 s)
    assert res.time_to_clear_s is not None and res.time_to_clear_s < 6.0
    assert res.tissue_contacts == 0
    # immersion is graded on the truth: opening under the local surface and above the tissue,
    # over all pump-on time (measured 0.90)
    assert res.immersion_fraction >= 0.85 and res.air_exposure_s < 0.5


def test_immersion_is_measured_not_assumed_a_tip_at_the_level_sucks_air():
    """The nozzle draws the surface down around itself: a tip only ``depth_mm`` under the pool's
    level (no drawdown allowance) is mostly above the local surface, and immersion says so."""
    from vertip.core.suction.live import LiveConfig, run_live

    cfg = LiveConfig(mode="live", t_max_s=6.0, drawdown_mm=0.0)
    res = run_live(make_field_scene("pool"), HOM, work_plane_z_mm=Z, config=cfg)
    assert res.immersion_fraction < 0.5 and res.air_exposure_s > 1.0


def test_live_mode_takes_a_fed_pool_where_its_bleed_runs_from():
    """A pool fed by a steady 20 mL/min bleed holds its level under the dwell (the pump only keeps
    up): the live mode goes up its stream to where the blood runs from, lifted over the tissue on
    the way, with the pump on for the share of the time that held the pool (the bleed's rate)."""
    import re

    from vertip.core.suction.live import LiveConfig, run_live

    field = make_field_scene("bleed_20")
    src = field.sources[0]
    res = run_live(field, HOM, work_plane_z_mm=Z, config=LiveConfig(mode="live", t_max_s=14.0))
    ups = [e["message"] for e in res.events if "where it runs from" in e["message"]]
    assert ups, res.events
    x, y = (float(v) for v in re.search(r"runs from \(([-\d.]+), ([-\d.]+)\)", ups[0]).groups())
    assert np.hypot(x - src.x_mm, y - src.y_mm) < 5.0, ups[0]
    # measured 0.899 at 14 s, immersion 0.99 (0.857 and 0.77 pulsing by the level estimate over a
    # 2-4 mm deep fed pool, and pumping air at the drained bleed; 0.94 before a7b5c84 drew a pool
    # through the air from 8 mm away; 0.72 dwelling at the pool's low point only)
    assert res.removed_fraction >= 0.88
    assert res.tissue_contacts == 0 and res.immersion_fraction >= 0.9


def test_an_opening_on_the_tissue_is_sealed_and_one_only_touching_the_surface_skims_around_itself():
    """Scraping does not clear the field: a tip at (or pushed below) the tissue draws nothing; a tip
    whose meniscus only touches the surface skims the liquid around its opening, not the field."""
    floor = _bowl()
    f = make_field(floor, fill_basin(floor, (15, 15), 500.0, 1.0), origin_mm=(0, 0), cell_mm=1.0)
    (top,) = highest_tissue_mm(floor, (0.0, 0.0), 1.0, np.array([[15.0, 15.0]]), 3.6)
    at_tissue = Z - float(top)  # the highest tissue under the 3.6 mm opening at (15, 15)
    for z in (at_tissue, at_tissue + 2.0):  # on it, and 2 mm "into" it
        g = step_field(f, dt_s=0.1, tip_mm=np.array([15.0, 15.0, z]), pump_on=True, work_plane_z_mm=Z)
        assert g.last_clearance_mm <= 0 and g.removed_mm3 == 0.0
    ok = step_field(f, dt_s=0.1, tip_mm=np.array([15.0, 15.0, at_tissue - 0.5]), pump_on=True, work_plane_z_mm=Z)
    assert ok.removed_mm3 == pytest.approx(80 * 1000 / 60 * 0.1, rel=1e-6)
    # a level film of 0.2 mm on a flat floor (no flow): touching it (0.1 mm above its surface) the
    # opening skims the liquid around itself only; under it (0.1 mm above the tissue) it draws wide
    flat = np.zeros((30, 30))
    g = make_field(flat, np.full((30, 30), 0.2), origin_mm=(0, 0), cell_mm=1.0)
    far = (np.arange(30)[None, :] + 0.5 - 15.0) ** 2 + (np.arange(30)[:, None] + 0.5 - 15.0) ** 2 > 6.0**2
    skim = step_field(g, dt_s=0.1, tip_mm=np.array([15.0, 15.0, Z - 0.3]), pump_on=True, work_plane_z_mm=Z)
    assert skim.last_immersion_mm < 0 and skim.removed_mm3 > 0
    assert 0.2 - skim.depth_mm[far].min() < 1e-3  # nothing from beyond 6 mm
    under = step_field(g, dt_s=0.1, tip_mm=np.array([15.0, 15.0, Z - 0.1]), pump_on=True, work_plane_z_mm=Z)
    assert under.last_immersion_mm > 0 and 0.2 - under.depth_mm[far].min() > 1e-3


def test_the_paper_pass_is_graded_like_the_live_mode_its_tip_rests_on_the_tissue_it_is_sent_into():
    """The open-loop schedule over a flat plane sends the tip under the tissue where the container
    rises: the tissue stops it (a contact, timed), and the sealed opening draws nothing there."""
    from vertip.core.suction.live import LiveConfig, run_live

    res = run_live(make_field_scene("pool"), HOM, work_plane_z_mm=Z, config=LiveConfig(mode="paper", t_max_s=12.0))
    assert res.tissue_contacts >= 1 and res.tissue_contact_s > 1.0
    assert res.immersion_fraction < 0.5  # (measured 0.0: in the air or on the tissue)
    assert res.removed_fraction < 0.98  # no clearing by scraping


def test_live_mode_drains_a_basin_a_film_joins_to_an_emptied_one_from_its_own_low_point():
    """The island scene: the pool around a tissue island is two basins once the saddle between them
    drains; the film left joining them does not flow. The live mode moves to the other basin's
    lowest point instead of pulsing the pump in the air over the emptied one."""
    import re

    from vertip.core.suction.live import LiveConfig, run_live

    res = run_live(make_field_scene("island"), HOM, work_plane_z_mm=Z, config=LiveConfig(mode="live", t_max_s=20.0))
    moves = [e["message"] for e in res.events if "deep pool elsewhere" in e["message"]]
    assert moves, res.events
    x, _ = (float(v) for v in re.search(r"lowest point \(([-\d.]+), ([-\d.]+)\)", moves[0]).groups())
    assert x > 25.0  # the second basin, across the island (the first one's low point is at x ~ 8)
    # measured 0.938 removed, immersion 0.92 (never moving: 0.879, the second basin drained only
    # through the film; moving back and forth on slivers of deep blood: 0.90 removed, 0.66 immersed)
    assert res.immersion_fraction >= 0.9 and res.tissue_contacts == 0
    assert res.removed_fraction >= 0.9
