"""Live drain from the page (issue 14) in a real browser on the simulated rig: live drain is the
default strategy, Start suction runs it without a plan, the live view shows the pool draining,
the strategy's decisions and the blood removed, the run ends on its own when the field is
measured clear and its summary and the field before/after appear; a second live run is aborted
from the page. Screenshots: test-artifacts/web/."""

from __future__ import annotations

import re
import time

from web_fixtures import VIEWPORT, browser, console, shots  # noqa: F401 (fixtures)

STATE = "document.getElementById('state').dataset.state"


def _area(page) -> float | None:
    m = re.search(r"blood (\d+) mm", page.inner_text("#live-endo-info"))
    return None if m is None else float(m.group(1))


def _ready(page) -> None:
    """Enable and home through the page's buttons."""
    for btn, after in (("#btn-enable", "ENABLED"), ("#btn-home", "READY")):
        if page.evaluate(STATE) == "READY":
            return
        page.wait_for_function(f"!document.querySelector('{btn}').disabled", timeout=30000)
        page.click(btn)
        page.wait_for_function(f"{STATE} === {after!r}", timeout=60000)


def _reset_field(page, scene: str) -> None:
    page.wait_for_function("document.querySelectorAll('#live-endo-scene option').length >= 5", timeout=30000)
    page.select_option("#live-endo-scene", scene)
    page.click("#live-endo-reset")
    page.wait_for_function(
        f"/field reset: {scene}/.test(document.getElementById('live-endo-reset-status').textContent)", timeout=30000
    )


def test_live_drain_from_the_page_drains_the_pool_shows_decisions_and_summary_then_aborts(browser, console, shots):
    ctx = browser.new_context(viewport=VIEWPORT)
    ctx.add_init_script("try { localStorage.setItem('vertip.scene', 'off') } catch (e) {}")  # no software WebGL
    page = ctx.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url, wait_until="domcontentloaded")  # the MJPEG <img> never finishes loading
    page.wait_for_function("window.vertip && window.vertip.haveControl", timeout=20000)
    _ready(page)
    _reset_field(page, "pool")
    page.wait_for_function("/blood \\d+ mm/.test(document.getElementById('live-endo-info').textContent)", timeout=20000)
    full = _area(page)
    assert full is not None and full > 500
    # live drain is the default; it needs no image nor plan
    assert page.input_value("#suction-strategy") == "live"
    assert page.evaluate("window.vertip.suction.planId") is None
    assert page.is_enabled("#btn-suction-start"), page.text_content("#suction-why")
    page.fill("#live-tmax", "45")
    shots(page, "ready")
    page.click("#btn-suction-start")
    page.wait_for_function(f"{STATE} === 'RUNNING'", timeout=15000)
    page.wait_for_selector("#live-suction-decisions li", timeout=20000)  # the strategy's first decisions
    assert "drain" in page.inner_text("#live-suction-decisions")
    low, t0, shot = full, time.monotonic(), False
    while time.monotonic() - t0 < 40 and page.evaluate(STATE) == "RUNNING":
        page.wait_for_timeout(500)
        a = _area(page)
        low = min(low, a if a is not None else low)
        if not shot and a is not None and a < 0.6 * full:
            shots(page, "draining")  # the pool half gone on the live view, the run still going
            bar = page.evaluate("(b => [b.value, b.title])(document.getElementById('suction-progress'))")
            # the bar is the blood removed (measured), not the time used of the limit
            assert abs(bar[0] - (1.0 - a / full)) < 0.1 and "blood removed" in bar[1], (bar, a, full)
            shot = True
    assert low <= 0.5 * full, (
        f"the live view's blood went from {full} to only {low} mm^2 (state {page.evaluate(STATE)}); "
        f"events: {page.inner_text('#log')[:1500]}"
    )
    # the strategy measured the field clear and ended the run (before its 45 s limit)
    page.wait_for_function(f"{STATE} === 'READY'", timeout=30000)
    page.wait_for_selector("#suction-summary:not([hidden]) table", timeout=30000)
    text = page.inner_text("#suction-summary")
    assert re.search(r"outcome\s+done: field measured clear by the live strategy", text), text
    removed = float(re.search(r"blood removed \(measured\)\s+([\d.]+) %", text).group(1))
    assert removed >= 50.0, text
    assert "ended, field measured clear" in page.inner_text("#live-suction-status")
    page.wait_for_selector("#suction-result:not([hidden])", timeout=10000)
    page.wait_for_function("document.getElementById('field-before').dataset.drawn === '1'", timeout=10000)
    page.wait_for_function("document.getElementById('field-after').dataset.drawn === '1'", timeout=30000)
    shots(page, "cleared")
    page.locator("#suction-summary").scroll_into_view_if_needed()
    shots(page, "cleared-summary")
    # a second live run on a fresh pool, aborted by the operator: it holds, ends, says so
    _reset_field(page, "pool")
    page.wait_for_function(
        f"(() => {{ const m = /blood (\\d+) mm/.exec(document.getElementById('live-endo-info').textContent);"
        f" return m && Number(m[1]) > {0.8 * full}; }})()",
        timeout=20000,
    )
    page.click("#btn-suction-start")
    page.wait_for_function(f"{STATE} === 'RUNNING'", timeout=15000)
    page.click("#btn-abort")
    page.wait_for_function(f"['READY', 'PAUSED'].includes({STATE})", timeout=10000)
    page.wait_for_function(
        "/ended: the run ended \\(aborted\\)/"
        ".test((document.getElementById('live-suction-status') || {}).textContent || '')",
        timeout=10000,
    )
    page.wait_for_selector("#suction-summary:not([hidden]) table", timeout=30000)
    assert re.search(r"outcome\s+aborted", page.inner_text("#suction-summary")), page.inner_text("#suction-summary")
    shots(page, "aborted")
    assert not errors, errors
    ctx.close()
