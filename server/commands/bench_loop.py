"""Control loop under load: period, missed ticks, compute, abort and telemetry latency.

Starts `vertip serve` (simulated rig, viser on; the control loop in its own process) on a free
loopback port. This process keeps a trajectory run going (aborting and restarting it to measure
abort latency) and reads 20 telemetry WebSocket streams; a second process sends 100 status
requests per second and one suction upload + plan of a 4K image (so the load generator's own
client work never delays the telemetry receivers). Telemetry latency is client receive time
minus the tick's start (wall_s), so it includes the tick's compute. Bounded; loopback only.
"""

from __future__ import annotations

import asyncio
import json
import math
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

from vertip.core.metrics import percentile

TOKEN = "bench-loop-token"
_HEAD = re.compile(r'\{"type":"tick","replay":false,"tick":(\d+),"t_s":[^,]+,"wall_s":([0-9.eE+-]+)')


def add_arguments(p) -> None:
    """Add this bench's command-line options to ``p``."""
    p.add_argument("--rates", default="20,100", help="loop rates to test, Hz (comma separated)")
    p.add_argument("--duration", type=float, default=12.0, help="measurement seconds per rate")
    p.add_argument("--clients", type=int, default=20, help="telemetry WebSocket clients")
    p.add_argument("--status-rps", type=float, default=100.0, help="status requests per second")
    p.add_argument("--no-suction", action="store_true", help="skip the 4K suction plan")
    p.add_argument("--no-viser", action="store_true", help="run the console without the 3-D scene")
    p.add_argument(
        "--client-rate-hz",
        type=float,
        default=30.0,
        help="telemetry rate each viewer asks for (?rate_hz=; newest wins on the server)",
    )
    p.add_argument(
        "--cameras",
        default="auto",
        help="sim camera per rate, paired with --rates (e.g. 640x480@20,848x480@60); "
        "auto: 640x480@20 up to 20 Hz, 848x480@60 above",
    )


def _pct(a, q):
    return percentile(a, q, 3)


def _split_by_window(lat_ms, at_s, window) -> dict:
    """Telemetry latency p99 while the 4K upload + plan ran, and outside that window."""
    if not window or window[1] is None:
        return {}
    lat, at = np.asarray(lat_ms, float), np.asarray(at_s, float)
    inside = (at >= window[0]) & (at <= window[1])
    return {
        "p99_during_suction": _pct(lat[inside], 99),
        "p99_outside_suction": _pct(lat[~inside], 99),
        "suction_window_s": round(window[1] - window[0], 3),
    }


def _png_4k() -> tuple[bytes, list[float]]:
    """A generated 4K endoscope scene and a seed pixel inside its first blood pool."""
    import cv2

    try:
        from vertip.core.suction.scenes import make_scene

        sc = make_scene(7, size=(3840, 2160))
        rgb, m = sc.image_rgb, sc.pool_masks[0]
    except Exception:  # scene generator missing or changed: a synthetic red blob on tissue
        rgb = np.full((2160, 3840, 3), (200, 140, 120), np.uint8)
        cv2.circle(rgb, (1900, 1100), 500, (120, 10, 10), -1)
        m = np.zeros(rgb.shape[:2], bool)
        m[1090:1110, 1890:1910] = True
    d = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)
    v, u = np.unravel_index(int(np.argmax(d)), d.shape)
    ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    return png.tobytes(), [float(u), float(v)]


