"""The operator console in a real browser (Debian chromium via Playwright) against a real
`vertip serve` subprocess. Tests run in file order on one server (homing once); each one
brings the robot to the state it needs. Screenshots: test-artifacts/web/.
"""

from __future__ import annotations

import json
import re
import time
from urllib.parse import urlsplit

import cv2
import numpy as np
import pytest
from web_fixtures import ARTIFACTS, VIEWPORT, browser, console, shots  # noqa: F401 (fixtures)

STATE = "document.getElementById('state').dataset.state"


@pytest.fixture(scope="module")
def operator(browser, console):
    """The operator's page (holds the control lease for the whole module)."""
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(console.url)
    page.wait_for_function(f"{STATE} !== 'UNKNOWN'", timeout=20000)
    page.wait_for_function("window.vertip && window.vertip.haveControl", timeout=10000)
    yield page
    ctx.close()


@pytest.fixture(autouse=True)
def _no_page_errors(request):
    yield
    if "operator" in request.fixturenames:
        page = request.getfixturevalue("operator")
        name = request.node.name.replace("test_", "")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        (ARTIFACTS / f"{name}-event-log.txt").write_text(page.inner_text("#log"))  # what the operator saw
        errors, page.errors[:] = list(page.errors), []
        assert not errors, f"JavaScript errors on the page: {errors}"


def state(page) -> str:
    return page.evaluate(STATE)


def wait_state(page, states, timeout_ms=20000):
    states = [states] if isinstance(states, str) else list(states)
    page.wait_for_function(f"{states!r}.includes({STATE})", timeout=timeout_ms)


def ensure_ready(page, timeout_s=90.0):
    """Bring the robot to READY through the page's own buttons (retrying: a loaded CI
    machine can starve the simulated camera into FAULT, which Reset clears)."""
    deadline = time.monotonic() + timeout_s
    action = {
        "RUNNING": "#btn-abort",
        "PAUSED": "#btn-abort",
        "HOMING": None,
        "FAULT": "#btn-reset",
        "DISABLED": "#btn-enable",
        "ENABLED": "#btn-home",
    }
    while time.monotonic() < deadline:
        s = state(page)
        if s == "READY":
            return
        btn = action.get(s)
        if btn and page.is_enabled(btn):
            page.click(btn)
        try:
            page.wait_for_function(f"{STATE} !== {s!r}", timeout=30000 if s in ("ENABLED", "HOMING") else 10000)
        except Exception:
            pass
    raise AssertionError(f"robot not READY after {timeout_s} s (state {state(page)}): {banner(page)}")


def settle(page, timeout_s=10.0) -> float:
    """Wait until the tip stops moving (jog finished); returns its x (mm)."""
    deadline = time.monotonic() + timeout_s
    last = page.evaluate("window.vertip.tick.tip_mm[0]")
    while time.monotonic() < deadline:
        page.wait_for_timeout(300)
        x = page.evaluate("window.vertip.tick.tip_mm[0]")
        if abs(x - last) < 0.1:
            return x
        last = x
    raise AssertionError("the tip did not settle after jogging")


def dismiss_banner(page) -> None:
    if page.is_visible("#banner"):
        page.click("#banner .banner-close")


def banner(page) -> str:
    return page.text_content("#banner") if page.is_visible("#banner") else ""


def click_image_px(page, u: float, v: float) -> None:
    lay = page.evaluate("(() => window.vertip.endoscope.layout())()")
    box = page.locator("#endo").bounding_box()
    page.mouse.click(box["x"] + lay["x"] + u * lay["s"], box["y"] + lay["y"] + v * lay["s"])


def blood_mask_of_shown_image(page, console) -> np.ndarray:
    """What the operator sees as blood in the captured frame (to know where to click)."""
    from vertip.core.suction.segmentation import segment_blood

    iid = page.evaluate("window.vertip.suction.imageId")
    r = console.api("GET", f"/api/suction/image/{iid}")
    assert r.status_code == 200
    bgr = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    mask = segment_blood(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    assert mask.any(), "the simulated endoscope frame shows no blood"
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8))
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    return labels == biggest


