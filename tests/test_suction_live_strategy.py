"""The live drain strategy as one object (core/suction/live_strategy.py), on a small synthetic field:
its target is in the measured blood, at the pool's lowest point and under the level; the pump
runs only with the tip on that target, never while it is lifted or still travelling."""

import numpy as np
import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import InvalidInputError
from vertip.core.suction import PlaneHomography
from vertip.core.suction.field import Source, fill_basin, make_field
from vertip.core.suction.field_scenes import FieldRenderer
from vertip.core.suction.live_config import LiveConfig
from vertip.core.suction.live_masks import TissueMap, blood_within
from vertip.core.suction.live_strategy import LiveStrategy
from vertip.core.suction.monitor import BloodMonitor

Z = DEFAULT_GEOMETRY.work_plane_z_mm
S = 0.25
HOM = PlaneHomography(np.array([[S, 0, -159.5 * S], [0, S, -119.5 * S], [0, 0, 1.0]]))  # 320x240: 80 x 60 mm
SIZE = (320, 240)


def bowl_field(volume_mm3: float = 2000.0, sources=()):
    """A 60 x 50 mm bowl (a paraboloid), lowest at (5, -3) mm, filled from there with ``volume_mm3``."""
    xs = -30.0 + np.arange(60) + 0.5
    ys = -25.0 + np.arange(50) + 0.5
    floor = 0.01 * ((xs[None, :] - 5.0) ** 2 + 1.5 * (ys[:, None] + 3.0) ** 2)  # 4 mm deep at 2 mL
    depth = fill_basin(floor, (22, 35), volume_mm3, 1.0)
    return make_field(floor, depth, origin_mm=(-30.0, -25.0), cell_mm=1.0, sources=tuple(sources))


def strategy_on(field, **cfg):
    mon = BloodMonitor(HOM, frame_size=SIZE)
    tmap = TissueMap(field.floor_mm, field.origin_mm, field.cell_mm)
    s = LiveStrategy(HOM, work_plane_z_mm=Z, tissue=tmap, config=LiveConfig(**cfg), monitor=mon)
    rgb = FieldRenderer(field, HOM, SIZE).render(field.depth_mm, None)
    return s, mon, rgb


def test_the_target_is_the_pools_lowest_point_in_the_measured_blood_and_under_its_level():
    field = bowl_field()
    s, mon, rgb = strategy_on(field)
    m = mon.update(rgb, 0.0)
    s.observe(m, rgb, 0.0, None)
    assert [e["kind"] for e in s.events] == ["plan", "drain"]
    tip = np.array([-20.0, 15.0, Z - 20.0])  # lifted, far off
    cmd = s.command(0.05, tip, 0.05)
    s.advance(0.05, cmd.pump_on)
    assert s.track is not None
    xy = s.track.xy
    assert np.hypot(xy[0] - 5.0, xy[1] + 3.0) < 2.5  # the bowl's lowest point
    assert blood_within(m.mask, mon, xy, 1.0)
    # at the target: the commanded opening is under the estimated level and above the tissue
    at = np.r_[xy, Z]
    cmd = s.command(0.1, at, 0.05)
    z = float(cmd.target_mm[2])
    level = s.surf.now()
    floor = field.sample(field.floor_mm, xy)
    assert level is not None and Z - level < z < Z - floor  # +z toward the tissue
    assert z <= Z - floor - 0.5 + 1e-6  # the floor margin kept (the tissue under the opening)
    assert z == pytest.approx(min(Z - level + 1.0 + 2.0, z), abs=1e-9)  # depth + drawdown under it, or the floor


def test_the_pump_runs_only_with_the_tip_on_its_target_never_lifted_or_travelling():
    field = bowl_field()
    s, mon, rgb = strategy_on(field)
    s.observe(mon.update(rgb, 0.0), rgb, 0.0, None)
    xy = s.track.xy
    far = s.command(0.05, np.r_[xy + [6.0, 0.0], Z - 1.0], 0.05)  # 6 mm off in x
    assert not far.pump_on
    assert far.target_mm[2] < Z - s.lift_elev + 1e-6  # travelling: at the travel height, over the blood
    there = s.command(0.07, np.r_[xy + [6.0, 0.0], far.target_mm[2]], 0.05)  # at that height, still 6 mm off
    assert not there.pump_on
    z_in = float(s.command(0.1, np.r_[xy, Z], 0.05).target_mm[2])
    lifted = s.command(0.15, np.r_[xy, z_in - 3.0], 0.05)  # over the target, 3 mm too high: it would suck air
    assert not lifted.pump_on
    on = s.command(0.2, np.r_[xy, z_in], 0.05)
    assert on.pump_on and on.target_mm[2] == pytest.approx(z_in, abs=1e-6)


