"""The viser scene follows the loop without blocking it, and offers nothing that moves the robot."""

import asyncio

import numpy as np
from fakes import ready, running_app

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.kinematics import forward
from vertip.server.scene import RING, backbone, tube_faces, tube_mesh, workspace_points


def test_backbone_ends_at_forward_kinematics_tips():
    psi = np.array([0.6, 0.4, 1.1, 0.4 + np.pi])
    pts, frames = backbone(DEFAULT_GEOMETRY, psi, 12.0)
    pose = forward(DEFAULT_GEOMETRY, psi, 12.0)
    assert np.allclose(pts[-1], pose.tip_mm) and np.allclose(frames[-1], pose.tip_rotation)
    v = tube_mesh(pts, frames, 4.5)
    assert v.shape == (len(pts) * RING, 3)
    assert np.allclose(np.linalg.norm(v[:RING] - pts[0], axis=1), 4.5)
    f = tube_faces(len(pts))
    assert f.max() < len(v) and f.shape[1] == 3
    ws = workspace_points(DEFAULT_GEOMETRY)
    assert ws.dtype == np.float32 and len(ws) > 100


def test_scene_updates_live_and_has_no_controls(tmp_path):
    async def main():
        async with running_app(tmp_path, viser=True, viser_port=0) as c:
            s = (await c.get("/api/status")).json()
            assert s["viser_url"].startswith("http://127.0.0.1:")
            scene = c.app.state.ctx.scene
            await ready(c)
            assert scene.viewer_count() == 0
            n0 = scene.updates
            await asyncio.sleep(1.0)
            assert scene.updates - n0 <= 3  # nobody watching: a trickle, not the loop rate
            scene.viewer_count = lambda: 1  # as if a browser had the 3-D view open
            await asyncio.sleep(0.6)  # the idle redraw's sleep ends
            await c.post("/api/runs", json={"name": "oval", "duration_s": 1.0})
            v0 = np.array(scene.tube.vertices)
            await asyncio.sleep(0.6)
            assert scene.updates > 3
            assert not np.allclose(np.array(scene.tube.vertices), v0)
            assert len(scene.trace) > 2 and scene.planned_h is not None
            assert not scene.server.gui._gui_input_handle_from_uuid  # no GUI inputs: nothing in viser moves the robot

    asyncio.run(main())


def test_scene_process_draws_coalesced_ticks_and_exits_with_its_owner():
    import time
    import urllib.request

    from vertip.server.scene_process import SceneProcess

    g = DEFAULT_GEOMETRY
    sp = SceneProcess(g, port=0, max_hz=20.0)
    try:
        assert sp.url.startswith("http://127.0.0.1:") and sp.alive()
        assert b"<html" in urllib.request.urlopen(sp.url, timeout=10).read(2000).lower()
        sp.set_planned_path(np.array([[0.0, 0.0, 170.0], [10.0, 0.0, 170.0], [10.0, 10.0, 170.0]]))
        sp.set_suction(np.array([[0.0, 0.0, 170.0], [5.0, 5.0, 170.0]]), np.zeros((4, 3)))
        t0 = time.monotonic()
        pushed = 0
        while time.monotonic() - t0 < 1.0:  # a 500 Hz producer: the proxy never blocks it
            psi = [0.3 + 0.2 * np.sin(pushed / 50), 0.2, 0.4, 0.2 + np.pi]
            tip = forward(g, np.asarray(psi), 5.0).tip_mm
            sp.push_tick(
                {
                    "psi_rad": psi,
                    "h_mm": 5.0,
                    "tip_mm": list(tip),
                    "desired_tip_mm": list(tip),
                    "seg_tips_mm": [list(tip), list(tip)],
                }
            )
            pushed += 1
            time.sleep(0.002)
        time.sleep(0.2)
        st = sp.stats()
        assert st["planned"] and st["suction"]
        assert 5 <= sp.sent_ticks <= 25 < pushed  # coalesced to the newest, at most ~max_hz
        assert st["updates"] >= 2 and st["trace_points"] >= 2
    finally:
        sp.close()
    assert not sp.alive()
