"""`vertip report --html`: the shipped demo and a fresh simulated Table I run, opened in Chromium."""

from __future__ import annotations

from pathlib import Path
from xml.etree import ElementTree

import numpy as np
import pytest
from web_fixtures import CHROMIUM, CHROMIUM_ARGS, ROOT

from vertip.core.metrics import PAPER_TABLE_I
from vertip.server.cli import main
from vertip.server.recording import Recorder, read_recording, rmse_from_ticks

DEMO = sorted((ROOT / "recordings").glob("demo-*.jsonl"))[0]
SHOTS = ROOT / "test-artifacts" / "reports"
COLS = ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg")


@pytest.fixture(scope="module")
def fresh_run(tmp_path_factory) -> tuple[Path, dict]:
    """A Table I row recorded by the product's own step on the simulator (manual clock, so a loaded
    machine cannot starve the simulated camera), as the console writes it."""
    from vertip.server.sweep.tasks import record_run

    path = record_run("square", tmp_path_factory.mktemp("rec"), duration_s=4.0, trials=2)
    rec = read_recording(path)
    assert rec.complete and rec.end["status"] == "done"
    return path, rec.end


def _cells(row) -> dict[str, float]:
    vals = [float(v) for v in row.locator("td[data-value]").evaluate_all("els => els.map(e => e.dataset.value)")]
    return dict(zip(COLS, vals[:5], strict=False))


def test_report_of_the_demo_and_a_fresh_run_opens_in_chromium_with_figures_and_recorded_numbers(tmp_path, fresh_run):
    from playwright.sync_api import sync_playwright

    fresh, info = fresh_run
    out = tmp_path / "report.html"
    assert main(["report", str(DEMO), str(fresh), "--html", str(out), "--svg", str(tmp_path / "svg")]) == 0
    html = out.read_text()
    assert "http://" not in html and "https://" not in html and "<script" not in html  # self-contained, no network
    recorded = {DEMO.name: read_recording(DEMO).end["result"]["table"], fresh.name: info["result"]["table"]}
    SHOTS.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1500, "height": 1000})
            page.goto(out.as_uri())
            page.wait_for_load_state("load")
            page.screenshot(path=str(SHOTS / "report-top.png"))
            page.screenshot(path=str(SHOTS / "report-full.png"), full_page=True)
            # every figure decoded into a real image
            sizes = page.locator("figure img").evaluate_all("els => els.map(e => [e.complete, e.naturalWidth])")
            assert len(sizes) >= 2 * 3 + 2 + 2 and all(c and w > 200 for c, w in sizes), sizes
            for rid in recorded:
                names = page.locator(f'section.run[data-recording="{rid}"] figure').evaluate_all(
                    "els => els.map(e => e.dataset.figure)"
                )
                assert names == ["top_view", "projection_3d", "errors"], (rid, names)
            # side by side: both recordings' top views and the comparison plots in one grid
            cmp = page.locator("#compare figure").evaluate_all(
                "els => els.map(e => [e.dataset.figure, e.dataset.recording])"
            )
            assert [f for f, _ in cmp][:2] == ["compare_rmse", "compare_error"]
            assert {r for f, r in cmp if f == "compare_top_view"} == set(recorded)
            # the table holds the recorded numbers, and the paper's hardware rows are beside them, marked
            for rid, table in recorded.items():
                row = page.locator(f'#rmse tr.measured[data-recording="{rid}"]')
                got = _cells(row)
                for k in COLS:
                    assert got[k] == pytest.approx(table[k], rel=1e-12), (rid, k)
                assert float(row.locator("td").nth(4).inner_text()) == table["trials"]
            # the fresh run's two trials: overlaid in its figures, one row each in its per-trial table
            per_trial = page.locator(f'section.run[data-recording="{fresh.name}"] table.per-trial tr')
            assert per_trial.count() == 3
            for k, want in enumerate(info["result"]["per_trial"]):
                got = _cells(per_trial.nth(k + 1))
                assert got == pytest.approx({c: want[c] for c in COLS}, rel=1e-12)
            name_of = {DEMO.name: "oval", fresh.name: "square"}
            # a shortened run says that the paper's row is at the paper's duration
            assert (
                "16 s; this run 4 s" in page.locator(f'#rmse tr.hardware[data-recording="{fresh.name}"]').inner_text()
            )
            for rid, name in name_of.items():
                hw = page.locator(f'#rmse tr.hardware[data-recording="{rid}"]')
                assert hw.count() == 1
                assert "hardware (paper Table I" in hw.inner_text()
                got = _cells(hw)
                assert got == pytest.approx(PAPER_TABLE_I[name]), name
                assert hw.evaluate("e => getComputedStyle(e.querySelector('td')).fontStyle") == "italic"
        finally:
            browser.close()
    svgs = sorted((tmp_path / "svg").glob("*.svg"))
    assert len(svgs) == 8
    for s in svgs:
        assert ElementTree.parse(s).getroot().tag.endswith("svg")


