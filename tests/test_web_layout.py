"""The console's layout and connection state in a real browser (Debian chromium via Playwright):
critical controls on screen at 1280x720 and 1920x1080, the 3-D scene maximises, a killed server
turns the page to "disconnected" with its controls disabled and it recovers on restart, and a
refused (stale) token stops every request. Screenshots: test-artifacts/web/."""

from __future__ import annotations

import socket
import time
from urllib.parse import urlsplit

import pytest
from web_fixtures import ARTIFACTS, TOKEN, browser, console, shots, start_console, stop_console  # noqa: F401

STATE = "document.getElementById('state').dataset.state"
SIZES = [(1280, 720), (1920, 1080)]
# what must be on screen without scrolling, per workflow tab (its main action last)
CRITICAL = {
    "suction": ["#state", "#btn-abort", "#live-err", "#live-theta", "#btn-suction-start"],
    "trajectory": ["#state", "#btn-abort", "#live-err", "#live-theta", "#btn-traj-run"],
    "recordings": ["#state", "#btn-abort", "#live-err", "#live-theta", "#btn-rec-refresh"],
}
SERVER_CONTROLS = [
    "#btn-enable",
    "#btn-capture",
    "#btn-traj-preview",
    '[data-jog="1,0,0"]',
    "#img-file",
    "#grid-u",
    "#flow",
    "#btn-rec-refresh",
    "#traj-name",
]


def open_page(browser, url, w, h, *, scene=False):
    ctx = browser.new_context(viewport={"width": w, "height": h})
    if not scene:  # software WebGL is slow on CI: only the scene test loads it
        ctx.add_init_script("try { localStorage.setItem('vertip.scene', 'off') } catch (e) {}")
    page = ctx.new_page()
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(url)
    page.wait_for_function(f"{STATE} !== 'UNKNOWN'", timeout=30000)
    return ctx, page


def on_screen(page, sel) -> dict:
    """Box of ``sel`` and whether it is visible in the viewport and not covered by anything else."""
    return page.evaluate(
        """(sel) => {
      const e = document.querySelector(sel); const r = e.getBoundingClientRect();
      const cx = r.left + r.width / 2, cy = r.top + r.height / 2;
      const top = document.elementFromPoint(cx, cy);
      return { x: r.left, y: r.top, w: r.width, h: r.height, vw: innerWidth, vh: innerHeight,
               inView: r.width > 0 && r.height > 0 && r.left >= 0 && r.top >= 0 &&
                       r.right <= innerWidth && r.bottom <= innerHeight,
               uncovered: !!top && (top === e || e.contains(top) || (e.tagName === 'INPUT' && top.contains(e))),
               pageScrolls: document.scrollingElement.scrollHeight > innerHeight + 1 };
    }""",
        sel,
    )


@pytest.mark.parametrize("size", SIZES, ids=lambda s: f"{s[0]}x{s[1]}")
def test_critical_controls_are_on_screen_without_scrolling(browser, console, shots, size):
    w, h = size
    ctx, page = open_page(browser, console.url, w, h)
    page.wait_for_function("window.vertip.tick", timeout=15000)
    for tab, sels in CRITICAL.items():
        page.click(f"#tab-{tab}")
        page.wait_for_timeout(200)
        for sel in sels:
            b = on_screen(page, sel)
            assert b["inView"] and b["uncovered"], f"{w}x{h} {tab}: {sel} not visible: {b}"
        assert not on_screen(page, "#btn-abort")["pageScrolls"], "the page itself must not scroll"
        shots(page, f"{w}x{h}-{tab}")
    # the live tip error and angle are numbers in the header
    page.wait_for_function("/\\d/.test(document.getElementById('live-theta').textContent)", timeout=10000)
    # the jog pad is on screen too, and at 1920x1080 the 3-D view takes the space
    assert on_screen(page, '[data-jog="1,0,0"]')["inView"]
    scene = on_screen(page, ".scene-box")
    if w >= 1920:
        assert scene["w"] >= 0.4 * w and scene["h"] >= 0.4 * h, scene
    else:
        assert scene["w"] >= 400 and scene["h"] >= 180, scene
    assert not page.errors, page.errors
    ctx.close()


def soft_shot(shots, page, step):
    """A screenshot of the live software-WebGL scene is an artifact, not an assertion: on a
    starved machine Chromium may not produce a frame in time."""
    try:
        shots(page, step)
    except Exception as exc:  # playwright TimeoutError
        print(f"screenshot {step} skipped: {exc}")


def test_scene_panel_maximises_framed_with_vivid_header(browser, console, shots):
    ctx, page = open_page(browser, console.url, 1920, 1080, scene=True)
    src = page.get_attribute("#scene", "src") or ""
    assert "initialCameraPosition=" in src and "initialCameraLookAt=" in src  # framed on the robot
    frame = on_screen(page, "#scene")
    box = on_screen(page, ".scene-box")
    assert frame["w"] > box["w"] + 600  # viser's panel and notices lie outside the visible box
    assert abs((frame["x"] + frame["w"] / 2) - (box["x"] + box["w"] / 2)) < 2  # the robot stays centred
    page.wait_for_selector("#scene-msg", state="hidden", timeout=30000)
    page.wait_for_timeout(8000)  # software WebGL fades the scene in
    soft_shot(shots, page, "framed")
    page.click("#btn-scene-max")
    page.wait_for_function("document.body.hasAttribute('data-scene-max')")
    big = on_screen(page, ".scene")
    header = on_screen(page, "header.top")
    assert big["w"] >= 1920 - 2 and big["y"] >= header["y"] + header["h"] - 1 and big["y"] + big["h"] >= 1080 - 2, big
    for sel in ("#state", "#btn-abort", "#live-err", "#live-theta"):
        assert on_screen(page, sel)["uncovered"], sel
    assert page.get_attribute("#btn-scene-max", "aria-pressed") == "true"
    page.wait_for_timeout(3000)  # the scene re-renders at its new size
    soft_shot(shots, page, "maximised")
    page.click("#btn-scene-max")
    page.wait_for_function("!document.body.hasAttribute('data-scene-max')")
    assert on_screen(page, ".scene")["w"] < 1920 * 0.7
    page.wait_for_timeout(3000)
    soft_shot(shots, page, "restored")
    assert not page.errors, page.errors
    ctx.close()


