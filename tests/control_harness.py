"""The product's control step on the real simulator and a manual clock (no threads, no sleeps).

``StepRig`` builds the console's ``ControlLoop`` exactly as the server does (default pipeline,
limits guard, supervisor) and drives ``tick_sync`` on a manual clock; a ``ManualLease`` stands in
for the operator's heartbeat on the same clock.
"""

from __future__ import annotations

import numpy as np

from vertip.core.trajectories import make_trajectory
from vertip.drivers.sim import make_sim_rig
from vertip.server.config import ServerConfig
from vertip.server.loop import ControlLoop
from vertip.server.pipeline import default_pipeline
from vertip.server.runs import RunSpec
from vertip.server.states import Request, State


class ManualClock:
    def __init__(self, t0: float = 100.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t


class ManualLease:
    """One holder whose heartbeats the test sends explicitly."""

    def __init__(self, clock: ManualClock, holder: str | None = "op"):
        self.clock, self.holder_id, self.last = clock, holder, clock()

    def beat(self) -> None:
        self.last = self.clock()

    def holder(self):
        return (
            None
            if self.holder_id is None
            else {"client_id": self.holder_id, "last_seen_s_ago": self.clock() - self.last}
        )

    def silent_s(self, client_id):
        if client_id is None or client_id != self.holder_id:
            return float("inf")
        return self.clock() - self.last


class StepRig:
    def __init__(self, tmp_path, *, scenario: str = "ideal", lease: bool = True, rig=None, clock=None, **cfg):
        self.clock = clock or ManualClock()
        kw = dict(
            rate_hz=20.0,
            viser=False,
            recordings_dir=tmp_path,
            token="test-token-123",
            approach_speed_mm_s=40.0,
            run_settle_s=0.5,
            scenario=scenario,
        )
        kw.update(cfg)
        self.cfg = ServerConfig(**kw)
        self.rig = rig or make_sim_rig(
            self.cfg.geometry, scenario=scenario, seed=1, clock=self.clock, with_endoscope=False
        )
        self.lease = ManualLease(self.clock) if lease else None
        self.loop = ControlLoop(
            self.cfg, self.rig, default_pipeline(self.cfg.geometry, self.rig), lease=self.lease, clock=self.clock
        )
        self.loop.open_devices()
        self.records = []

    @property
    def state(self) -> str:
        return self.loop.state.value

    def tick(self, n: int = 1, *, beat: bool = True):
        for _ in range(n):
            self.clock.t += self.cfg.period_s
            if beat and self.lease is not None:
                self.lease.beat()
            self.loop.tick_sync(self.clock.t)
            self.records.append(self.loop.last_record)
        return self.records[-1]

    def request(self, req: Request, payload=None, **kw):
        fut = self.loop.submit(req, payload, **kw)
        self.tick()
        return fut

    def until(self, pred, max_ticks: int = 2000, **kw):
        for _ in range(max_ticks):
            if pred():
                return
            self.tick(**kw)
        raise AssertionError(f"condition not met in {max_ticks} ticks; state {self.state}, fault {self.loop.fault}")

    def to_ready(self):
        if self.loop.state == State.DISABLED:
            self.request(Request.ENABLE).result(0)
        self.request(Request.HOME).result(0)
        self.until(lambda: self.loop.state == State.READY)
        self.until(lambda: self.loop.tip_state is not None and self.loop.tip_state.valid)

    def run_spec(self, name: str = "oval", duration_s: float = 4.0, **kw) -> RunSpec:
        traj = make_trajectory(name, self.cfg.geometry, duration_s=duration_s, rate_hz=self.cfg.rate_hz)
        return RunSpec(
            kind="trajectory",
            name=name,
            t_s=traj.t_s,
            points_mm=traj.points_mm,
            duration_s=traj.duration_s,
            client_id="op",
            **kw,
        )

    def cables_sent(self) -> np.ndarray:
        return np.asarray(self.loop.last_cmd.cables_mm, float)
