"""Live endoscope stream and the simulated field's reset over the API (real simulator)."""

import asyncio

import cv2
import numpy as np
from fakes import running_app, running_sim_app


def test_field_reset_named_scenes_and_the_live_view(tmp_path):
    async def main():
        async with running_sim_app(tmp_path) as c:
            r = await c.get("/api/suction/field")
            assert r.status_code == 200
            names = [s["name"] for s in r.json()["scenes"]]
            assert {"pool", "bleed_20", "pulsatile", "island"} <= set(names)
            r = await c.post("/api/suction/field/reset", json={"scene": "bleed_20"})
            assert r.status_code == 200 and r.json()["truth"]["sources"][0]["rate_ml_min"] == 20.0
            r = await c.post("/api/suction/field/reset", json={"scene": "nope"})
            assert r.status_code == 422 and "pool" in r.json()["detail"]
            r = await c.get("/api/endoscope/frame.jpg")
            assert r.status_code == 200 and r.content[:2] == b"\xff\xd8"
            img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (480, 640, 3)
            # the view shows the field's blood (dark red) and a measurement arrives within a second or two
            for _ in range(60):
                st = (await c.get("/api/endoscope/status")).json()
                if st["measurement"] is not None:
                    break
                await asyncio.sleep(0.1)
            assert st["measurement"]["area_mm2"] > 500  # the scene's pool is ~1000 mm^2
            async with c.stream("GET", "/api/endoscope/stream.mjpg?frames=3") as s:
                assert s.headers["content-type"].startswith("multipart/x-mixed-replace")
                body = b"".join([b async for b in s.aiter_bytes()])
            assert body.count(b"Content-Type: image/jpeg") == 3 and b"X-Capture-S: " in body
            c.app.state.ctx.endoscope_hub.close()

    asyncio.run(main())


def test_no_endoscope_no_field_says_so(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            r = await c.get("/api/suction/field")
            assert r.status_code == 404 and "simulated" in r.json()["detail"]

    asyncio.run(main())
