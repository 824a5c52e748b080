"""A tiny in-process stand-in rig and pipeline for the server tests (no rendering).

The "plant" follows commanded cables/slide exactly (first-order lag); the "tracker" reads
marker positions from forward kinematics of the true state; fault switches mimic the
simulator's (servo lost, serial timeout, camera stopped, marker occluded).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.errors import CommunicationError
from vertip.core.ik import ik_vertical
from vertip.core.kinematics import cables_from_config, config_from_cables, forward
from vertip.core.types import Command, D435_640x480, Frame, Measurement, TipState
from vertip.drivers.interfaces import CableReading, Rig, SlideState
from vertip.server.pipeline import Pipeline


@dataclass
class FakeFaults:
    servo_lost: bool = False
    timeouts: int = 0
    camera_stopped: bool = False
    occluded: set = field(default_factory=set)
    hw_error: bool = False

    def clear(self):
        self.servo_lost, self.timeouts, self.camera_stopped, self.hw_error = False, 0, False, False
        self.occluded.clear()


class World:
    def __init__(self, geometry: RobotGeometry):
        self.g = geometry
        self.q = np.zeros(geometry.n_cables)
        self.h = 0.0
        self.h_target = 0.0
        self.feed = 10.0
        self.torque = False
        self.homing = False
        self.homed = False
        self.hold = False
        self.pump = False
        self.faults = FakeFaults()
        self.lock = threading.Lock()
        self.t = time.monotonic()
        self.log: list[tuple] = []

    def advance(self):
        now = time.monotonic()
        dt = now - self.t
        self.t = now
        if not self.hold or self.homing:
            d = self.h_target - self.h
            self.h += float(np.clip(d, -self.feed * dt * 4, self.feed * dt * 4))
            if self.homing and abs(self.h_target - self.h) < 1e-9:
                self.homing, self.homed = False, True

    def check(self):
        if self.faults.servo_lost:
            raise CommunicationError("servo 3 did not answer (fake)")
        if self.faults.timeouts > 0:
            self.faults.timeouts -= 1
            raise CommunicationError("serial timeout (fake)")


class FakeActuators:
    def __init__(self, w: World):
        self.w, self.n_channels = w, w.g.n_cables

    def open(self):
        self.w.log.append(("act.open",))

    def close(self):
        self.w.log.append(("act.close",))
        self.w.torque = False

    def set_torque(self, on):
        self.w.check()
        self.w.torque = bool(on)
        self.w.log.append(("torque", bool(on)))

    def write_displacements(self, q):
        with self.w.lock:
            self.w.check()
            q = np.clip(np.asarray(q, float), -self.w.g.cable_travel_mm, self.w.g.cable_travel_mm)
            if not np.all(np.isfinite(q)):
                raise AssertionError("NaN reached the actuators")
            if self.w.torque:
                self.w.q = q.copy()
            return q

    def read(self):
        with self.w.lock:
            self.w.check()
            n = self.n_channels
            return CableReading(
                t_s=time.monotonic(),
                position_mm=self.w.q.copy(),
                velocity_mm_s=np.zeros(n),
                current_ma=np.zeros(n),
                temperature_c=np.full(n, 30.0),
                hardware_error=tuple([32 if self.w.faults.hw_error else 0] + [0] * (n - 1)),
                torque_on=self.w.torque,
            )


class FakeSlide:
    def __init__(self, w: World):
        self.w = w
        self.travel_mm = (w.g.slide_min_mm, w.g.slide_max_mm)

    def open(self):
        pass

    def close(self):
        pass

    def home(self):
        with self.w.lock:
            self.w.check()
            self.w.homing, self.w.hold, self.w.h_target = True, False, 0.0

    def move_to(self, h, feed):
        with self.w.lock:
            self.w.check()
            h = float(np.clip(h, *self.travel_mm))
            self.w.h_target, self.w.feed = h, max(float(feed), 1.0)
            self.w.hold = False
            return h

    def feed_hold(self):
        self.w.hold = True
        self.w.log.append(("feed_hold",))

    def reset(self):
        self.w.hold = False

    def state(self):
        with self.w.lock:
            self.w.check()
            self.w.advance()
            status = (
                "homing"
                if self.w.homing
                else ("hold" if self.w.hold else ("moving" if abs(self.w.h - self.w.h_target) > 1e-6 else "idle"))
            )
            return SlideState(t_s=time.monotonic(), position_mm=self.w.h, status=status, homed=self.w.homed)


class FakePump:
    def __init__(self, w: World):
        self.w = w

    def open(self):
        pass

    def close(self):
        self.w.pump = False

    def set(self, on):
        self.w.pump = bool(on)
        self.w.log.append(("pump", bool(on)))

    def is_on(self):
        return self.w.pump


class FakeCamera:
    intrinsics = D435_640x480

    def __init__(self, w: World, fps: float = 50.0):
        self.w, self.fps, self.seq, self.t0 = w, fps, 0, time.monotonic()
        self._img = np.zeros((4, 4, 3), np.uint8)

    def open(self):
        pass

    def close(self):
        pass

    def latest(self):
        if self.w.faults.camera_stopped:
            return Frame(t_s=self.t0, seq=self.seq, color_rgb=self._img, depth_mm=None, intrinsics=self.intrinsics)
        self.seq = int((time.monotonic() - self.t0) * self.fps)
        return Frame(t_s=time.monotonic(), seq=self.seq, color_rgb=self._img, depth_mm=None, intrinsics=self.intrinsics)


class FakeTracker:
    def __init__(self, w: World):
        self.w = w

    def track(self, frame):
        with self.w.lock:
            psi = config_from_cables(self.w.g, self.w.q)
            tips = forward(self.w.g, psi, self.w.h).seg_tips_mm
        pts = {"seg1_tip": tips[0], "seg2_tip": tips[1]}
        pts = {k: v for k, v in pts.items() if k not in self.w.faults.occluded}
        return Measurement(t_s=frame.t_s, points_mm=pts)


class FakeEstimator:
    def __init__(self, g):
        self.g, self.last = g, {}
        self.seen = {}

    def update(self, meas, now_s, **_):
        if meas is not None:
            for k, p in meas.points_mm.items():
                self.last[k], self.seen[k] = np.asarray(p, float), now_s
        names = ("seg1_tip", "seg2_tip")
        valid = all(n in self.last for n in names)
        tips = np.array([self.last.get(n, np.zeros(3)) for n in names])
        ages = {n: now_s - self.seen.get(n, -1e9) for n in names}
        return TipState(
            t_s=now_s,
            seg_tips_mm=tips,
            seg_tip_vel_mm_s=np.zeros((2, 3)),
            tip_angle_deg=0.1,
            marker_age_s=ages,
            valid=valid,
        )


@dataclass
class FakeOutput:
    command: Command
    degraded: str
    psi_desired: np.ndarray
    error_mm: float


class FakeController:
    """Verticalised IK feed-forward (exact plant, so closed == open here)."""

    def __init__(self, g, mode):
        self.g, self.mode, self.resets = g, mode, 0
        self.nan_next = False

    def reset(self, psi, h):
        self.resets += 1

    def update(self, ref, vel, state, now_s, dt_s):
        ik = ik_vertical(self.g, np.asarray(ref, float), project=True)
        psi = np.asarray(ik.psi_rad, float)
        q = cables_from_config(self.g, psi)
        if self.nan_next:
            q = q * np.nan
        err = 0.0 if state is None else float(np.linalg.norm(np.asarray(ref) - state.tip_mm))
        return FakeOutput(Command(psi_rad=psi, cables_mm=q, slide_mm=float(ik.h_mm)), "ok", psi, err)


def make_fake(geometry: RobotGeometry = DEFAULT_GEOMETRY):
    w = World(geometry)
    rig = Rig(mode="sim", actuators=FakeActuators(w), slide=FakeSlide(w), pump=FakePump(w), camera=FakeCamera(w))
    rig.world = w
    controllers = []

    def make_controller(mode):
        c = FakeController(geometry, mode)
        controllers.append(c)
        return c

    pipe = Pipeline(
        tracker=FakeTracker(w),
        estimator=FakeEstimator(geometry),
        make_controller=make_controller,
        camera_to_rcm=np.eye(4),
    )
    pipe.controllers = controllers
    return rig, pipe, w


# ---- harness: a lifespan-run app with an httpx client -------------------------------------
import asyncio as _asyncio  # noqa: E402
import contextlib as _contextlib  # noqa: E402

TOKEN = "test-token-123"


@_contextlib.asynccontextmanager
async def _heartbeating(client, enabled: bool, client_id: str = "anonymous"):
    """Like the project's own clients: renew the lease while connected (the dead-man watches it)."""
    from vertip.server.auth import ANON

    async def beat():
        while True:
            try:
                await client.post("/api/control/heartbeat", json={"client_id": ANON})
            except Exception:
                pass
            await _asyncio.sleep(0.2)

    task = _asyncio.ensure_future(beat()) if enabled else None
    try:
        yield client
    finally:
        if task is not None:
            task.cancel()