def test_the_field_measured_clear_ends_it_and_bad_inputs_are_refused():
    field = bowl_field()
    s, mon, rgb = strategy_on(field, continuous=False)
    dry = FieldRenderer(field, HOM, SIZE).render(np.zeros_like(field.depth_mm), None)
    mon.update(rgb, 0.0)  # the reference
    s.observe(mon.update(dry, 0.4), dry, 0.4, np.array([5.0, -3.0, Z - 5.0]))
    assert s.cleared and s.done and s.events[-1]["kind"] == "clear"
    assert not s.command(0.45, np.array([5.0, -3.0, Z - 5.0]), 0.05).pump_on
    with pytest.raises(InvalidInputError):
        TissueMap(np.zeros((1, 5)), (0.0, 0.0), 1.0)
    with pytest.raises(InvalidInputError):  # a measurement from a monitor of another size
        other = BloodMonitor(HOM, frame_size=(640, 480))
        big = FieldRenderer(field, HOM, (640, 480)).render(field.depth_mm, None)
        s.observe(other.update(big, 1.0), big, 1.0, None)


def test_before_the_first_frame_it_holds_the_tip_with_the_pump_off():
    """Before any frame the strategy has nothing to go to (a bleeding field or not)."""
    field = bowl_field(sources=(Source(0.0, 0.0, 10.0),))
    s, _, _ = strategy_on(field)
    tip = np.array([1.0, 2.0, Z - 10.0])
    cmd = s.command(0.0, tip, 0.05)
    assert not cmd.pump_on and np.allclose(cmd.target_mm, tip)


def test_once_clear_a_film_gathering_again_is_not_bleeding_again_deep_blood_is():
    """Cleared in continuous mode: a film (seen, not deep) does not restart the drain (on the
    console it flapped clear <-> drain hundreds of times on one); deep blood does."""
    field = bowl_field()
    s, mon, rgb = strategy_on(field, continuous=True)
    rnd = FieldRenderer(field, HOM, SIZE)
    mon.update(rgb, 0.0)  # the reference
    dry = rnd.render(np.zeros_like(field.depth_mm), None)
    s.observe(mon.update(dry, 0.4), dry, 0.4, None)
    assert s.cleared and not s.done
    film = rnd.render(np.where(field.depth_mm > 0, 0.15, 0.0), None)
    m = mon.update(film, 0.8)
    assert m.area_mm2 > 100.0 and float(mon.px_area_mm2[m.opaque].sum()) < 20.0  # seen, not deep
    s.observe(m, film, 0.8, None)
    assert s.cleared and s.events[-1]["kind"] == "clear"
    s.observe(mon.update(rgb, 1.2), rgb, 1.2, None)
    assert not s.cleared and s.events[-1]["kind"] == "drain" and "bleeding again" in s.events[-1]["message"]


def test_cleared_it_holds_where_its_last_target_was_at_a_height_over_the_tissue_there():
    """Cleared (continuous): the target stays at the last target's (x, y) however the measured tip
    wanders (it followed the tip: the tracking error walked it into the container's wall on the
    console), lifted to the travel height over the tissue there (not the field's highest tissue,
    the wall: out of the rig's reach)."""
    field = bowl_field()
    s, mon, rgb = strategy_on(field, continuous=True)
    s.observe(mon.update(rgb, 0.0), rgb, 0.0, None)
    xy = s.track.xy.copy()
    s.command(0.05, np.r_[xy, Z - 5.0], 0.05)  # on its target
    dry = FieldRenderer(field, HOM, SIZE).render(np.zeros_like(field.depth_mm), None)
    s.observe(mon.update(dry, 0.4), dry, 0.4, np.r_[xy, Z - 5.0])
    assert s.cleared and not s.done
    here = max(field.floor_mm[s.foot_cells(xy)].max(), 0.0)
    for k, off in enumerate(([0.0, 0.0], [1.5, 0.0], [3.0, 1.0], [4.5, 2.0])):  # the tip drifts off
        cmd = s.command(0.45 + 0.05 * k, np.r_[xy + off, Z - 5.0], 0.05)
        assert not cmd.pump_on
        assert np.allclose(cmd.target_mm[:2], xy), (off, cmd.target_mm)
        assert Z - here - 1.0 > cmd.target_mm[2] >= Z - max(s.lift_elev, here + 1.5) - 1e-6, cmd.target_mm


def test_on_a_slope_the_floor_margin_holds_over_the_opening_widened_by_the_tips_xy_error():
    """A tip that stands xy_error_mm beside its target over a slope meets the higher tissue there:
    the floor is the highest tissue under the opening widened by that error, less the margin."""
    field = bowl_field()
    s, mon, rgb = strategy_on(field, xy_error_mm=1.0, floor_margin_mm=1.0)
    s.observe(mon.update(rgb, 0.0), rgb, 0.0, None)
    from vertip.core.suction.live_targets import Dwell

    xy = np.array([25.0, -3.0])  # on the bowl's side: 0.4 mm rise per mm in x
    s.track = Dwell(xy, s.t)
    cmd = s.command(0.05, np.r_[xy, Z - 10.0], 0.05)
    xs, ys = field.cell_centres_mm()
    near = np.hypot(xs[None, :] - xy[0], ys[:, None] - xy[1]) <= 0.5 * s.cfg.footprint_mm + 1.0
    assert cmd.target_mm[2] <= Z - float(field.floor_mm[near].max()) - 1.0 + 1e-6, cmd.target_mm