def _suction_ticks(n: int) -> list[dict]:
    out = []
    for i in range(n):
        a = 2 * np.pi * i / n
        out.append(
            {
                "type": "tick",
                "tick": i,
                "t_s": 0.05 * i,
                "wall_s": 0.0,
                "state": "RUNNING",
                "run_id": "r1",
                "trial": 1,
                "phase": "track",
                "run_t_s": 0.05 * i,
                "sample": True,
                "error_mm": 0.3,
                "theta_deg": 0.5,
                "h_mm": 20.0,
                "pump_on": i % 10 != 0,
                "des_x_mm": 10 * np.cos(a),
                "des_y_mm": 10 * np.sin(a),
                "des_z_mm": 171.0,
                "tip_x_mm": 10 * np.cos(a) + 0.2,
                "tip_y_mm": 10 * np.sin(a),
                "tip_z_mm": 171.1,
                "suction_fraction_removed": i / n * 0.9,
                "suction_fraction_in_band": 0.8,
                "suction_immersion_mm": 1.0 + 0.01 * i,
                "suction_volume_mm3": 500.0 * (1 - i / n),
            }
        )
    return out


def test_suction_recording_gets_its_field_removed_fraction_and_immersion_figure(tmp_path):
    from vertip.server.reports import build_report

    ticks = _suction_ticks(60)
    rec = Recorder(
        tmp_path,
        "suction",
        {
            "run": {
                "run_id": "r1",
                "kind": "suction",
                "name": "suction",
                "loop": "closed",
                "trials": 1,
                "points_mm": [[t["des_x_mm"], t["des_y_mm"], 171.0] for t in ticks],
            }
        },
    )
    rec.append(ticks)
    rec.close({"status": "done", "reason": "region clear"})
    rep = build_report([rec.path], png_dir=tmp_path / "png")
    assert [k.rsplit("-", 1)[-1] for k in rep.figures] == ["top_view", "projection_3d", "errors", "suction"]
    assert (tmp_path / "png").joinpath(next(k for k in rep.figures if k.endswith("suction")) + ".png").read_bytes()[
        :4
    ] == b"\x89PNG"
    # removed at end = the recorded maximum, immersion median = the recorded median
    assert f'data-value="{100 * ticks[-1]["suction_fraction_removed"]!r}"' in rep.html
    assert f'data-value="{float(np.median([t["suction_immersion_mm"] for t in ticks]))!r}"' in rep.html
    assert rep.runs[0].hardware is None  # no paper row for a suction run


def test_truncated_recording_still_reports_and_says_so(tmp_path):
    from vertip.server.reports import build_report

    raw = DEMO.read_bytes()
    cut = tmp_path / "cut.jsonl"
    cut.write_bytes(raw[: int(len(raw) * 0.6)])  # a crash mid-line
    rep = build_report([cut])
    r = rep.runs[0]
    assert r.truncated and not r.complete
    assert "TRUNCATED" in rep.html
    table = rmse_from_ticks(read_recording(cut).ticks)["table"]
    assert f'data-value="{table["norm_mm"]!r}"' in rep.html
