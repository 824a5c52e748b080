"""Suction endpoints: upload limits and bad files, calibration, plan, level-following start (simulator)."""

import asyncio
import time

import cv2
import numpy as np
from fakes import ready, running_app, running_sim_app, wait_state

from vertip.core.suction.scenes import make_scene


def _png(rgb):
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return buf.tobytes()


def test_upload_limits_and_bad_files_store_nothing(tmp_path):
    async def main():
        async with running_app(tmp_path, max_image_bytes=200_000) as c:

            def store():
                return len(getattr(c.app.state.ctx.suction, "images", {}) or {})

            r = await c.post("/api/suction/image", files={"file": ("x.png", b"not an image at all", "image/png")})
            assert r.status_code == 415, r.text
            r = await c.post("/api/suction/image", files={"file": ("x.png", b"", "image/png")})
            assert r.status_code in (415, 422)
            big = np.random.default_rng(0).integers(0, 255, (600, 600, 3), dtype=np.uint8)
            r = await c.post("/api/suction/image", files={"file": ("big.png", _png(big), "image/png")})
            assert r.status_code == 413
            assert store() == 0
            sc = make_scene(1, size=(320, 240))
            r = await c.post("/api/suction/image", files={"file": ("s.png", _png(sc.image_rgb), "image/png")})
            assert r.status_code == 201 and r.json()["width"] == 320 and r.json()["calibrated"] is False
            iid = r.json()["image_id"]
            r = await c.post("/api/suction/image", content=_png(sc.image_rgb), headers={"content-type": "image/png"})
            assert r.status_code == 201  # raw body works too
            # uncalibrated: pixel preview only, start refused
            m = sc.pool_masks[0]
            v, u = np.argwhere(m)[len(np.argwhere(m)) // 2]
            r = await c.post("/api/suction/plan", json={"image_id": iid, "seed_px": [float(u), float(v)]})
            assert r.status_code == 200, r.text
            plan = r.json()
            assert plan["path_rcm_mm"] is None and any("calibrat" in w for w in plan["warnings"])
            await ready(c)
            r = await c.post("/api/suction/start", json={"plan_id": plan["plan_id"]})
            assert r.status_code == 422 and "calibration" in r.json()["detail"]
            assert (await c.get("/api/status")).json()["state"] == "READY"
            r = await c.post(
                "/api/suction/calibration",
                json={
                    "image_id": iid,
                    "pixels": [[0, 0], [1, 1], [2, 2], [3, 3]],
                    "rcm_mm": [[0, 0], [1, 1], [2, 2], [3, 3]],
                },
            )
            assert r.status_code == 422  # collinear
            px = [[0, 0], [320, 0], [320, 240], [0, 240]]
            mm = [[-40, -30], [40, -30], [40, 30], [-40, 30]]
            r = await c.post("/api/suction/calibration", json={"image_id": iid, "pixels": px, "rcm_mm": mm})
            assert r.status_code == 200 and r.json()["reprojection_error_px"] < 1e-6
            r = await c.post("/api/suction/calibration", json={"pixels": px[:3], "rcm_mm": mm[:3]})
            assert r.status_code == 422
            r = await c.post("/api/suction/plan", json={"image_id": iid, "seed_px": [float(u), float(v)]})
            assert r.status_code == 200 and r.json()["path_rcm_mm"] is not None
            assert r.json()["area_mm2"] > 0
            r = await c.post("/api/suction/plan", json={"image_id": "i999", "seed_px": [1, 1]})
            assert r.status_code == 404
            r = await c.post(
                "/api/suction/plan", json={"image_id": iid, "polygon_px": [[0, 0], [10, 10], [10, 0], [0, 10]]}
            )
            assert r.status_code == 422  # self-intersecting polygon
            r = await c.get(f"/api/suction/image/{iid}?overlay=1")
            assert r.status_code == 200 and r.content[:4] == b"\x89PNG"

    asyncio.run(main())


def test_simulated_capture_plan_and_suction_run(tmp_path):
    """The real simulator: the endoscope comes calibrated; the pump runs only while sucking."""

    async def main():
        # camera_stale_s: this test is about the suction path, not the camera watchdog (tested in
        # test_server_sim); on a shared, loaded machine the sim camera thread misses 0.5 s.
        async with running_sim_app(tmp_path, camera_stale_s=3.0) as c:
            app = c.app
            await c.post("/api/enable")
            await c.post("/api/home")
            r = await c.post("/api/suction/capture")
            assert r.status_code == 201 and r.json()["calibrated"] is True
            iid = r.json()["image_id"]
            pool = app.state.ctx.pool
            ((u, v),) = pool.hom.to_image(np.array([[22.0, 12.0]]))
            r = await c.post("/api/suction/plan", json={"image_id": iid, "seed_px": [float(u), float(v)]})
            assert r.status_code == 200, r.text
            plan = r.json()
            assert plan["reachable_fraction"] > 0.99 and plan["path_rcm_mm"]
            await wait_state(c, "READY", timeout_s=20)
            r = await c.post("/api/suction/start", json={"plan_id": plan["plan_id"], "speed_mm_s": 30})
            assert r.status_code == 201, r.text
            rid = r.json()["run_id"]
            pump_seen = False
            # a wall-clock bound, not a poll count: the 16 s path plus approach ran past 300 polls
            # on a loaded CI machine (the loop's real time stretches there, the run does not fail)
            deadline = time.monotonic() + 90.0
            while time.monotonic() < deadline:
                info = (await c.get(f"/api/runs/{rid}")).json()
                pump_seen |= bool((await c.get("/api/status")).json()["pump_on"])
                if info["state"] != "running":
                    break
                await asyncio.sleep(0.05)
            assert info["state"] == "done" and pump_seen, (info, (await c.get("/api/status")).json().get("fault"))
            # the run's progress comes from the blood measured on the endoscope frames, not the simulator
            assert info["suction"]["measured_area_mm2"] >= 0 and "fraction_removed" in info["suction"]
            assert pool.truth()["removed_fraction"] > 0.5  # ground truth: the field did drain
            st = (await c.get("/api/status")).json()
            assert st["pump_on"] is False
            # None: follow the whole path even when clear
            r = await c.post("/api/suction/field/reset", json={"scene": "pool"})
            assert r.status_code == 200 and r.json()["truth"]["removed_fraction"] == 0.0
            r = await c.post(
                "/api/suction/start", json={"plan_id": plan["plan_id"], "speed_mm_s": 30, "stop_when_cleared": None}
            )
            assert r.status_code == 201, r.text
            rid = r.json()["run_id"]
            for _ in range(600):
                info = (await c.get(f"/api/runs/{rid}")).json()
                if info["state"] != "running":
                    break
                await asyncio.sleep(0.05)
            assert info["state"] == "done" and info["t_s"] >= info["duration_s"] - 0.1
            r = await c.post("/api/suction/start", json={"plan_id": plan["plan_id"], "stop_when_cleared": 1.5})
            assert r.status_code == 422 and "stop_when_cleared" in r.text

    asyncio.run(main())


def test_big_image_goes_to_the_planner_process_through_shared_memory(tmp_path):
    import concurrent.futures
    import os

    from vertip.server.api.suction import plan_from_shared, planner
    from vertip.server.models import PlanRequest

    sc = make_scene(3, size=(1600, 1200))  # 5.8 MB RGB: over the sharing threshold
    m = sc.pool_masks[0]
    ys, xs = np.nonzero(m)
    seed = [float(xs[len(xs) // 2]), float(ys[len(ys) // 2])]
    ok, png = cv2.imencode(".png", cv2.cvtColor(sc.image_rgb, cv2.COLOR_RGB2BGR))

    async def main():
        async with running_sim_app(tmp_path, planner_process=True) as c:
            r = await c.post("/api/suction/image", files={"file": ("big.png", png.tobytes(), "image/png")})
            assert r.status_code == 201, r.text
            ctx = c.app.state.ctx
            im = ctx.suction.images[r.json()["image_id"]]
            name = im["shared"].spec()[0]
            assert os.path.exists(f"/dev/shm/{name}")
            assert isinstance(planner(ctx), concurrent.futures.ProcessPoolExecutor)  # so plan_image shares
            r = await c.post("/api/suction/plan", json={"image_id": r.json()["image_id"], "seed_px": seed})
            assert r.status_code == 200, r.text
            assert r.json()["coverage"] > 0.9 and len(r.json()["path_px"]) > 10
            # the worker's side, here in-process: it maps the same pixels by name and plans the same path
            body = PlanRequest(image_id="x", seed_px=seed)
            same = plan_from_shared(ctx.config.geometry, im["shared"].spec(), im["calibration"], body)
            assert same["path_px"] == r.json()["path_px"]
            return name

    name = asyncio.run(main())
    assert not os.path.exists(f"/dev/shm/{name}")  # unlinked when the console stopped


def test_a_run_on_the_simulated_field_never_sends_the_tip_into_its_tissue():
    """The plan's level-following schedule assumes flat tissue at the work plane; the simulated
    field's container rises above it (floor 0 is its deepest point). With the field's tissue map
    (SimField.tissue_map, the scan of the empty site) the run's points stay a floor margin above the
    highest tissue under the opening; without one the schedule is used as planned (hardware)."""
    from vertip.core.config import DEFAULT_GEOMETRY as G
    from vertip.core.suction import PlaneHomography
    from vertip.core.suction.field import highest_tissue_mm
    from vertip.core.suction.field_scenes import FieldRenderer, make_field_scene
    from vertip.server.models import PlanRequest, SuctionStartRequest
    from vertip.server.suction_adapter import make_plan, make_suction_spec

    s = 0.25
    hom = PlaneHomography(np.array([[s, 0, -319.5 * s], [0, s, -239.5 * s], [0, 0, 1.0]]))
    f = make_field_scene("pool")
    rgb = FieldRenderer(f, hom).render(f.depth_mm, None)
    ((u, v),) = hom.to_image(np.array([[22.0, 12.0]]))
    plan_d = make_plan(G, {"rgb": rgb, "calibration": hom}, PlanRequest(image_id="i", seed_px=[float(u), float(v)]))
    body = SuctionStartRequest(plan_id="s")
    tissue = {"floor_mm": f.floor_mm, "origin_mm": f.origin_mm, "cell_mm": f.cell_mm}

    def clearance(spec):
        top = highest_tissue_mm(f.floor_mm, f.origin_mm, f.cell_mm, spec.points_mm[:, :2], G.suction_channel_mm)
        return (G.work_plane_z_mm - top) - spec.points_mm[:, 2]  # > 0: above the tissue

    flat = make_suction_spec(G, plan_d, body, "c")
    assert (clearance(flat) <= 0).mean() > 0.5  # as planned: mostly inside the tissue (measured 95 %)
    safe = make_suction_spec(G, plan_d, body, "c", tissue_map=tissue)
    assert clearance(safe).min() >= 0.5 - 1e-9
    assert safe.meta["raised_over_tissue_points"] > 0 and flat.meta["raised_over_tissue_points"] == 0
    keep = clearance(flat) > 0.5  # where the schedule was clear of the tissue it is unchanged
    assert np.allclose(safe.points_mm[keep], flat.points_mm[keep])
