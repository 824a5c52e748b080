"""The run summary and the re-plan cue (core/suction/summary.py, core/suction/cue.py), on numbers."""

from types import SimpleNamespace

import numpy as np
import pytest

from vertip.core.errors import InvalidInputError
from vertip.core.suction.cue import replan_cue
from vertip.core.suction.summary import SuctionSample, summarize

ZP = 100.0  # tissue z (RCM, +z toward the tissue)


def test_summary_of_a_draining_run():
    # 400 mm² pool, 3 mm high; drains linearly over 10 s; samples every 0.5 s; pump on throughout
    s = []
    for k in range(21):
        t = 0.5 * k
        f = min(1.0, t / 10.0)
        area = max(1.0, 400.0 * (1 - f))
        # tip 1 mm under the estimated surface for the first 6 s, then lifted 1 mm above it
        h = min(3.0, 400.0 * 3.0 * (1 - f) / area)
        tip = ZP - h + (1.0 if t < 6.0 else -1.0)
        s.append(SuctionSample(t_s=t, area_mm2=area, fraction_removed=f, tip_z_mm=tip, pump_on=True))
    r = summarize(
        s, status="done", reason="region clear", time_s=10.0, flow_ml_min=6.0, initial_height_mm=3.0, work_plane_z_mm=ZP
    )
    assert r.removed_fraction == 1.0 and r.time_to_clear_s == pytest.approx(10.0)  # 0.98 first reached at 9.8->10.0
    assert r.removed_volume_ml == pytest.approx(1.2)  # 400 mm² x 3 mm
    assert r.pump_on_s == pytest.approx(10.0) and r.aspirated_ml == pytest.approx(1.0)  # 6 mL/min x 10 s
    assert r.immersion_fraction == pytest.approx(12 / 21)  # t = 0..5.5 s immersed
    assert r.air_exposure_s == pytest.approx(4.0)  # t = 6..9.5 s above the surface (the last sample has no dt)
    d = r.to_dict()
    assert d["immersion_is_estimate"] is True and len(d["removed_over_time"]) == 21


def test_pump_off_time_is_not_immersion_or_air_and_no_samples_is_no_numbers():
    s = [
        SuctionSample(t_s=t, area_mm2=100.0, fraction_removed=0.0, tip_z_mm=ZP - 10, pump_on=False)
        for t in (0.0, 1.0, 2.0)
    ]
    r = summarize(
        s, status="aborted", reason="operator", time_s=2.0, flow_ml_min=80.0, initial_height_mm=3.0, work_plane_z_mm=ZP
    )
    assert r.pump_on_s == 0.0 and r.air_exposure_s == 0.0 and r.immersion_fraction is None
    r = summarize(
        [], status="aborted", reason="", time_s=0.0, flow_ml_min=80.0, initial_height_mm=3.0, work_plane_z_mm=ZP
    )
    assert r.removed_fraction is None and r.time_to_clear_s is None and r.samples == 0
    with pytest.raises(InvalidInputError):
        summarize([], status="x", reason="", time_s=float("nan"), flow_ml_min=1, initial_height_mm=1, work_plane_z_mm=0)


def _m(mask, outside=0.0, area=100.0, remaining=0.5):
    return SimpleNamespace(mask=mask, outside_roi_mm2=outside, area_mm2=area, remaining_fraction=remaining)


def test_replan_cue_seeds_inside_the_largest_patch():
    mask = np.zeros((240, 320), bool)
    mask[100:140, 200:260] = True  # the big patch (full-frame centre ~ (459, 239) at scale 0.5)
    mask[10:14, 10:14] = True
    c = replan_cue(_m(mask, outside=50.0), run_ended=False, frame_size=(640, 480), scale=0.5)
    assert c["reason_kind"] == "outside"
    u, v = c["seed_px"]
    assert 400 <= u <= 520 and 200 <= v <= 280
    assert replan_cue(_m(mask, outside=5.0), run_ended=False, frame_size=(640, 480), scale=0.5) is None
    left = replan_cue(_m(mask, outside=5.0), run_ended=True, frame_size=(640, 480), scale=0.5)
    assert left["reason_kind"] == "left"
    assert replan_cue(_m(mask, outside=5.0, remaining=0.01), run_ended=True, frame_size=(640, 480), scale=0.5) is None
    assert (
        replan_cue(_m(np.zeros((240, 320), bool), outside=50.0), run_ended=True, frame_size=(640, 480), scale=0.5)
        is None
    )
