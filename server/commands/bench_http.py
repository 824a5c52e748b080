"""Keep-alive REST latency of the served console (`vertip serve` in a child process).

Starts the product as an operator would (``python -m vertip.server.cli serve --port 0``, the
simulated rig, its control process; the token through ``VERTIP_TOKEN``, not argv), reads the URL
it prints, then times ``--requests`` requests per run on one kept-alive HTTP/1.1 connection
(``http.client``: headers and body in one send, so the client adds no Nagle wait of its own):

- ``POST /api/control/heartbeat`` (a small JSON body and answer: the case the delayed ACK hit),
- ``GET /api/status``.

Prints p50/p95/max per run and kind and the load average before and after (the machine may be
shared: say so next to the figure). A p50 near 40 ms means the delayed ACK is back (a listening
socket without TCP_NODELAY on its connections, see ``serve.listen_socket``).
"""

from __future__ import annotations

import argparse
import http.client
import os
import re
import secrets
import statistics
import subprocess
import sys
import tempfile
import time

URL_RE = re.compile(r"open: http://([^/:]+):(\d+)/")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    p.add_argument("--requests", type=int, default=200, help="requests per kind and run (after 10 warm-up)")
    p.add_argument("--runs", type=int, default=3, help="runs (each on a fresh kept-alive connection)")
    p.add_argument(
        "--start-timeout-s", type=float, default=120.0, help="longest wait for `vertip serve` to print its URL"
    )
    p.add_argument("--viser", action="store_true", help="also start the 3-D scene server (off by default)")


def _stats(ms: list[float]) -> dict[str, float]:
    s = sorted(ms)
    return {
        "p50_ms": round(statistics.median(s), 3),
        "p95_ms": round(s[int(0.95 * (len(s) - 1))], 3),
        "max_ms": round(s[-1], 3),
        "n": len(s),
    }


def _start(args: argparse.Namespace, token: str, rec_dir: str) -> tuple[subprocess.Popen[str], str, int]:
    cmd = [sys.executable, "-m", "vertip.server.cli", "serve", "--port", "0", "--recordings", rec_dir]
    if not args.viser:
        cmd.append("--no-viser")
    env = {**os.environ, "VERTIP_TOKEN": token}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    return _await_url(proc, args.start_timeout_s)


def _await_url(proc: subprocess.Popen[str], timeout_s: float) -> tuple[subprocess.Popen[str], str, int]:
    if proc.stdout is None:
        raise RuntimeError("the server was started without a stdout pipe")
    t_end = time.monotonic() + timeout_s
    lines = []
    while time.monotonic() < t_end:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = URL_RE.search(line)
        if m:
            return proc, m.group(1), int(m.group(2))
    proc.kill()
    proc.wait(10)
    raise RuntimeError("the server did not print its URL:\n" + "".join(lines[-20:]))


# The floor on this machine at this moment: a bare ASGI app on the same uvicorn and listening
# socket as the console, in its own process (what scheduling and the HTTP stack alone cost).
_FLOOR = """
import asyncio, sys, uvicorn
from vertip.server.commands.serve import listen_socket
async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    while (await receive()).get("more_body"):
        pass
    await send({"type": "http.response.start", "status": 200, "headers": [(b"content-type", b"application/json")]})
    await send({"type": "http.response.body", "body": b"{}"})
sock = listen_socket("127.0.0.1", 0)
sock.listen(128)
print("open: http://127.0.0.1:%d/" % sock.getsockname()[1], flush=True)
server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
asyncio.run(server.serve(sockets=[sock]))
"""


def _start_floor(args: argparse.Namespace) -> tuple[subprocess.Popen[str], str, int]:
    proc = subprocess.Popen([sys.executable, "-c", _FLOOR], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return _await_url(proc, args.start_timeout_s)


def _stop(proc: subprocess.Popen[str]) -> None:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(10)


def _time_run(host: str, port: int, token: str, n: int) -> dict[str, dict[str, float]]:
    conn = http.client.HTTPConnection(host, port, timeout=30)
    auth = {"Authorization": f"Bearer {token}", "Host": f"{host}:{port}"}
    out: dict[str, list[float]] = {"POST /api/control/heartbeat": [], "GET /api/status": []}
    body = b"{}"
    try:
        for i in range(n + 10):
            for kind in out:
                method, path = kind.split(" ")
                headers = dict(auth, **({"Content-Type": "application/json"} if method == "POST" else {}))
                t0 = time.perf_counter()
                conn.request(method, path, body=body if method == "POST" else None, headers=headers)
                r = conn.getresponse()
                data = r.read()
                dt = (time.perf_counter() - t0) * 1e3
                if r.status != 200:
                    raise RuntimeError(f"{kind} -> {r.status}: {data[:200]!r}")
                if r.getheader("Connection", "").lower() == "close":
                    raise RuntimeError(f"{kind}: the server closed the kept-alive connection")
                if i >= 10:
                    out[kind].append(dt)
    finally:
        conn.close()
    return {k: _stats(v) for k, v in out.items()}


def run(args: argparse.Namespace) -> dict:
    """Start `vertip serve` (simulated rig) and a bare server floor, time keep-alive REST requests on each; returns the
    JSON report (latencies in ms)."""
    token = secrets.token_urlsafe(24)
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="vertip-bench-http-") as rec:
        n, n_runs = max(10, int(args.requests)), max(1, int(args.runs))
        proc, host, port = _start(args, token, rec)
        try:
            runs = [_time_run(host, port, token, n) for _ in range(n_runs)]
        finally:
            _stop(proc)
        proc, host, port = _start_floor(args)
        try:
            floor = [_time_run(host, port, token, n) for _ in range(n_runs)]
        finally:
            _stop(proc)
    kinds = list(runs[0])
    return {
        "what": "keep-alive REST latency of `vertip serve` (simulated rig, control process), one connection per run",
        "cpus": os.cpu_count(),
        "loadavg_1_5_15_before": [round(x, 2) for x in load_before],
        "loadavg_1_5_15_after": [round(x, 2) for x in os.getloadavg()],
        "runs": runs,
        "p50_ms_per_run": {k: [r[k]["p50_ms"] for r in runs] for k in kinds},
        "floor_p50_ms_per_run": {k: [r[k]["p50_ms"] for r in floor] for k in kinds},
        "floor": "the same requests to a bare ASGI app on the same uvicorn and socket, in its own process, "
        "right after: what this machine's scheduling and the HTTP stack cost now",
        "target": "p50 < 5 ms (issue 12); ~40 ms would be the delayed ACK without TCP_NODELAY",
    }
