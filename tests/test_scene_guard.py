"""The viser scene port is reachable only through the console's scene URL (it carries the scene
key), only on loopback names, and its WebSocket only from its own page (issue 12)."""

import httpx
import pytest
import viser
import websockets.sync.client as wsc

from vertip.core.config import RobotGeometry
from vertip.server.scene import Scene
from vertip.server.scene_guard import check


class H(dict):
    def get(self, k, d=None):
        return super().get(k, d)


def test_check_rules():
    ok = H(Host="127.0.0.1:9", Origin="http://localhost:9")
    assert check("/s/abc/", ok, "abc", websocket=True) == (None, "/")
    assert check("/s/abc", ok, "abc", websocket=True) == (None, "/")
    assert check("/s/abc/x.js?v=1", ok, "abc", websocket=False) == (None, "/x.js?v=1")
    assert check("/s/abd/", ok, "abc", websocket=False)[0]  # wrong key
    assert check("/s/abcd/", ok, "abc", websocket=False)[0]  # a longer key is not this one
    assert check("/", ok, "abc", websocket=False)[0]
    assert check("/s/abc/", H(Host="evil.example:9"), "abc", websocket=False)[0]  # DNS rebinding
    assert check("/s/abc/", H(Host="127.0.0.1:9", Origin="http://evil.example"), "abc", websocket=True)[0]
    assert check("/s/abc/", H(Host="127.0.0.1:9"), "abc", websocket=True)[0]  # no Origin on an upgrade


@pytest.fixture(scope="module")
def scene():
    s = Scene(RobotGeometry())
    yield s
    s.server.stop()


def test_the_scene_page_and_socket_need_the_key_a_loopback_host_and_their_own_origin(scene):
    base = f"http://127.0.0.1:{scene.port}"
    assert "/s/" + scene.secret + "/" in scene.url
    page = httpx.get(scene.url, timeout=10)
    assert page.status_code == 200 and b"<html" in page.content[:2000].lower()
    assert httpx.get(base + "/", timeout=10).status_code == 403
    assert httpx.get(scene.url, headers={"Host": f"evil.example:{scene.port}"}, timeout=10).status_code == 403
    proto = f"viser-v{viser.__version__}"
    ws = scene.url.split("?")[0].replace("http://", "ws://").rstrip("/")
    with wsc.connect(ws, subprotocols=[proto], origin=f"http://localhost:{scene.port}", open_timeout=10) as c:
        c.send(b"")  # accepted (the scene's own page)
    for url, origin in (
        (ws, "http://evil.example"),
        (f"ws://127.0.0.1:{scene.port}", f"http://127.0.0.1:{scene.port}"),
    ):
        with pytest.raises(Exception, match="403"):
            wsc.connect(url, subprotocols=[proto], origin=origin, open_timeout=10)
