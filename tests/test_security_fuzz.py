"""Property-based fuzzing of the whole OpenAPI schema (schemathesis), bounded in time, and the
keep-alive latency of the served console (TCP_NODELAY).

Two phases on the fake rig: (A) a stranger holds the lease and the fuzzer has only the token:
nothing may move and the lease may not change hands; (B) the fuzzer holds the lease (its
X-Lease is put on every request): no 5xx, every 422 names its field, and no refused request
moves anything (a moving request that reaches the loop on a refused call must be refused there).
"""

import asyncio
import collections
import os
import shutil
import socket
import statistics
import threading
import time

import numpy as np
from fakes import TOKEN, make_fake
from security_fixtures import DEMO
from starlette.testclient import TestClient

AUTH = {"Authorization": f"Bearer {TOKEN}"}
BASE = "http://127.0.0.1:8000"
BUDGET_S = float(os.environ.get("VERTIP_FUZZ_BUDGET_S", "16"))  # both phases; passes go on until it is spent
PER_ROUND = 4  # examples per operation and mode in one round (each round has its own seed)
MOVING = {"enable", "home", "run", "jog", "resume", "reset"}


class Fuzz:
    def __init__(self, tc):
        self.tc = tc
        self.counts: collections.Counter = collections.Counter()
        self.violations: list[str] = []
        self.lease: str | None = None
        self.slowest: list[tuple[float, str]] = []  # (s, request): the three slowest answers
        self.request_s = 0.0  # wall time inside requests (the rest is schemathesis generating them)
        self.last = ""  # the last request sent
        self.covered: set[str] = set()  # operations fuzzed at least once
        self.op_s: collections.Counter = collections.Counter()  # wall time per operation and mode
        loop = tc.app.state.ctx.loop
        self.submitted: list = []
        real = loop.submit

        def submit(req, payload=None):
            fut = real(req, payload)
            self.submitted.append((str(getattr(req, "value", req)).lower(), fut))
            return fut

        loop.submit = submit

    def call(self, case) -> None:
        kw = case.as_transport_kwargs(base_url=BASE)
        headers = {**(kw.pop("headers", None) or {}), **AUTH}
        if self.lease is not None:
            headers["X-Lease"] = self.lease
        self.submitted.clear()
        try:
            req = self.tc.build_request(headers=headers, **kw)
            req.read()  # render the body here: a body httpx cannot build is the client's problem
        except (TypeError, AttributeError, ValueError, UnicodeEncodeError):
            # httpx cannot even build this request (e.g. a multipart "file" that is an int); the
            # app's own errors come back as 500 answers (raise_server_exceptions=False), not here
            self.counts["unsendable"] += 1
            return
        t0 = time.perf_counter()
        r = self.tc.send(req, stream=True)
        try:
            if r.headers.get("content-type", "").startswith("multipart/x-mixed-replace"):
                # the live MJPEG view is endless by design (an <img> keeps it open): take its first
                # part and hang up, as a browser leaving the page does; the server must end the stream
                first = next(r.iter_raw(), b"")
                assert first.startswith(b"--"), first[:80]
                self.counts["streams"] += 1
            else:
                r.read()
        finally:
            r.close()
        code = r.status_code
        dt = time.perf_counter() - t0
        self.request_s += dt
        self.slowest.append((round(dt, 2), f"{case.operation.label} -> {code}"))
        self.slowest = sorted(self.slowest, reverse=True)[:3]
        if code == 200 and case.operation.path == "/api/control/acquire" and r.json().get("lease"):
            self.lease = r.json()["lease"]  # a fuzzed release then acquire: the fuzzer holds a new lease
        self.counts["requests"] += 1
        self.counts[f"{code // 100}xx"] += 1
        where = f"{case.operation.label} {kw.get('json', kw.get('params'))!r:.160}"
        self.last = f"{code} {where}"
        if code >= 500:
            self.violations.append(f"{code} {where}: {r.text[:200]}")
        if code == 422 and not r.json().get("field"):
            self.violations.append(f"422 without field {where}: {r.text[:200]}")
        if 400 <= code < 500:
            for kind, fut in self.submitted:
                if kind in MOVING and not (fut.done() and fut.exception() is not None):
                    self.violations.append(f"refused {code} but '{kind}' was accepted by the loop: {where}")

    def run(self, schema, *, with_negative: bool, budget_s: float) -> None:
        """Passes over the schema until ``budget_s`` is spent (checked before each operation):
        pass 0, one valid example of every operation, always completes (every operation is fuzzed
        in every phase, however slow the machine); pass 1, schema-violating examples of every POST
        (a GET's free-string path cannot be made invalid); then rounds of both with new seeds."""
        from hypothesis import HealthCheck, Phase, given, seed, settings
        from hypothesis.errors import Unsatisfiable
        from schemathesis import GenerationMode

        ops = [res.ok() for res in schema.get_all_operations()]
        posts = [op for op in ops if op.method.upper() == "POST"] if with_negative else []
        passes = [(ops, GenerationMode.POSITIVE, 1), (posts, GenerationMode.NEGATIVE, PER_ROUND)]
        strategies: dict = {}  # built once per operation and mode (building one is a large part of the cost)
        t_end = time.perf_counter() + budget_s
        for rnd in range(1000):
            for k, (pass_ops, mode, n) in enumerate(passes):
                for op in pass_ops:
                    if (rnd or k) and time.perf_counter() > t_end:
                        return
                    key = (op.label, mode)
                    if key not in strategies:
                        strategies[key] = op.as_strategy(generation_mode=mode)

                    @seed(rnd)
                    @settings(
                        max_examples=n if rnd == 0 else PER_ROUND,
                        deadline=None,
                        database=None,
                        phases=(Phase.explicit, Phase.generate),
                        suppress_health_check=list(HealthCheck),
                    )
                    @given(case=strategies[key])
                    def one(case):
                        self.call(case)
                        self.after_call()

                    t_op = time.perf_counter()
                    try:
                        one()
                    except Unsatisfiable:
                        self.counts["unsatisfiable"] += 1
                    self.covered.add(op.label)
                    self.op_s[f"{op.label} {mode.value}"] += time.perf_counter() - t_op
                self.counts["passes"] += 1

    def after_call(self) -> None:
        pass