@_contextlib.asynccontextmanager
async def running_app(tmp_path, heartbeat: bool = True, **overrides):
    import httpx

    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    rig, pipe, world = make_fake()
    kw = dict(
        rate_hz=100.0,
        viser=False,
        recordings_dir=tmp_path / "rec",
        token=TOKEN,
        approach_speed_mm_s=200.0,
        camera_stale_s=0.3,
        planner_process=False,
    )
    kw.update(overrides)
    app = create_app(ServerConfig(**kw), rig=rig, pipeline=pipe)
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://test", headers={"Authorization": f"Bearer {TOKEN}"}
        ) as client:
            client.app, client.world, client.pipe = app, world, pipe
            async with _heartbeating(client, heartbeat):
                yield client


@_contextlib.asynccontextmanager
async def running_sim_app(tmp_path, heartbeat: bool = True, **overrides):
    """The same harness on the real default simulator (make_sim_rig, `paper` plant) at 20 Hz."""
    import httpx

    from vertip.server.app import create_app
    from vertip.server.config import ServerConfig

    kw = dict(rate_hz=20, viser=False, recordings_dir=tmp_path, token=TOKEN, planner_process=False)
    kw.update(overrides)
    app = create_app(ServerConfig(**kw))
    async with app.router.lifespan_context(app):
        async with httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app),
            base_url="http://t",
            headers={"Authorization": f"Bearer {TOKEN}"},
            timeout=30,
        ) as client:
            client.app = app
            async with _heartbeating(client, heartbeat):
                yield client


