"""Liquid-level following arithmetic."""

import math

import pytest
from hypothesis import given, strategies as st

from vertip.core.errors import InvalidInputError
from vertip.core.suction import liquid_height_mm, surface_fall_rate_mm_s, time_to_empty_s, tip_depth_setpoint


def test_surface_falls_at_flow_over_area():
    # 80 mL/min = 1333.3 mm^3/s over 1000 mm^2 -> 1.333 mm/s
    assert math.isclose(surface_fall_rate_mm_s(1000.0, 80.0), 80_000 / 60 / 1000)
    assert math.isclose(time_to_empty_s(1000.0, 4.0, 80.0), 4.0 / (80_000 / 60 / 1000))
    assert math.isclose(liquid_height_mm(4.0, 1000.0, 1.5, 80.0), 4.0 - 2.0)
    assert liquid_height_mm(4.0, 1000.0, 100.0, 80.0) == 0.0


@given(h0=st.floats(0.5, 10), area=st.floats(50, 5000), t=st.floats(0, 60), q=st.floats(5, 200))
def test_setpoint_keeps_depth_or_floor_margin(h0, area, t, q):
    sp = tip_depth_setpoint(
        work_plane_z_mm=170.0,
        initial_height_mm=h0,
        area_mm2=area,
        elapsed_s=t,
        flow_ml_min=q,
        depth_mm=1.0,
        floor_margin_mm=0.5,
    )
    assert sp.tip_z_mm <= 170.0 - 0.5 + 1e-12  # never closer than the margin to tissue
    assert math.isclose(sp.surface_z_mm, 170.0 - sp.liquid_height_mm)
    if sp.floor_limited:
        assert math.isclose(sp.tip_z_mm, 169.5) and sp.liquid_height_mm < 1.5 + 1e-9
    else:
        assert math.isclose(sp.immersion_mm, 1.0, abs_tol=1e-9)


def test_setpoint_at_start_and_when_empty():
    sp = tip_depth_setpoint(work_plane_z_mm=170.0, initial_height_mm=3.0, area_mm2=1000.0, elapsed_s=0.0)
    assert math.isclose(sp.tip_z_mm, 168.0) and not sp.floor_limited
    sp = tip_depth_setpoint(work_plane_z_mm=170.0, initial_height_mm=3.0, area_mm2=1000.0, elapsed_s=10.0)
    assert sp.floor_limited and sp.tip_z_mm == 169.5 and sp.liquid_height_mm == 0.0


@pytest.mark.parametrize(
    "kw",
    [
        dict(area_mm2=0.0),
        dict(area_mm2=-5.0),
        dict(flow_ml_min=0.0),
        dict(elapsed_s=-1.0),
        dict(initial_height_mm=float("nan")),
        dict(work_plane_z_mm=float("inf")),
    ],
)
def test_bad_level_inputs_raise(kw):
    args = dict(work_plane_z_mm=170.0, initial_height_mm=3.0, area_mm2=1000.0, elapsed_s=1.0)
    args.update(kw)
    with pytest.raises(InvalidInputError):
        tip_depth_setpoint(**args)
