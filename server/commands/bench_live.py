"""`vertip bench suction` live section: the paper's single pass vs the default live mode per
field scene (core/suction/live.py: the nozzle follows the commanded path through a lag on the
field model; the product's control step is not in this loop), plus the live endoscope stream's
fps and glass-to-glass latency measured over HTTP on a running simulated console."""

from __future__ import annotations

import socket
import threading
import time

import numpy as np

from vertip.core.metrics import percentile

LIVE_KEYS = (
    "path_over_blood_fraction",
    "coverage_fraction",
    "time_to_clear_s",
    "removed_fraction",
    "immersion_fraction",
    "pump_on_s",
    "air_exposure_s",
    "tissue_contacts",
    "tissue_contact_s",
    "replans",
    "measured_remaining_fraction",
    "duration_s",
)


def live_scenes(scenes: list[str], *, t_max_s: float, flow_ml_min: float = 80.0) -> dict:
    """Run each field scene in paper and live suction modes for at most ``t_max_s`` s at ``flow_ml_min`` (ml/min);
    returns per-scene outcomes and wall times (s)."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.suction import PlaneHomography
    from vertip.core.suction.field_scenes import make_field_scene
    from vertip.core.suction.live import LiveConfig, run_live

    z = DEFAULT_GEOMETRY.work_plane_z_mm
    s = 0.25  # the sim endoscope: 0.25 mm/px, principal point at the image centre
    hom = PlaneHomography(np.array([[s, 0, -319.5 * s], [0, s, -239.5 * s], [0, 0, 1.0]]))
    out = {}
    for name in scenes:
        row = {}
        for mode in ("paper", "live"):
            t0 = time.perf_counter()
            r = run_live(
                make_field_scene(name),
                hom,
                work_plane_z_mm=z,
                config=LiveConfig(mode=mode, t_max_s=t_max_s, flow_ml_min=flow_ml_min),
            )
            d = r.summary()
            row[mode] = {k: d.get(k) for k in LIVE_KEYS}
            row[mode]["events"] = r.events[:20]
            row[mode]["wall_s"] = round(time.perf_counter() - t0, 1)
        out[name] = row
    return out


def _free_port() -> int:
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        return sk.getsockname()[1]


def stream_stats(frames: int = 60, warmup: int = 5) -> dict:
    """Run a simulated console (uvicorn, 127.0.0.1, a free port), read ``frames`` MJPEG parts
    and decode them; latency = decoded - captured on the same monotonic clock."""
    import cv2
    import httpx
    import uvicorn

    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    token = "bench-token"
    port = _free_port()
    app = create_app(ServerConfig(viser=False, token=token, planner_process=False, rate_hz=20))
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run, name="bench-uvicorn", daemon=True)
    th.start()
    try:
        for _ in range(200):
            if server.started:
                break
            time.sleep(0.05)
        lat, times = [], []
        url = f"http://127.0.0.1:{port}/api/endoscope/stream.mjpg?frames={frames + warmup}"
        with httpx.stream("GET", url, headers={"Authorization": f"Bearer {token}"}, timeout=30) as r:
            r.raise_for_status()
            buf = b""
            n = 0
            for chunk in r.iter_bytes():
                buf += chunk
                while True:
                    h_end = buf.find(b"\r\n\r\n")
                    if h_end < 0:
                        break
                    head = buf[:h_end].decode("latin-1")
                    fields = dict(line.split(": ", 1) for line in head.split("\r\n") if ": " in line)
                    size = int(fields["Content-Length"])
                    if len(buf) < h_end + 4 + size + 2:
                        break
                    jpeg = buf[h_end + 4 : h_end + 4 + size]
                    buf = buf[h_end + 4 + size + 2 :]
                    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
                    now = time.monotonic()
                    n += 1
                    if n > warmup and img is not None:
                        lat.append(now - float(fields["X-Capture-S"]))
                        times.append(now)
        fps = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else None
        p50, p95 = percentile(lat, 50), percentile(lat, 95)  # None when no frame arrived
        return {
            "frames": len(lat),
            "fps": None if fps is None else round(fps, 2),
            "latency_p50_ms": None if p50 is None else round(1e3 * p50, 1),
            "latency_p95_ms": None if p95 is None else round(1e3 * p95, 1),
            "size": "640x480",
            "note": "capture (sim render) -> overlays -> JPEG -> HTTP -> decoded, one clock",
        }
    finally:
        server.should_exit = True
        th.join(timeout=10)