def _start_server(rate_hz: float, rec_dir: str, viser: bool, camera: str = "640x480@20"):
    cmd = [
        sys.executable,
        "-m",
        "vertip.server.cli",
        "serve",
        "--port",
        "0",
        "--rate-hz",
        str(rate_hz),
        "--token",
        TOKEN,
        "--recordings",
        rec_dir,
        "--camera",
        camera,
    ]
    if not viser:
        cmd.append("--no-viser")
    err = open(os.path.join(rec_dir, "server.stderr"), "w")
    # the console runs at the default priority, as `vertip serve` from a shell would
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=err, text=True, preexec_fn=lambda: os.setpriority(os.PRIO_PROCESS, 0, 0)
    )
    if proc.stdout is None:
        raise RuntimeError("the console was started without a stdout pipe")
    line = proc.stdout.readline()
    m = re.search(r"(http://127\.0\.0\.1:\d+)/\?token=", line)
    if not m:
        proc.kill()
        raise RuntimeError(f"console did not start: {line!r}")
    return proc, m.group(1)


async def _load(
    base: str, rps: float, duration_s: float, png: bytes | None, seed, lease: str | None = None
) -> tuple[list[float], dict]:
    import httpx

    hdr = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "bench"}
    if lease is not None:  # the suction upload and plan need the control lease, like every console action
        hdr["X-Lease"] = lease
    status_ms: list[float] = []
    suction: dict = {}
    async with httpx.AsyncClient(
        base_url=base, headers=hdr, timeout=60.0, limits=httpx.Limits(max_connections=40)
    ) as c:

        async def status_load():
            period = 1.0 / rps
            t_end = time.monotonic() + duration_s
            nxt = time.monotonic()
            pending = set()
            while time.monotonic() < t_end:

                async def one():
                    t0 = time.perf_counter()
                    await c.get("/api/status")
                    status_ms.append((time.perf_counter() - t0) * 1e3)

                pending.add(asyncio.create_task(one()))
                pending = {p for p in pending if not p.done()}
                nxt += period
                await asyncio.sleep(max(0.0, nxt - time.monotonic()))
            await asyncio.gather(*pending, return_exceptions=True)

        async def suction_job():
            if png is None:
                return
            await asyncio.sleep(1.0)
            t0 = time.perf_counter()
            suction["window_wall_s"] = [time.time(), None]
            r = await c.post("/api/suction/image", files={"file": ("scene4k.png", png, "image/png")})
            suction["bytes"] = len(png)
            suction["upload_status"] = r.status_code
            suction["upload_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
            if r.status_code == 201:
                iid = r.json()["image_id"]
                t0 = time.perf_counter()
                r = await c.post("/api/suction/plan", json={"image_id": iid, "seed_px": seed})
                suction["plan_status"] = r.status_code
                suction["plan_ms"] = round((time.perf_counter() - t0) * 1e3, 1)
            if r.status_code != 200:
                suction["plan_detail"] = r.json().get("detail")
            suction["window_wall_s"][1] = time.time()

        await asyncio.gather(status_load(), suction_job())
    return status_ms, suction


LOAD_NICE = 5  # the load generator yields the CPU to the telemetry receivers (the instrument)


def _load_process(base, rps, duration_s, png, seed, results, lease=None) -> None:
    try:
        os.setpriority(os.PRIO_PROCESS, 0, LOAD_NICE)
    except OSError:
        pass
    results.put(asyncio.run(_load(base, rps, duration_s, png, seed, lease)))


async def _bench_rate(
    rate_hz: float, args, png: bytes | None, seed: list[float] | None, camera: str = "640x480@20"
) -> dict:
    import httpx
    from websockets.asyncio.client import connect

    rec_dir = tempfile.mkdtemp(prefix="vertip-bench-")
    proc, base = _start_server(rate_hz, rec_dir, not args.no_viser, camera)
    ws_base = base.replace("http", "ws")
    hdr = {"Authorization": f"Bearer {TOKEN}", "X-Client-Id": "bench"}
    client_hz = min(float(args.client_rate_hz), rate_hz)
    # a viewer at client_hz gets one tick in rate/client_hz (rounded up): a longer step is a lost message
    max_step = math.ceil(rate_hz / client_hz - 1e-9)
    out: dict = {"rate_hz": rate_hz, "camera": camera, "load_average_1min_before": os.getloadavg()[0]}
    try:
        async with httpx.AsyncClient(
            base_url=base, headers=hdr, timeout=30.0, limits=httpx.Limits(max_connections=40)
        ) as c:
            got = await c.post("/api/control/acquire", json={"client_id": "bench", "name": "vertip bench loop"})
            if got.status_code != 200:
                raise RuntimeError(f"could not take the control lease: {got.status_code} {got.text}")
            lease = got.json()["lease"]
            c.headers["X-Lease"] = lease  # every moving request and heartbeat carries the lease secret
            await c.post("/api/enable")
            await c.post("/api/home")
            state = None
            for _ in range(400):  # homing lives on our heartbeat like every motion (dead-man)
                state = (await c.get("/api/status")).json()["state"]
                if state == "READY":
                    break
                await c.post("/api/control/heartbeat")
                await asyncio.sleep(0.05)
            if state != "READY":  # no run could start: every abort figure would be empty
                raise RuntimeError(f"the console did not home (state {state}): nothing to abort")
            stop = asyncio.Event()
            lat_ms: list[float] = []
            lat_at: list[float] = []
            ticks: list[dict] = []
            gaps = [0]
            received = [0] * args.clients

            async def ws_client(i: int):
                async with connect(f"{ws_base}/api/telemetry?token={TOKEN}&rate_hz={client_hz:g}", max_queue=64) as ws:
                    last = None
                    while not stop.is_set():
                        try:
                            raw = await asyncio.wait_for(ws.recv(), 1.0)
                        except TimeoutError:
                            continue
                        t_recv = time.time()
                        if not isinstance(raw, str):  # telemetry is text frames only
                            continue
                        if i != 0:  # light clients: read tick and wall_s from the message head only
                            h = _HEAD.match(raw)
                            if h is None:
                                continue
                            m = {"tick": int(h.group(1)), "wall_s": float(h.group(2))}
                        else:
                            m = json.loads(raw)
                            if m.get("type") != "tick" or m.get("replay"):
                                continue
                        lat_ms.append((t_recv - m["wall_s"]) * 1e3)
                        lat_at.append(t_recv)
                        if not stop.is_set():
                            received[i] += 1
                        if last is not None and m["tick"] - last > max_step:  # a slot of this viewer's rate lost
                            gaps[0] += max(1, round((m["tick"] - last) * client_hz / rate_hz) - 1)
                        last = m["tick"]
                        if i == 0:
                            ticks.append(m)
                        if i == 0 and len(ticks) % 10 == 0:
                            await ws.send(json.dumps({"type": "heartbeat", "lease": c.headers["X-Lease"]}))

            abort_rt_ms: list[float] = []
            runs = [0]
            refused: dict[str, int] = {}  # why a run did not start, with its count (reported)

            async def run_driver():
                while not stop.is_set():
                    r = await c.post("/api/runs", json={"name": "oval", "duration_s": 20.0})
                    if r.status_code != 201:
                        why = f"{r.status_code}: {r.text[:160]}"
                        refused[why] = refused.get(why, 0) + 1
                        if r.status_code == 409 and "X-Lease" in r.text:  # a starved API let the lease lapse
                            got = await c.post(
                                "/api/control/acquire", json={"client_id": "bench", "name": "vertip bench loop"}
                            )
                            if got.status_code == 200:
                                c.headers["X-Lease"] = got.json()["lease"]
                                refused["lease re-acquired"] = refused.get("lease re-acquired", 0) + 1
                        await asyncio.sleep(0.2)
                        continue
                    runs[0] += 1
                    await asyncio.sleep(2.0)
                    t0 = time.perf_counter()
                    r = await c.post("/api/abort", json={"reason": "bench"})
                    abort_rt_ms.append((time.perf_counter() - t0) * 1e3)
                    await asyncio.sleep(0.1)

            async def heartbeat():  # the runs live on it (dead-man): its own task, not a viewer's pace
                while not stop.is_set():
                    await c.post("/api/control/heartbeat")
                    await asyncio.sleep(0.25)

            st0 = (await c.get("/api/status")).json()["loop"]
            clients = [asyncio.create_task(ws_client(i)) for i in range(args.clients)]
            tasks = clients + [asyncio.create_task(run_driver()), asyncio.create_task(heartbeat())]
            # status polling and the 4K upload + plan come from another process: their client-side
            # work (httpx, multipart encoding) must not delay this process's telemetry receivers
            mp = multiprocessing.get_context("spawn")
            results = mp.Queue()
            load = mp.Process(
                target=_load_process, args=(base, args.status_rps, args.duration, png, seed, results, lease)
            )
            load.start()
            await asyncio.sleep(args.duration)
            stop.set()
            await asyncio.wait_for(asyncio.gather(*tasks, return_exceptions=True), 30.0)
            status_ms, suction = await asyncio.get_running_loop().run_in_executor(None, results.get, True, 120.0)
            load.join(10)
            st1_full = (await c.get("/api/status")).json()
            st1 = st1_full["loop"]
            await c.post("/api/abort", json={"reason": "bench end"})
        periods = [t["loop"]["period_ms"] for t in ticks if t["loop"]["period_ms"] is not None]
        compute = [t["loop"]["compute_ms"] for t in ticks]
        nominal = 1e3 / rate_hz
        err = np.abs(np.asarray(periods) - nominal)
        out.update(
            {
                "ticks_observed": len(ticks),
                "period_ms": {
                    "p50": _pct(periods, 50),
                    "p99": _pct(periods, 99),
                    "max": round(max(periods), 3) if periods else None,
                },
                "period_error_ms": {"p99": _pct(err, 99), "max": round(float(err.max()), 3) if err.size else None},
                "server_loop_stats": {
                    k: st1.get(k)
                    for k in (
                        "period_ms_p50",
                        "period_ms_p99",
                        "period_err_ms_p99",
                        "period_ms_max",
                        "compute_ms_p50",
                        "compute_ms_p99",
                        "compute_cpu_ms_p50",
                        "compute_cpu_ms_p99",
                        "compute_sim_ms_p50",
                        "compute_sim_ms_p99",
                        "compute_without_sim_ms_p50",
                        "compute_without_sim_ms_p99",
                        "compute_stages_ms",
                        "tick_to_sent_ms_p50",
                        "tick_to_sent_ms_p99",
                        "tick_to_api_ms_p50",
                        "tick_to_api_ms_p99",
                        "scheduling",
                        "gc",
                    )
                },
                "missed_ticks": st1["missed_ticks"] - st0["missed_ticks"],
                "overruns": st1["overruns"] - st0["overruns"],
                "compute_ms": {
                    "p50": _pct(compute, 50),
                    "p99": _pct(compute, 99),
                    "max": round(max(compute), 3) if compute else None,
                },
                "abort_latency_ms": {
                    "server_p50": st1.get("abort_ms_p50"),
                    "server_p99": st1.get("abort_ms_p99"),
                    "rest_roundtrip_p50": _pct(abort_rt_ms, 50),
                    "rest_roundtrip_p99": _pct(abort_rt_ms, 99),
                    "n": len(abort_rt_ms),
                    "tick_ms": round(nominal, 3),
                    "ticks_to_apply_max": st1.get("abort_ticks_max"),
                },
                "telemetry_latency_ms": {
                    "p50": _pct(lat_ms, 50),
                    "p99": _pct(lat_ms, 99),
                    "n": len(lat_ms),
                    "clients": args.clients,
                    "client_rate_hz": client_hz,
                    "lost_slots_at_client_rate": gaps[0],
                    "received_hz_min": round(min(received) / args.duration, 2),
                    "received_hz_median": round(float(np.median(received)) / args.duration, 2),
                    **_split_by_window(lat_ms, lat_at, (suction or {}).get("window_wall_s")),
                },
                "server_telemetry": st1_full.get("telemetry"),
                # how late the API process's event loop ran (a stall >= 25 ms costs 30 Hz viewers a slot)
                "api_event_loop": (st1_full.get("telemetry") or {}).get("event_loop"),
                "status_requests": {"n": len(status_ms), "p50_ms": _pct(status_ms, 50), "p99_ms": _pct(status_ms, 99)},
                "runs_started": runs[0],
                "runs_refused": refused,
                "suction": suction or None,
            }
        )
        out["load_average_1min_after"] = os.getloadavg()[0]
        tel = st1_full.get("telemetry") or {}
        out["targets"] = {
            "compute_p99_le_3ms": bool(st1.get("compute_ms_p99") is not None and st1["compute_ms_p99"] <= 3.0),
            # the same without the simulator's physics (run inside the sim devices' calls; a rig has none)
            "compute_without_sim_p99_le_3ms": bool(
                st1.get("compute_without_sim_ms_p99") is not None and st1["compute_without_sim_ms_p99"] <= 3.0
            ),
            "no_missed_ticks": out["missed_ticks"] == 0,
            "no_drops_at_client_rate": tel.get("dropped") == 0 and gaps[0] == 0,
            "viewer_latency_p99_le_50ms": bool(
                out["telemetry_latency_ms"]["p99"] is not None and out["telemetry_latency_ms"]["p99"] <= 50.0
            ),
            "abort_p99_le_10ms": bool(st1.get("abort_ms_p99") is not None and st1["abort_ms_p99"] <= 10.0),
        }
        out["targets_20hz"] = None
        if abs(rate_hz - 20.0) < 1e-9:
            out["targets_20hz"] = {
                "period_error_p99_le_5ms": bool(
                    out["period_error_ms"]["p99"] is not None and out["period_error_ms"]["p99"] <= 5.0
                ),
                "no_missed_ticks": out["missed_ticks"] == 0,
                "abort_within_one_tick": bool(st1.get("abort_ticks_max") is not None and st1["abort_ticks_max"] <= 1),
                "telemetry_p99_le_30ms": bool(
                    out["telemetry_latency_ms"]["p99"] is not None and out["telemetry_latency_ms"]["p99"] <= 30.0
                ),
            }
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
    return out


RECEIVER_NICE = -5  # the telemetry receivers are the instrument: ahead of the load generator (best effort)


def run(args) -> dict:
    """Run the console at each ``--rates`` Hz with telemetry clients, status requests and a 4K suction plan; returns
    tick timing and latency per rate. Raises SystemExit when ``--cameras`` does not pair with ``--rates``."""
    rates = [float(r) for r in str(args.rates).split(",") if r.strip()]
    try:
        os.setpriority(os.PRIO_PROCESS, 0, RECEIVER_NICE)
        receiver_nice = RECEIVER_NICE
    except OSError:
        receiver_nice = os.getpriority(os.PRIO_PROCESS, 0)
    load0 = os.getloadavg()[0]
    png, seed = (None, None) if args.no_suction else _png_4k()
    cams = [c.strip() for c in str(getattr(args, "cameras", "auto")).split(",") if c.strip()]
    if cams == ["auto"]:
        cams = ["640x480@20" if r <= 20 else "848x480@60" for r in rates]
    if len(cams) != len(rates):
        raise SystemExit(f"--cameras pairs with --rates: {len(cams)} cameras for {len(rates)} rates")
    results = [asyncio.run(_bench_rate(r, args, png, seed, cam)) for r, cam in zip(rates, cams, strict=False)]
    return {
        "bench": "loop",
        "duration_s_per_rate": args.duration,
        "cpus": os.cpu_count(),
        "load_generator_nice": LOAD_NICE,
        "receiver_nice": receiver_nice,
        "load_average_1min_before": load0,
        "load_average_1min_after": os.getloadavg()[0],
        "note": "numbers are only meaningful on an otherwise idle machine (load average well below cpus)",
        "results": results,
    }