class _Endoscope:
    """A camera that delivers a new frame on every read (the live MJPEG view streams)."""

    def __init__(self):
        self.seq = 0

    def latest(self):
        from types import SimpleNamespace

        self.seq += 1
        return SimpleNamespace(color_rgb=np.full((48, 64, 3), 90, np.uint8), t_s=time.monotonic(), seq=self.seq)


def _app(tmp_path):
    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    rig, pipe, world = make_fake()
    rig.endoscope = _Endoscope()  # capture works, as on the simulator: its 503s would be the rig's, not ours
    rec = tmp_path / "rec"
    rec.mkdir(parents=True)
    shutil.copy(DEMO, rec / DEMO.name)
    cfg = ServerConfig(
        rate_hz=100.0,
        viser=False,
        recordings_dir=rec,
        token=TOKEN,
        planner_process=False,
        lease_s=600.0,
        approach_speed_mm_s=200.0,
    )
    return create_app(cfg, rig=rig, pipeline=pipe), world


def test_fuzz_the_whole_schema_no_5xx_and_nothing_moves_on_refusal(tmp_path, capsys):
    import schemathesis

    app, world = _app(tmp_path)
    t0 = time.perf_counter()
    with TestClient(app, base_url=BASE, headers=AUTH, raise_server_exceptions=False) as tc:
        schema = schemathesis.openapi.from_dict(tc.get("/api/openapi.json").json())
        ctx = tc.app.state.ctx
        # (A) a stranger holds the lease; the fuzzer has the token only
        stranger = tc.post("/api/control/acquire", json={"client_id": "stranger"}).json()
        q0, h0 = world.q.copy(), world.h
        a = Fuzz(tc)

        def stranger_keeps_it():  # checked after every request, so a lost lease names its request;
            # the stranger's heartbeat (its own secret) rules out a lapse on a slow machine
            ctx.lease.heartbeat(stranger["lease"])
            h = ctx.lease.holder()
            if h is None or h["client_id"] != stranger["holder"]["client_id"]:
                a.violations.append(f"the stranger's lease changed to {h} after: {a.last}")

        a.after_call = stranger_keeps_it
        a.run(schema, with_negative=True, budget_s=0.4 * BUDGET_S)
        assert a.violations == [], a.violations[:5]
        assert float(np.max(np.abs(world.q - q0))) == 0.0 and world.h == h0 and not world.torque and not world.pump
        assert ctx.lease.holder()["client_id"] == stranger["holder"]["client_id"]
        assert not ctx.loop.run_infos
        tc.post("/api/control/release", headers={"X-Lease": stranger["lease"]})
        # (B) the fuzzer holds the lease: the requests reach the handlers and the loop
        b = Fuzz(tc)

        def keep_lease():  # a fuzzed release: take the lease back
            if ctx.lease.holder() is None:
                b.lease = tc.post("/api/control/acquire", json={"client_id": "fuzzer"}).json()["lease"]

        b.after_call = keep_lease
        keep_lease()
        tc.post("/api/enable", headers={"X-Lease": b.lease})
        tc.post("/api/home", headers={"X-Lease": b.lease})
        b.run(schema, with_negative=True, budget_s=0.6 * BUDGET_S)
        assert b.violations == [], b.violations[:5]
    dt = time.perf_counter() - t0
    counts = a.counts + b.counts
    with capsys.disabled():
        print(
            f"\n  fuzz: {counts['requests']} requests in {dt:.1f} s: 2xx {counts['2xx']}, 4xx {counts['4xx']}, "
            f"5xx {counts['5xx']}; phase A (stranger holds the lease) {dict(a.counts)}; phase B (fuzzer holds "
            f"it) {dict(b.counts)}; {a.request_s + b.request_s:.1f} s inside requests; slowest: "
            f"{sorted(a.slowest + b.slowest, reverse=True)[:3]}; costliest to fuzz: "
            f"{[(k, round(v, 1)) for k, v in (a.op_s + b.op_s).most_common(6)]}"
        )
    n_ops = len(list(schema.get_all_operations()))
    assert counts["5xx"] == 0 and len(a.covered) == len(b.covered) == n_ops
    assert counts["requests"] >= 2 * n_ops