# ---- connection state ---------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Restartable:
    """A `vertip serve` on a fixed port that the test kills and starts again (optionally with a new token)."""

    def __init__(self, tmp):
        self.tmp, self.port = tmp, free_port()
        self.c = None

    def start(self, token=TOKEN):
        self.c = start_console(self.tmp, "--port", str(self.port), "--no-viser", "--token", token, timeout_s=120.0)
        return self.c

    def kill(self):
        stop_console(self.c.proc)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = Restartable(tmp_path_factory.mktemp("restartable"))
    s.start()
    yield s
    s.kill()


@pytest.fixture(scope="module")
def watched(browser, server):
    """One page on the restartable server, with every request it (and its worker) sends logged."""
    ctx = browser.new_context(viewport={"width": 1280, "height": 720})
    reqs: list[tuple[float, str]] = []
    ctx.on("request", lambda r: reqs.append((time.monotonic(), r.url)))
    ctx.on("websocket", lambda ws: reqs.append((time.monotonic(), ws.url)))
    page = ctx.new_page()
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(server.c.url)
    page.wait_for_function("window.vertip && window.vertip.haveControl && window.vertip.conn === 'ok'", timeout=30000)
    page.reqs = reqs
    yield page
    ctx.close()


def api_requests(page, port, since):
    return [(t, u) for t, u in page.reqs if t >= since and urlsplit(u).port == port]


def test_killed_server_turns_the_page_disconnected_within_3_s_and_it_recovers(watched, server, shots):
    page = watched
    page.wait_for_function("document.getElementById('conn').dataset.health === 'ok'", timeout=10000)
    assert page.is_enabled("#btn-enable") or page.is_enabled("#btn-home") or page.is_enabled("#btn-disable")
    server.kill()
    t0 = time.monotonic()
    page.wait_for_function("document.body.dataset.conn === 'down'", timeout=3000)
    assert time.monotonic() - t0 < 3.0
    assert page.is_visible("#conn-banner") and "UNREACHABLE" in page.text_content("#conn-banner")
    for sel in SERVER_CONTROLS + ["#btn-home", "#btn-disable", "#btn-reset"]:
        assert page.is_disabled(sel), f"{sel} must be disabled while the server is unreachable"
    assert "no connection" in (page.get_attribute("#btn-enable", "title") or "")
    assert page.is_visible("#btn-abort") and page.is_visible("#abort-note")
    assert "cannot reach the robot" in page.text_content("#btn-abort")
    assert "You have control" not in page.text_content("#control")  # nothing claims a lease it cannot confirm
    assert "cannot be confirmed" in page.text_content("#control")
    shots(page, "server-down")
    # polling backs off: after a few failures the page asks every 5 s, not every second
    page.wait_for_timeout(9000)
    polls = [t for t, u in api_requests(page, server.port, t0) if "/api/status" in u]
    gaps = [b - a for a, b in zip(polls, polls[1:], strict=False)]
    assert len(polls) <= 6 and gaps and max(gaps) >= 3.5, (len(polls), gaps)
    # the server comes back: the page recovers on its own and re-takes the lease
    server.start()
    page.wait_for_function(
        "document.body.dataset.conn === 'ok' && window.vertip.haveControl && "
        "document.getElementById('conn').dataset.health === 'ok'",
        timeout=30000,
    )
    assert page.is_hidden("#conn-banner") and page.is_hidden("#abort-note")
    page.wait_for_function(f"{STATE} === 'DISABLED'", timeout=10000)  # a fresh server starts DISABLED
    assert page.is_enabled("#btn-enable") and page.is_disabled("#btn-home")  # gated by state again
    assert page.is_enabled("#btn-rec-refresh") and page.is_enabled("#img-file")
    shots(page, "server-back")
    assert not page.errors, page.errors


def test_stale_token_shows_the_gate_once_and_stops_all_requests(watched, server, shots):
    page = watched
    server.kill()
    page.wait_for_function("document.body.dataset.conn === 'down'", timeout=3000)
    server.start(token="a-new-token-after-restart-42")
    page.wait_for_selector("#gate", state="visible", timeout=30000)
    assert page.is_hidden("#app")
    reason = page.text_content("#gate-reason")
    assert "did not accept" in reason and "token" in reason
    page.wait_for_timeout(500)  # a request already in flight may still land
    t0 = time.monotonic()
    page.wait_for_timeout(10000)
    sent = api_requests(page, server.port, t0)
    assert sent == [], f"{len(sent)} requests in 10 s after the token was refused: {sent[:5]}"
    assert page.evaluate("window.vertip.stopped") is True
    shots(page, "stale-token-gate")
    # the new token gets the operator back in
    page.fill("#gate-token", "a-new-token-after-restart-42")
    page.click("#gate-form button[type=submit]")
    page.wait_for_function("window.vertip && window.vertip.conn === 'ok'", timeout=30000)
    assert not page.errors, page.errors
