"""The tracking bench's plant-axis targets, read off synthetic rows."""

from vertip.server.commands.bench_tracking_targets import identification_errors, plant_targets


def _row(plant, traj, mode, law, mm, deg, dur=20.0):
    gt = None if mm is None else {"norm_mm": mm, "theta_deg": deg}
    return {"plant": plant, "trajectory": traj, "duration_s": dur, "mode": mode, "law": law, "ground_truth": gt}


def _rows(closed):
    out = []
    for plant, traj, mm, deg in closed:
        out.append(_row(plant, traj, "open", "open", 6.0, 4.0))
        out.append(_row(plant, traj, "closed", "improved", mm, deg))
        out.append(_row(plant, traj, "closed", "paper", 9.0, 9.0))  # another law: never counted
    return out


def test_every_target_met():
    rows = _rows([("paper", "oval", 0.5, 0.6), ("cosserat", "oval", 0.9, 0.9)])
    rows += _rows([(f"random:{i}", "oval", 0.7, 0.7) for i in range(1, 21)])
    t = plant_targets(rows, "improved")
    assert t["paper_cosserat_every_row_le_1mm_1deg"] is True
    assert t["random_rows_le_1mm_1deg"] == "20/20"
    assert t["random_ge_95pct_le_1mm_1deg"] is True and t["random_none_above_2mm_2deg"] is True
    assert t["closed_3x_better_every_row"] is True and abs(t["min_open_over_closed"] - 6.0 / 0.9) < 1e-9


def test_each_target_fails_on_its_own_row():
    base = [(f"random:{i}", "oval", 0.7, 0.7) for i in range(1, 21)]
    t = plant_targets(_rows([("cosserat", "star", 0.97, 1.02)] + base), "improved")
    assert t["paper_cosserat_every_row_le_1mm_1deg"] is False  # a degree over on Theta alone
    # one randomised row in 20 over 1 mm is the 5 % allowed; two are not; one above 2 deg fails
    one = base[:-1] + [("random:20", "oval", 1.5, 0.7)]
    assert plant_targets(_rows(one), "improved")["random_ge_95pct_le_1mm_1deg"] is True
    two = base[:-2] + [("random:19", "oval", 1.5, 0.7), ("random:20", "oval", 1.5, 0.7)]
    assert plant_targets(_rows(two), "improved")["random_ge_95pct_le_1mm_1deg"] is False
    far = base[:-1] + [("random:20", "oval", 0.7, 2.5)]
    assert plant_targets(_rows(far), "improved")["random_none_above_2mm_2deg"] is False
    weak = base[:-1] + [("random:20", "oval", 2.5, 0.7)]  # open 6.0 mm: only 2.4x better
    assert plant_targets(_rows(weak), "improved")["closed_3x_better_every_row"] is False


def test_a_failed_row_fails_the_exact_target():
    t = plant_targets(_rows([("paper", "oval", 0.5, 0.5), ("paper", "star", None, None)]), "improved")
    assert t["failed_rows"] == ["paper star@20"]
    assert t["paper_cosserat_every_row_le_1mm_1deg"] is False
    assert t["closed_3x_better_every_row"] is False


def test_identification_errors_against_the_truth():
    keys = ("lag_s", "hysteresis_mm", "slack_mm", "radius_scale", "coupling", "gravity_rad", "curvature_skew")
    true = {k: 0.1 for k in keys} | {"length_delta_mm": [1.0, 2.0], "slide_offset_mm": -1.0}
    cal = {k: 0.1 for k in keys} | {"lag_s": 0.13, "length_delta_mm": [-0.5, 2.25], "slide_offset_mm": 0.4}
    e = identification_errors(
        {"random:1": {"identified": cal, "true": true}, "cosserat": {"identified": cal, "true": {}}}
    )
    assert set(e) == {"random:1"}  # the rod's truth has other names: not compared
    assert abs(e["random:1"]["lag_s"] - 0.03) < 1e-12 and e["random:1"]["radius_scale"] == 0.0
    assert abs(e["random:1"]["base_mm"] - (-0.1)) < 1e-12  # (-0.5 + 0.4) - (1.0 - 1.0)
    assert abs(e["random:1"]["length_delta_2_mm"] - 0.25) < 1e-12