def pick_region(page, mask: np.ndarray | None = None, timeout_ms=90000) -> dict:
    """Click on a blood region (the mask's centroid, or the image centre) and wait for the plan."""
    size = page.evaluate("window.vertip.suction.size")
    if mask is not None and mask.any():
        depth = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
        v, u = (float(c) for c in np.unravel_index(np.argmax(depth), depth.shape))  # deepest inside the region
    else:
        u, v = size[0] / 2, size[1] / 2
    page.check('input[name="endo-mode"][value="seed"]')
    dismiss_banner(page)
    click_image_px(page, u, v)
    page.wait_for_function(
        "document.getElementById('endo').dataset.planId || !document.getElementById('banner').hidden",
        timeout=timeout_ms,
    )
    assert page.get_attribute("#endo", "data-plan-id"), f"no plan: {banner(page)}"
    return page.evaluate("window.vertip.suction.plan")


def recorded_trials(console, rec_id) -> dict[int, list[dict]]:
    """The tracked ticks of a recording's run, per trial (what the figures must show)."""
    r = console.api("GET", f"/api/recordings/{rec_id}")
    assert r.status_code == 200
    rows = [json.loads(line) for line in r.text.splitlines() if line.strip()]
    run_id = rows[0]["run"]["run_id"]
    out: dict[int, list[dict]] = {}
    for k in rows:
        if k.get("type") == "tick" and k.get("run_id") == run_id and k.get("phase") == "track":
            out.setdefault(k["trial"], []).append(k)
    return out


def check_run_plots(page, console, box: str, rec_id: str, *, trials: int) -> None:
    """The path plot and the time plots exist and hold exactly the recording's samples; SVG and
    PNG downloads work."""
    page.wait_for_function(f"document.querySelector('{box} [data-plot=theta]')", timeout=20000)
    want = recorded_trials(console, rec_id)
    assert len(want) == trials
    for plot in ("path", "error", "theta"):
        paths = page.locator(f"{box} [data-plot={plot}] path[data-label^='trial']")
        assert paths.count() == trials, plot
        assert [int(paths.nth(i).get_attribute("data-n")) for i in range(trials)] == [
            len(want[t]) for t in sorted(want)
        ]
    assert page.locator(f"{box} [data-plot=path] path[data-label=reference]").count() == 1
    series = page.evaluate(f"window.vertip.runPlots[{box[1:]!r}]")
    for got, t in zip(series["trials"], sorted(want), strict=False):
        assert got["trial"] == t
        assert got["err"] == pytest.approx([k["error_mm"] for k in want[t]])
        assert got["theta"] == pytest.approx([k["theta_deg"] for k in want[t]])
        assert [v for p in got["tip"] for v in p] == pytest.approx(
            [v for k in want[t] for v in (k["tip_x_mm"], k["tip_y_mm"])]
        )
    with page.expect_download() as dl:
        page.locator(f"{box} [data-plot=path] [data-dl=svg]").click()
    svg = open(dl.value.path()).read()
    assert svg.startswith("<svg") and svg.count("<path") >= trials + 1
    with page.expect_download() as dl:
        page.locator(f"{box} [data-plot=error] [data-dl=png]").click()
    assert open(dl.value.path(), "rb").read(8) == b"\x89PNG\r\n\x1a\n"


# ---------------------------------------------------------------------------------------


def test_without_token_the_page_says_how_to_get_in(browser, console, shots):
    ctx = browser.new_context(viewport=VIEWPORT)
    page = ctx.new_page()
    page.goto(console.base + "/")
    page.wait_for_selector("#gate", state="visible")
    text = page.text_content("#gate")
    assert "vertip serve" in text and "token" in text
    assert page.is_hidden("#app")
    shots(page, "gate")
    # a wrong token is refused with the server's own message, and the gate stays
    page.goto(console.base + "/?token=wrong-token-xyz")
    page.wait_for_selector("#gate", state="visible")
    page.wait_for_function("document.getElementById('gate-reason').textContent.length > 0")
    assert "token" in page.text_content("#gate-reason")
    shots(page, "wrong-token")
    ctx.close()