def test_the_live_view_of_a_camera_that_delivers_nothing_is_503_not_an_endless_wait(tmp_path, monkeypatch):
    """The blocking path the fuzz run found: GET /api/endoscope/stream.mjpg sent its headers and
    then nothing, forever, when the camera delivered no frame (a broken or absent one)."""
    from fakes import running_app

    from vertip.server.api import endoscope

    monkeypatch.setattr(endoscope, "FIRST_FRAME_S", 0.3, raising=False)
    silent = _Endoscope()
    silent.latest = lambda: None  # a camera that never delivers

    async def main():
        async with running_app(tmp_path) as c:
            rig = c.app.state.ctx.loop.rig
            rig.endoscope = silent
            t0 = time.perf_counter()
            r = await asyncio.wait_for(c.get("/api/endoscope/stream.mjpg"), 10.0)  # hung before: TimeoutError
            assert r.status_code == 503 and "no frame" in r.json()["detail"], r.text
            assert time.perf_counter() - t0 < 5.0
            rig.endoscope = _Endoscope()
            r = await asyncio.wait_for(c.get("/api/endoscope/stream.mjpg?frames=2"), 10.0)
            assert r.status_code == 200 and r.content.count(b"Content-Type: image/jpeg") == 2
            c.app.state.ctx.endoscope_hub.close()

    asyncio.run(main())


# ------------------------------------------------------------------ keep-alive latency (TCP_NODELAY)
def _keep_alive_p50_ms(app, sock, n=40) -> float:
    import httpx
    import uvicorn

    port = sock.getsockname()[1]
    # lifespan off: no control loop thread competing for the GIL; this measures the socket path
    server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off"))
    th = threading.Thread(target=lambda: asyncio.run(server.serve(sockets=[sock])), daemon=True)
    th.start()
    try:
        for _ in range(1000):
            if server.started:
                break
            time.sleep(0.01)
        assert server.started
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers=AUTH) as http:
            assert http.get("/api/status", headers={"Host": "evil.example"}).status_code == 403  # served: rebinding
            ms = []
            for _ in range(n + 5):
                t = time.perf_counter()
                r = http.post("/api/control/heartbeat", json={})  # a small JSON answer on a kept-alive connection
                ms.append((time.perf_counter() - t) * 1e3)
                assert r.status_code == 200
        return statistics.median(ms[5:])
    finally:
        server.should_exit = True
        th.join(10)


def _accepted_nodelay(sock) -> int:
    """TCP_NODELAY of a connection the event loop accepts on ``sock`` (what uvicorn's transports get)."""

    async def main():
        seen = asyncio.get_running_loop().create_future()

        async def handle(reader, writer):
            seen.set_result(writer.get_extra_info("socket").getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY))
            writer.close()

        server = await asyncio.start_server(handle, sock=sock)
        _, w = await asyncio.open_connection(*sock.getsockname()[:2])
        value = await asyncio.wait_for(seen, 10)
        w.close()
        server.close()
        return value

    return asyncio.run(main())


def test_keep_alive_requests_do_not_wait_for_the_delayed_ack(tmp_path, capsys):
    from vertip.server.commands.serve import listen_socket

    assert _accepted_nodelay(listen_socket("127.0.0.1", 0)) == 1
    old = socket.socket(socket.AF_INET, socket.SOCK_STREAM)  # what serve made before: protocol 0
    old.bind(("127.0.0.1", 0))
    assert _accepted_nodelay(old) == 0  # asyncio sets TCP_NODELAY only on IPPROTO_TCP sockets
    sock = listen_socket("127.0.0.1", 0)
    p50 = _keep_alive_p50_ms(_app(tmp_path / "a")[0], sock)
    old = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    old.bind(("127.0.0.1", 0))
    p50_old = _keep_alive_p50_ms(_app(tmp_path / "b")[0], old)
    with capsys.disabled():  # timing is reported, not asserted: a shared CI machine's scheduling dominates it
        print(
            f"\n  keep-alive POST /api/control/heartbeat p50: {p50:.2f} ms with TCP_NODELAY, "
            f"{p50_old:.2f} ms with the old protocol-0 socket (40 requests each)"
        )