async def wait_state(client, state, timeout_s=5.0):
    t = 0.0
    while t < timeout_s:
        s = (await client.get("/api/status")).json()
        if s["state"] == state:
            return s
        await _asyncio.sleep(0.02)
        t += 0.02
    raise AssertionError(f"state {s['state']} (fault {s.get('fault')}) never became {state}")


async def ready(client):
    """Drive the console to READY from DISABLED, ENABLED or READY (e.g. after a reset)."""
    state = (await client.get("/api/status")).json()["state"]
    if state == "READY":
        return await wait_state(client, "READY")
    if state == "DISABLED":
        r = await client.post("/api/enable")
        assert r.status_code == 200, r.text
    r = await client.post("/api/home")
    assert r.status_code == 200, r.text
    return await wait_state(client, "READY")


async def wait_run(client, run_id, timeout_s=10.0):
    t = 0.0
    while t < timeout_s:
        info = (await client.get(f"/api/runs/{run_id}")).json()
        if info["state"] not in ("running", "paused"):
            return info
        await _asyncio.sleep(0.02)
        t += 0.02
    raise AssertionError(f"run {run_id} still {info['state']}")


def read_closed_recording(path, timeout_s: float = 2.0):
    """The recording once its writer thread has written the end line (the loop closes it
    asynchronously, a few ms after the run's end is visible in status), or the last read."""
    from vertip.server.recording import read_recording

    deadline = time.monotonic() + timeout_s
    rec = read_recording(path)
    while not rec.complete and time.monotonic() < deadline:
        time.sleep(0.01)
        rec = read_recording(path)
    return rec