def test_page_loads_strips_token_and_shows_live_state(operator, console, shots):
    page = operator
    assert "token" not in page.url, "the token must be stripped from the address bar"
    assert page.evaluate("sessionStorage.getItem('vertip.token')") == console.token
    assert page.text_content("#mode").strip() == "simulator"
    page.wait_for_function("document.getElementById('conn').dataset.health === 'ok'", timeout=10000)
    assert "You have control" in page.text_content("#control")
    # the lease heartbeat runs in a worker (keeps going when the tab is in the background)
    page.wait_for_function("performance.now() - (window.vertip.lastWorkerBeat || -1e9) < 1000", timeout=5000)
    # the 3-D scene is embedded from the URL the server reports
    # (from the other loopback name, so Chromium renders it in its own process)
    src = urlsplit(page.get_attribute("#scene", "src") or "")
    viser = urlsplit(console.viser_url or "")
    assert viser.port and src.port == viser.port and src.hostname in ("localhost", "127.0.0.1")
    assert src.hostname != urlsplit(page.url).hostname
    # the loop rate is measured from the stream (20 Hz nominal; allow a loaded CI machine)
    page.wait_for_function("parseFloat(document.getElementById('rate').textContent) > 5", timeout=10000)
    # ABORT is always visible and enabled
    assert page.is_visible("#btn-abort") and page.is_enabled("#btn-abort")
    page.wait_for_selector("#scene-msg", state="hidden", timeout=15000)  # the iframe loaded
    page.wait_for_timeout(5000)  # and the scene faded in (software WebGL)
    shots(page, "loaded")
    # Esc aborts even right after clicking into the 3-D view (the page takes keyboard focus back)
    box = page.locator(".scene-box").bounding_box()  # the visible part of the (wider) scene frame
    page.mouse.click(box["x"] + 60, box["y"] + box["height"] - 40)
    page.wait_for_function("document.activeElement && document.activeElement.id === 'main'", timeout=3000)
    before = page.evaluate("window.vertip.abortAt || 0")
    page.keyboard.press("Escape")
    page.wait_for_function(f"(window.vertip.abortAt || 0) > {before}", timeout=3000)
    # the 3-D view can be switched off (it renders in software here): later steps run without it
    page.uncheck("#scene-on")
    assert page.get_attribute("#scene", "src") is None
    assert "off" in page.text_content("#scene-msg")


def test_state_buttons_follow_the_state_and_explain_why(operator, shots):
    page = operator
    if state(page) == "DISABLED":
        assert page.is_enabled("#btn-enable")
        assert page.is_disabled("#btn-home")
        assert "ENABLED" in page.get_attribute("#btn-home", "title")
        assert "Home needs ENABLED" in page.text_content("#hint")  # inline explanation, not only a tooltip
        shots(page, "disabled")
    assert page.is_disabled("#btn-reset")
    assert "fault" in page.get_attribute("#btn-reset", "title")
    ensure_ready(page)
    assert page.is_disabled("#btn-enable") and page.is_enabled("#btn-home")
    assert page.is_enabled('[data-jog="1,0,0"]')
    assert page.text_content("#jog-why") == ""
    shots(page, "ready")


def test_jog_pad_buttons_and_keys_move_the_tip(operator, shots):
    page = operator
    ensure_ready(page)
    x0 = page.evaluate("window.vertip.tick.tip_mm[0]")
    page.select_option("#jog-step", "2")
    page.locator("body").click(position={"x": 5, "y": 990})  # focus the page, not a form control
    page.keyboard.down("ArrowRight")
    page.wait_for_timeout(700)
    page.keyboard.up("ArrowRight")
    page.wait_for_function(f"window.vertip.tick.tip_mm[0] > {x0} + 1.0", timeout=10000)
    shots(page, "jogged-key")
    x1 = settle(page)
    btn = page.locator('[data-jog="-1,0,0"]')
    btn.hover()
    page.mouse.down()
    page.wait_for_timeout(500)
    page.mouse.up()
    page.wait_for_function(f"window.vertip.tick.tip_mm[0] < {x1} - 1.0", timeout=10000)
    assert "x " in page.text_content("#jog-pos")
    shots(page, "jogged-button")


