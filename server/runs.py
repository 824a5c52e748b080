"""What a run is: a reference to follow (trajectory or suction path), trials, phases, results.

Pure bookkeeping used by the control loop; the loop owns the only mutable instances.
"""

from __future__ import annotations

import bisect
import functools
import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vertip.core.errors import InvalidInputError

_ids = itertools.count(1)


def new_run_id() -> str:
    """A new run id (``r1``, ``r2``, ...), unique within this process."""
    return f"r{next(_ids)}"


@dataclass(frozen=True)
class RunSpec:
    """A validated run request. ``points_mm`` (m, 3) RCM at times ``t_s`` (m,) from 0 to duration."""

    kind: str  # "trajectory" | "suction"
    name: str
    t_s: np.ndarray
    points_mm: np.ndarray
    duration_s: float
    trials: int = 1
    loop: str = "closed"  # "closed" | "open"
    origin: str = "api"  # "api" | "browser"
    client_id: str = "api"
    pump: bool = False
    # per waypoint: pump on while travelling the segment that arrives at it (suction transit hops: off)
    pump_schedule: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        t, p = np.asarray(self.t_s, float), np.asarray(self.points_mm, float)
        if p.ndim != 2 or p.shape[1] != 3 or len(p) < 2 or t.shape != (len(p),):
            raise InvalidInputError(f"run needs (m>=2, 3) points and (m,) times, got {p.shape} and {t.shape}")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(t))):
            raise InvalidInputError("run points/times contain NaN or inf")
        if np.any(np.diff(t) <= 0):
            raise InvalidInputError("run times must increase strictly")
        if self.loop not in ("closed", "open"):
            raise InvalidInputError(f"loop must be 'closed' or 'open', got {self.loop!r}")

    def header(self) -> dict[str, Any]:
        """The run fields written to the recording header; waypoints (RCM frame, mm) rounded to 1e-4 mm."""
        return {
            "kind": self.kind,
            "name": self.name,
            "duration_s": self.duration_s,
            "trials": self.trials,
            "loop": self.loop,
            "origin": self.origin,
            "n_points": int(len(self.points_mm)),
            "points_mm": np.asarray(self.points_mm).round(4).tolist(),
            **self.meta,
        }

    @functools.cached_property
    def _nodes(self) -> tuple[list[float], list[list[float]]]:
        """Times and points as plain floats: the tick samples the run 100 times a second, and
        bisect on a list costs a tenth of numpy's searchsorted plus clip on scalars."""
        return np.asarray(self.t_s, float).tolist(), np.asarray(self.points_mm, float).tolist()

    def pump_at(self, t_run_s: float) -> bool:
        """Whether the pump runs at ``t_run_s`` (always ``pump`` without a schedule)."""
        if not self.pump or self.pump_schedule is None:
            return self.pump
        t = self._nodes[0]
        i = min(max(bisect.bisect_right(t, t_run_s), 1), len(t) - 1)
        return bool(self.pump_schedule[i])

    def sample(self, t_run_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference position and velocity (mm, mm/s) at time ``t_run_s`` (linear interpolation)."""
        t, p = self._nodes
        tc = min(max(float(t_run_s), t[0]), t[-1])
        # + 1 ns: a run clock summed tick by tick lands a hair before a node; without it the node's
        # velocity would be the previous segment's (a one-tick lag of the feed-forward)
        i = min(max(bisect.bisect_right(t, tc + 1e-9) - 1, 0), len(t) - 2)
        dt = t[i + 1] - t[i]
        a = (tc - t[i]) / dt
        p0, p1 = p[i], p[i + 1]
        pos = np.array([x0 + a * (x1 - x0) for x0, x1 in zip(p0, p1, strict=True)])
        vel = np.array([(x1 - x0) / dt for x0, x1 in zip(p0, p1, strict=True)]) if t_run_s < t[-1] else np.zeros(3)
        return pos, vel


@dataclass
class RunState:
    """Loop-owned progress of the active run."""

    run_id: str
    spec: RunSpec
    recording_id: str | None = None
    status: str = "running"  # running | paused | done | aborted | fault
    trial: int = 1
    phase: str = "approach"  # approach | settle | track
    t_run_s: float = 0.0
    settle_left_s: float = 0.0
    owner: str | None = None  # lease holder who started it (the dead-man watches them)
    approach_ref_mm: np.ndarray | None = None
    started_wall_s: float = 0.0
    result: dict[str, Any] | None = None
    desired: list[list[np.ndarray]] = field(default_factory=list)  # per trial
    measured: list[list[np.ndarray]] = field(default_factory=list)
    theta: list[list[float]] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    live_ref_mm: np.ndarray | None = None  # a live suction run's reference (server/control/live_run.py)
    live_event_n: int = 0  # the last strategy decision recorded
    live_held: bool = False  # held for want of a fresh target

    @property
    def progress(self) -> float:
        """Fraction of the run done over all trials, 0..1 (1 once done)."""
        total = self.spec.duration_s * self.spec.trials
        done = (self.trial - 1) * self.spec.duration_s + (self.t_run_s if self.phase == "track" else 0.0)
        return 1.0 if self.status == "done" else float(np.clip(done / total, 0.0, 1.0))

    def log_sample(self, desired_mm: np.ndarray, measured_mm: np.ndarray | None, theta_deg: float | None) -> None:
        """Record one tracking sample of the current trial: desired and measured tip (RCM frame, mm), angle (deg).
        Skipped when nothing was measured."""
        while len(self.desired) < self.trial:
            self.desired.append([])
            self.measured.append([])
            self.theta.append([])
        if measured_mm is None:
            return
        self.desired[self.trial - 1].append(np.asarray(desired_mm, float))
        self.measured[self.trial - 1].append(np.asarray(measured_mm, float))
        self.theta[self.trial - 1].append(float(theta_deg or 0.0))

    def compute_result(self) -> dict[str, Any] | None:
        """Table I RMSE (mm, deg) over all trials and per trial, truncated to the shortest trial; None before any
        sample."""
        from vertip.server.recording import rmse_table

        trials = [i for i in range(len(self.desired)) if self.desired[i]]
        if not trials:
            return None
        m = min(len(self.desired[i]) for i in trials)
        des = np.array([self.desired[i][:m] for i in trials])
        mea = np.array([self.measured[i][:m] for i in trials])
        th = np.array([self.theta[i][:m] for i in trials])
        return {
            "table": rmse_table(des, mea, th),
            "per_trial": [rmse_table(des[j : j + 1], mea[j : j + 1], th[j : j + 1]) for j in range(len(trials))],
            "n_trials": len(trials),
            "n_samples": m,
        }

    def info(self) -> dict[str, Any]:
        """The run as the API shows it: id, kind, state, trial, phase, progress, times (s), recording, result."""
        s = self.spec
        return {
            "run_id": self.run_id,
            "kind": s.kind,
            "name": s.name,
            "state": self.status,
            "trial": self.trial,
            "trials": s.trials,
            "phase": self.phase,
            "progress": self.progress,
            "t_s": self.t_run_s,
            "duration_s": s.duration_s,
            "loop": s.loop,
            "origin": s.origin,
            "recording_id": self.recording_id,
            "result": self.result,
            **({"suction": self.extra} if self.extra else {}),
        }
