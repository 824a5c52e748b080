"""The robust-control targets of the tracking bench's plant axis, read off its rows.

Per plant family: the default law's ground-truth rows against 1 mm / 1 deg (every row on `paper`
and `cosserat`; on the randomised plants at least 95 % of the rows and none above 2 mm / 2 deg),
closed loop at least 3x better than open loop on every row; and the identified values of each
plant against its true ones (the randomised plants share the fit's parameter names).
"""

from __future__ import annotations

from typing import Any

# the identified values compared with the plant's truth (names shared with PlantParams)
IDENT_KEYS = ("lag_s", "hysteresis_mm", "slack_mm", "radius_scale", "coupling", "gravity_rad", "curvature_skew")


def _ok(gt: dict[str, float], mm: float, deg: float) -> bool:
    return gt["norm_mm"] <= mm and gt["theta_deg"] <= deg


def plant_targets(rows: list[dict[str, Any]], law: str) -> dict[str, Any]:
    """The issue's targets over ``rows`` (every plant of one configuration) for the default ``law``."""
    closed = [r for r in rows if r["mode"] == "closed" and r["law"] == law]
    open_ = {(r["plant"], r["trajectory"], r["duration_s"]): r for r in rows if r["mode"] == "open"}
    failed = [f"{r['plant']} {r['trajectory']}@{r['duration_s']:g}" for r in closed if r["ground_truth"] is None]
    done = [r for r in closed if r["ground_truth"] is not None]
    ratios = []
    for r in done:
        o = open_.get((r["plant"], r["trajectory"], r["duration_s"]))
        if o is not None and o["ground_truth"] is not None:
            ratios.append(o["ground_truth"]["norm_mm"] / max(r["ground_truth"]["norm_mm"], 1e-9))
    exact = [r for r in closed if r["plant"] in ("paper", "cosserat")]  # a failed row fails the target
    family = [r for r in done if str(r["plant"]).startswith("random:")]
    n_fam_ok = sum(_ok(r["ground_truth"], 1.0, 1.0) for r in family)
    return {
        "law": law,
        "failed_rows": failed,
        "paper_cosserat_every_row_le_1mm_1deg": None
        if not exact
        else all(r["ground_truth"] is not None and _ok(r["ground_truth"], 1.0, 1.0) for r in exact),
        "random_rows_le_1mm_1deg": f"{n_fam_ok}/{len(family)}",
        "random_ge_95pct_le_1mm_1deg": None if not family else n_fam_ok >= 0.95 * len(family),
        "random_none_above_2mm_2deg": None if not family else all(_ok(r["ground_truth"], 2.0, 2.0) for r in family),
        "min_open_over_closed": min(ratios) if ratios else None,
        "closed_3x_better_every_row": None if not ratios else min(ratios) >= 3.0 and len(ratios) == len(closed),
    }


def identification_errors(idents: dict[str, dict[str, Any]]) -> dict[str, dict[str, float]]:
    """identified - true per parameter, for the plants whose truth has the fit's parameter names;
    the base offset (proximal length change + slide offset) as one value: the two move the base alike."""
    out: dict[str, dict[str, float]] = {}
    for plant, d in idents.items():
        cal, true = d.get("identified"), d.get("true")
        if not isinstance(cal, dict) or not isinstance(true, dict) or not all(k in true for k in IDENT_KEYS):
            continue
        err = {k: float(cal[k]) - float(true[k]) for k in IDENT_KEYS}
        if "length_delta_mm" in true and "slide_offset_mm" in true:
            base = cal["length_delta_mm"][0] + cal["slide_offset_mm"]
            err["base_mm"] = float(base - true["length_delta_mm"][0] - true["slide_offset_mm"])
            err["length_delta_2_mm"] = float(cal["length_delta_mm"][1] - true["length_delta_mm"][1])
        out[plant] = err
    return out