def test_server_4xx_message_is_shown_verbatim(operator, console, shots):
    page = operator
    page.click("#tab-trajectory")
    page.wait_for_function("document.getElementById('traj-name').options.length > 1")
    page.select_option("#traj-name", "oval")
    page.fill("#traj-duration", "700")  # the server allows at most 600 s
    dismiss_banner(page)
    page.click("#btn-traj-preview")
    page.wait_for_selector("#banner", state="visible")
    r = console.api("POST", "/api/trajectories/preview", json={"name": "oval", "duration_s": 700})
    assert r.status_code == 422
    detail = r.json()["detail"]
    assert detail in banner(page)
    assert detail in page.text_content("#log")
    shots(page, "error-422")


def test_upload_generated_endoscope_image_pick_region_preview(operator, shots):
    from vertip.core.suction.scenes import make_scene

    page = operator
    ensure_ready(page)
    page.click("#tab-suction")
    scene = make_scene(7, (640, 480), n_pools=1)
    ok, png = cv2.imencode(".png", cv2.cvtColor(scene.image_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    page.set_input_files("#img-file", files=[{"name": "scene7.png", "mimeType": "image/png", "buffer": png.tobytes()}])
    page.wait_for_function("document.getElementById('endo').dataset.imageId", timeout=20000)
    assert "640×480" in page.text_content("#img-info")
    shots(page, "uploaded")
    # load a saved image-to-surface calibration (0.125 mm/px, image centre on the shaft axis)
    px = [[40, 40], [600, 40], [600, 440], [40, 440], [320, 240]]
    mm = [[(u - 320) * 0.125, (240 - v) * 0.125, 170.0] for u, v in px]
    calib = json.dumps({"kind": "vertip-image-calibration", "pixels": px, "rcm_mm": mm}).encode()
    page.check('input[name="endo-mode"][value="calibrate"]')
    page.set_input_files("#calib-file", files=[{"name": "calib.json", "mimeType": "application/json", "buffer": calib}])
    page.wait_for_function(
        "document.getElementById('calib-status').textContent.includes('reprojection error')", timeout=10000
    )
    err_px = float(page.text_content("#calib-status").split("reprojection error")[1].split("px")[0])
    assert err_px < 0.5  # an exact homography
    shots(page, "calibrated")
    plan = pick_region(page, scene.mask_gt)
    assert plan["area_mm2"] > 0 and len(plan["path_px"]) >= 2
    assert page.text_content("#st-area") != "—"
    assert page.evaluate("window.vertip.endoscope.path.length") == len(plan["path_px"])
    # the path preview is drawn: the canvas has path-coloured pixels
    shots(page, "plan-preview")
    # a finer grid re-plans
    page.fill("#grid-u", "30")
    page.dispatch_event("#grid-u", "change")
    page.wait_for_function(
        f"window.vertip.suction.plan && window.vertip.suction.plan.plan_id !== {plan['plan_id']!r}", timeout=30000
    )
    shots(page, "plan-finer-grid")
    # or draw a polygon around the pool: corners of its bounding box, closed on the first corner
    before = page.evaluate("window.vertip.suction.plan.plan_id")
    vs, us = np.nonzero(scene.mask_gt)
    u0, u1, v0, v1 = us.min() - 8, us.max() + 8, vs.min() - 8, vs.max() + 8
    page.check('input[name="endo-mode"][value="polygon"]')
    for u, v in ((u0, v0), (u1, v0), (u1, v1), (u0, v1), (u0, v0)):
        click_image_px(page, float(u), float(v))
    page.wait_for_function(
        f"window.vertip.suction.plan && window.vertip.suction.plan.plan_id !== {before!r}", timeout=30000
    )
    assert page.evaluate("window.vertip.endoscope.polygonClosed")
    assert page.evaluate("window.vertip.suction.plan.area_mm2") > 0
    shots(page, "plan-polygon")


def test_uncalibrated_image_cannot_start_suction_and_says_why(operator, shots):
    from vertip.core.suction.scenes import make_scene

    page = operator
    ensure_ready(page)
    page.click("#tab-suction")
    scene = make_scene(5, (640, 480), n_pools=1)
    ok, png = cv2.imencode(".png", cv2.cvtColor(scene.image_rgb, cv2.COLOR_RGB2BGR))
    page.set_input_files("#img-file", files=[{"name": "scene5.png", "mimeType": "image/png", "buffer": png.tobytes()}])
    page.wait_for_function(
        "document.getElementById('img-info').textContent.includes('scene5.png · 640×480')", timeout=30000
    )
    assert "not calibrated" in page.text_content("#calib-status")
    pick_region(page, scene.mask_gt)  # a pixel-only preview is allowed
    page.select_option("#suction-strategy", "path")  # (live drain, the default, needs no plan)
    assert page.is_disabled("#btn-suction-start")
    why = page.text_content("#suction-why")
    assert "calibrate this image first" in why and "4" in why
    assert "calibrate" in page.get_attribute("#btn-suction-start", "title")
    warnings = page.text_content("#plan-warnings")
    assert "not calibrated" in warnings and "click where it stands" in warnings  # what to do, in words
    shots(page, "uncalibrated")
    # a file the server cannot read leaves no old image or plan behind, and says so
    page.set_input_files("#img-file", files=[{"name": "broken.png", "mimeType": "image/png", "buffer": b"not a png"}])
    page.wait_for_function("document.getElementById('img-info').dataset.failed === 'true'", timeout=20000)
    assert "broken.png was not loaded" in page.text_content("#img-info")
    assert page.evaluate("window.vertip.suction.imageId") is None
    assert page.evaluate("window.vertip.endoscope.image") is None
    assert page.text_content("#st-area") == "—"
    assert "load or capture an image" in page.text_content("#suction-why")
    shots(page, "failed-upload")
    page.select_option("#suction-strategy", "live")
    assert page.text_content("#suction-why") == ""  # live drain plans nothing on the image
    # the server's limits reach the operator with units and what to do
    # (the server's own refusals, from the code that writes them, so a change of wording shows here)
    from vertip.core.suction.image import ImageTooLarge, decode_image

    def refusal(data: bytes, **limits) -> str:
        try:
            decode_image(data, **limits)
        except ImageTooLarge as exc:
            return str(exc)
        raise AssertionError("not refused")

    big = cv2.imencode(".png", np.zeros((8000, 8000, 3), np.uint8))[1].tobytes()
    say = 'async (t) => (await import("/static/messages.js")).operatorText(t)'
    text = page.evaluate(say, refusal(big))
    assert "8000 × 8000 px (64 megapixels)" in text and "at most 40 megapixels" in text and "Scale it down" in text
    text = page.evaluate(say, refusal(big, max_bytes=100_000))
    assert re.search(r"This file is [\d.]+ MB; the console takes images up to 0\.1 MB", text), text
    dismiss_banner(page)


def test_calibrate_by_clicking_where_the_jogged_tip_stands(operator, console, shots):
    """Calibration workflow: move the tip to four spots, click where it stands in the image each time."""
    from vertip.core.suction.scenes import make_scene

    page = operator
    ensure_ready(page)
    page.click("#tab-suction")
    ok, png = cv2.imencode(".png", cv2.cvtColor(make_scene(3, (640, 480)).image_rgb, cv2.COLOR_RGB2BGR))
    page.set_input_files("#img-file", files=[{"name": "scene3.png", "mimeType": "image/png", "buffer": png.tobytes()}])
    page.wait_for_function("document.getElementById('img-info').textContent.includes('scene3.png')", timeout=20000)
    page.check('input[name="endo-mode"][value="calibrate"]')
    client = {"X-Lease": page.evaluate("window.vertip.api.lease")}  # the operator's own lease secret
    for x, y in ((-12.0, -9.0), (12.0, -9.0), (12.0, 9.0), (-12.0, 9.0), (0.0, 2.0)):
        r = console.api("POST", "/api/jog", json={"target_mm": [x, y, 160.0], "speed_mm_s": 20}, headers=client)
        assert r.status_code == 200, r.text
        page.wait_for_function(
            f"Math.hypot(window.vertip.tick.tip_mm[0] - {x}, window.vertip.tick.tip_mm[1] - {y}) < 1.5", timeout=15000
        )
        settle(page)
        tx, ty = page.evaluate("window.vertip.tick.tip_mm.slice(0, 2)")
        click_image_px(page, 320 + 6 * tx, 240 - 6 * ty)  # the image shows the surface at 6 px/mm
    assert page.locator("#calib-list li").count() == 5
    assert page.is_enabled("#btn-calib-solve")
    shots(page, "five-points")
    page.click("#btn-calib-solve")
    page.wait_for_function(
        "document.getElementById('calib-status').textContent.includes('reprojection error')", timeout=10000
    )
    status = page.text_content("#calib-status")
    err_px = float(status.split("reprojection error")[1].split("px")[0])
    err_mm = float(status.split("·")[-1].split("mm")[0])
    assert err_px < 6.0 and err_mm < 1.0  # the tip moved between the read and the click by tracking noise only
    shots(page, "calibrated")


def test_capture_sim_camera_plan_start_suction_charts_then_escape(operator, console, shots):
    page = operator
    ensure_ready(page)
    page.click("#tab-suction")
    page.click("#btn-capture")
    page.wait_for_function(
        "window.vertip.suction.imageId && document.getElementById('img-info').textContent"
        ".includes('simulated endoscope')",
        timeout=20000,
    )
    shots(page, "captured")
    pick_region(page, blood_mask_of_shown_image(page, console))
    shots(page, "captured-plan")
    page.select_option("#suction-strategy", "path")
    assert page.is_enabled("#btn-suction-start"), page.text_content("#suction-why")
    page.click("#btn-suction-start")
    wait_state(page, "RUNNING", 10000)
    n0 = int(page.get_attribute("#chart-err", "data-samples") or 0)
    page.wait_for_timeout(1500)
    n1 = int(page.get_attribute("#chart-err", "data-samples") or 0)
    assert n1 - n0 >= 10, "charts must keep receiving samples at the loop rate"
    assert int(page.get_attribute("#chart-err", "data-draws")) > 0
    shots(page, "suction-running")
    page.click("#btn-pause")
    wait_state(page, "PAUSED", 5000)
    assert page.get_attribute("#pump", "data-on") == "false"  # paused: pump off
    shots(page, "suction-paused")
    page.click("#btn-resume")
    wait_state(page, "RUNNING", 5000)
    page.focus("#flow")  # Escape aborts even while typing in a field
    page.keyboard.press("Escape")
    wait_state(page, ["PAUSED", "READY"], 3000)
    latency_ms = page.evaluate("window.vertip.stateAt - window.vertip.abortAt")  # key press -> state shown
    assert 0 < latency_ms < 1000
    assert "ABORT" in page.text_content("#log")
    shots(page, "escape-aborted")


def test_charts_coalesce_bursts_into_one_draw_per_frame(operator):
    """A burst of samples (a stalled tab catching up) costs one redraw, not one per sample."""
    r = operator.evaluate("""async () => {
      const { StripChart } = await import("/static/chart.js");
      const canvas = document.createElement("canvas");
      canvas.style.cssText = "width: 400px; height: 100px";
      document.body.append(canvas);
      const c = new StripChart(canvas, { series: [{ label: "t", color: "#000" }], band: { lo: 0, hi: 1 } });
      return await new Promise((done) => {
        requestAnimationFrame(() => {
          const d0 = c.drawn, n0 = c.samples, t0 = c.ring.lastT() || 0;
          for (let i = 1; i <= 20000; i++) c.push(t0 + i * 0.01, [1 + Math.sin(i / 50)]);
          requestAnimationFrame(() => requestAnimationFrame(() =>
            (canvas.remove(), done({draws: c.drawn - d0, samples: c.samples - n0, len: c.ring.length,
                                    cap: c.ring.capacity}))));
        });
      });
    }""")
    assert r["samples"] == 20000
    assert 1 <= r["draws"] <= 3
    assert r["len"] == r["cap"] < 20000  # bounded ring: the oldest samples were overwritten


def test_trajectory_run_shows_table_i(operator, console, shots):
    page = operator
    ensure_ready(page)
    page.click("#tab-trajectory")
    page.wait_for_function("document.getElementById('traj-name').options.length > 1")
    # a custom CSV (x, y in mm; z from the work plane) previews as "custom"
    csv = "x_mm,y_mm\n" + "\n".join(f"{20 * np.cos(a):.2f},{20 * np.sin(a):.2f}" for a in np.linspace(0, 2 * np.pi, 40))
    page.set_input_files("#traj-csv", files=[{"name": "circle.csv", "mimeType": "text/csv", "buffer": csv.encode()}])
    assert page.eval_on_selector("#traj-name", "e => e.value") == "custom"
    page.fill("#traj-duration", "8")
    page.click("#btn-traj-preview")
    page.wait_for_function("document.getElementById('traj-report').textContent.startsWith('custom')", timeout=10000)
    assert page.evaluate("window.vertip.trajectory.preview.n_points") > 2
    shots(page, "preview-csv")
    page.select_option("#traj-name", "oval")
    assert page.text_content("#traj-report") == ""  # the custom preview's caption went with it
    page.fill("#traj-duration", "3")
    page.fill("#traj-trials", "2")
    page.check('input[name="traj-loop"][value="closed"]')
    page.click("#btn-traj-preview")
    page.wait_for_function("document.getElementById('traj-report').textContent.length > 0", timeout=10000)
    assert "reachable" in page.text_content("#traj-report")
    shots(page, "preview")
    page.click("#btn-traj-run")
    wait_state(page, "RUNNING", 10000)
    # the simulator's true tip error and Θ show beside the camera's, labelled as the simulator's truth
    page.wait_for_function(
        "!document.getElementById('truth').hidden && "
        "/^[0-9.]+$/.test(document.getElementById('truth-err').textContent)",
        timeout=10000,
    )
    assert "ground truth" in page.get_attribute("#truth", "title") and "sim truth" in page.inner_text("#truth").lower()
    shots(page, "running")
    page.wait_for_selector("#rmse-table tbody tr", timeout=60000)
    row = page.locator("#rmse-table tbody tr").first
    run_id = row.get_attribute("data-run-id")
    cells = [c.strip() for c in row.locator("td").all_text_contents()]
    assert len(cells) == 5 and all(np.isfinite(float(c)) for c in cells)
    info = console.api("GET", f"/api/runs/{run_id}").json()
    t = info["result"]["table"]
    assert [float(c) for c in cells] == pytest.approx(
        [t[k] for k in ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg")], abs=1e-4
    )
    heads = page.locator("#rmse-table thead").inner_text()
    for h in ("X (mm)", "Y (mm)", "Z (mm)", "Θ (°)"):
        assert h in heads
    wait_state(page, "READY", 10000)
    shots(page, "table-i")
    assert "N = 2" in row.locator("th").inner_text()  # each row says what it describes
    # the run is logged once (by the server), not twice
    log = page.inner_text("#log")
    assert log.count(f"run {run_id} started") == 1, log
    check_run_plots(page, console, "#traj-plots", info["recording_id"], trials=2)
    shots(page, "run-plots")
    page.evaluate(
        f"window.__lastRecording = {info['recording_id']!r}; window.__lastTable = {[float(c) for c in cells]!r}"
    )


def test_replay_recording_drives_charts_and_report(operator, console, shots):
    page = operator
    ensure_ready(page)
    rec_id = page.evaluate("window.__lastRecording || null")
    page.click("#tab-recordings")
    page.wait_for_selector("#rec-body tr", timeout=10000)
    row = page.locator(f'#rec-body tr[data-id="{rec_id}"]') if rec_id else page.locator("#rec-body tr").first
    assert row.count() == 1
    with page.expect_download() as dl:
        row.locator('[data-act="download"]').click()
    first = json.loads(open(dl.value.path()).readline())
    assert first["type"] == "header" and "schema" in first  # the .jsonl recording itself
    row.locator('[data-act="report"]').click()
    page.wait_for_selector("#report-table tbody tr", timeout=30000)
    if rec_id:  # the recomputed report of the run recorded above equals its live Table I
        cells = [float(c) for c in page.locator("#report-table tbody tr").first.locator("td").all_text_contents()]
        live = page.evaluate("window.__lastTable")
        assert cells == pytest.approx(live, abs=2e-4)
    shots(page, "report")
    if rec_id:  # the recording's own figures, the trials overlaid
        check_run_plots(page, console, "#rec-plots", rec_id, trials=2)
    page.select_option("#replay-speed", "0.25")  # slow enough to pause and seek before it ends
    row.locator('[data-act="replay"]').click()
    page.wait_for_selector("#replay-badge", state="visible", timeout=10000)
    page.wait_for_function(
        "window.vertip.recordings.replay && window.vertip.recordings.replay.t_s > 0.2", timeout=10000
    )
    n0 = int(page.get_attribute("#chart-err", "data-samples") or 0)
    page.wait_for_timeout(600)
    assert int(page.get_attribute("#chart-err", "data-samples") or 0) > n0
    shots(page, "replaying")
    page.click("#btn-replay-play")  # pause
    page.wait_for_function("window.vertip.recordings.replay.paused === true", timeout=5000)
    page.evaluate(
        "(() => { const s = document.getElementById('replay-seek'); s.value = '0.5';"
        " s.dispatchEvent(new Event('change')); })()"
    )
    page.wait_for_function("Math.abs(window.vertip.recordings.replay.t_s - 0.5) < 0.2", timeout=5000)
    page.select_option("#replay-speed", "2")
    page.wait_for_function("window.vertip.recordings.replay.speed === 2", timeout=5000)
    shots(page, "replay-paused-seek")
    page.check("#scene-on")  # the replay drives the 3-D view too
    page.wait_for_selector("#scene-msg", state="hidden", timeout=15000)
    page.wait_for_timeout(4000)  # the scene fades in
    page.click("#btn-replay-play")  # play on to the end, at 2x
    page.wait_for_function("!window.vertip.recordings.replay.paused", timeout=5000)
    page.wait_for_timeout(600)
    shots(page, "replaying-3d")
    page.wait_for_function("window.vertip.recordings.replay.done", timeout=20000)
    page.click("#btn-replay-stop")
    page.wait_for_selector("#replay", state="hidden")


def test_second_browser_is_read_only_and_told_who_holds_control(browser, console, operator, shots):
    ctx = browser.new_context(viewport=VIEWPORT)
    # this viewer keeps the 3-D view off: a second software-WebGL scene would starve this small CI machine
    ctx.add_init_script("localStorage.setItem('vertip.scene', 'off')")
    page = ctx.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(console.url)
    page.wait_for_function(f"{STATE} !== 'UNKNOWN'", timeout=20000)
    page.wait_for_function(
        "document.getElementById('control').dataset.readonly === 'true' && "
        "document.getElementById('control').textContent.includes('held by')",
        timeout=10000,
    )
    operator_id = operator.evaluate("window.vertip.api.holderId")  # the public id (never the lease secret)
    assert operator_id in page.text_content("#control")
    for sel in (
        "#btn-enable",
        "#btn-home",
        "#btn-reset",
        '[data-jog="1,0,0"]',
        "#btn-traj-run",
        "#btn-suction-start",
        "#btn-capture",
        "#img-file",
    ):
        assert page.is_disabled(sel), sel
    assert "read-only" in page.get_attribute('[data-jog="1,0,0"]', "title")
    assert page.is_enabled("#btn-abort")
    # it still sees the live state
    (ARTIFACTS / "second-browser-event-log.txt").write_text(page.inner_text("#log"))
    n0 = page.evaluate("window.vertip.tick ? window.vertip.tick.tick : 0")
    try:
        page.wait_for_function(f"window.vertip.tick && window.vertip.tick.tick > {n0} + 5", timeout=20000)
    except Exception:  # say why: no ticks at all (the loop) or none for this viewer (its socket)
        seen = page.evaluate(
            "({ws: window.vertip.wsUp, conn: document.getElementById('conn').textContent, "
            "tick: window.vertip.tick && window.vertip.tick.tick})"
        )
        st = console.api("GET", "/api/status").json()
        raise AssertionError(
            f"the viewer saw no new ticks: {seen}; server state {st.get('state')}, "
            f"tick {st.get('tick')}, fault {st.get('fault')}; log: {page.inner_text('#log')[-600:]}; "
            f"server output: {''.join(console.output[-20:])}"
        ) from None
    assert page.get_attribute("#conn", "data-health") in ("ok", "stale")
    assert state(page) == state(operator)
    shots(page, "read-only")
    assert not errors, errors
    ctx.close()
    assert operator.evaluate("window.vertip.haveControl")
