"""The live endoscope view in a real browser: frames stream, the measured blood is shown, the
field resets to a named scene (an inflow scene), the blood shrinks while a suction run drains
the pool, the summary appears, and the re-plan the server proposes is accepted and started: the
new run runs on the new plan."""

from __future__ import annotations

import re
import time

import httpx
from web_fixtures import VIEWPORT, browser, console  # noqa: F401 (fixtures)


def _area(page) -> float | None:
    m = re.search(r"blood (\d+) mm", page.inner_text("#live-endo-info"))
    return None if m is None else float(m.group(1))


def test_live_view_streams_measures_resets_and_shows_the_pool_drain(browser, console):
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url, wait_until="domcontentloaded")  # the MJPEG <img> never finishes loading
    page.wait_for_function(
        "document.getElementById('live-endo-img') && document.getElementById('live-endo-img').naturalWidth === 640",
        timeout=20000,
    )
    page.wait_for_function("/blood \\d+ mm/.test(document.getElementById('live-endo-info').textContent)", timeout=20000)
    full = _area(page)
    assert full is not None and full > 500
    page.wait_for_function("document.querySelectorAll('#live-endo-scene option').length >= 5", timeout=30000)
    page.select_option("#live-endo-scene", "bleed_20")
    page.click("#live-endo-reset")
    page.wait_for_function(
        "/field reset: bleed_20/.test(document.getElementById('live-endo-reset-status').textContent)", timeout=30000
    )
    assert console.api("GET", "/api/suction/field").json()["scene"] == "bleed_20"
    # drain it: a suction run on the captured frame, through the API under the page's control lease
    lease = page.evaluate("sessionStorage.getItem('vertip.lease')")
    assert lease, "the page did not take control"

    def op(method, path, **kw):  # generous timeout: enable/home wait for the control process's tick
        t0 = time.monotonic()
        try:
            return httpx.request(
                method,
                console.base + path,
                timeout=90.0,
                **kw,
                headers={"Authorization": f"Bearer {console.token}", "X-Lease": lease},
            )
        finally:
            print("OP", path, round(time.monotonic() - t0, 2), flush=True)

    # the inflow scene stays: its pool drains while the bleed at its rim keeps adding blood
    for step in ("/api/enable", "/api/home"):
        r = op("POST", step)
        assert r.status_code in (200, 201, 202), (step, r.text)
    t0 = time.monotonic()
    while console.api("GET", "/api/status").json()["state"] != "READY" and time.monotonic() - t0 < 40:
        time.sleep(0.2)
    cap = op("POST", "/api/suction/capture").json()
    plan = op("POST", "/api/suction/plan", json={"image_id": cap["image_id"], "seed_px": [408, 288]}).json()
    r = op("POST", "/api/suction/start", json={"plan_id": plan["plan_id"], "speed_mm_s": 20})
    assert r.status_code == 201, r.text
    first_run = r.json()["run_id"]
    low = full
    t0 = time.monotonic()
    while time.monotonic() - t0 < 25 and low > 0.5 * full:
        time.sleep(0.5)
        a = _area(page)
        low = min(low, a if a is not None else low)
    assert low <= 0.5 * full, f"the live view's blood went from {full} to only {low} mm^2"
    op("POST", "/api/abort")
    # the run's summary appears under the live view, from the blood measured during the run
    try:
        page.wait_for_selector("#suction-summary:not([hidden]) table", timeout=60000)
    except Exception:
        raise AssertionError(
            f"no run summary on the page; live view says {page.inner_text('#live-endoscope')!r}; "
            f"server: {op('GET', '/api/suction/summary/' + first_run).text[:300]}"
        ) from None
    text = page.inner_text("#suction-summary")
    removed = float(re.search(r"blood removed \(measured\)\s+([\d.]+) %", text).group(1))
    assert removed >= 50.0, text
    # the bleed left blood (or spread it outside the plan): the server proposes a re-plan; accept it
    try:
        page.wait_for_selector("#replan-accept", timeout=20000)
    except Exception:
        raise AssertionError(
            f"no re-plan proposal; status: {console.api('GET', '/api/endoscope/status').text[:400]}"
        ) from None
    page.click("#replan-accept")
    page.wait_for_selector("#replan-start", timeout=30000)
    new_plan = re.search(r"new plan (\S+) on the live view", page.inner_text("#replan-status")).group(1)
    assert new_plan != plan["plan_id"]
    assert console.api("GET", "/api/endoscope/status").json()["plan_id"] == new_plan  # the view shows it
    page.click("#replan-start")
    page.wait_for_function(
        "/started on the new plan/.test(document.getElementById('replan-status').textContent)", timeout=30000
    )
    new_run = re.search(r"suction run (\S+) started", page.inner_text("#replan-status")).group(1)
    st = console.api("GET", "/api/endoscope/status").json()
    assert new_run != first_run and st["run_id"] == new_run and st["run_plan_id"] == new_plan, st
    op("POST", "/api/abort")
    assert not errors
    ctx.close()
