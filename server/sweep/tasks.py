"""The one task function of a sweep: a simulated trial through the product's own tick.

Local pools and Ray call the same ``run_task``; it reaches the simulator only through
``simulate_trial`` below, the single adapter onto the control stack's in-process API (today
``vertip.server.commands.bench_tracking.run_trial``), so a new step function is wired in there.
"""

from __future__ import annotations

import os
import time
from typing import Any

import numpy as np

from .spec import SweepTask


def simulate_trial(task: SweepTask) -> dict[str, Any]:
    """Adapter: one closed/open-loop trial on the simulated rig with a manual clock. Returns the
    desired nodes, the plant's true tip and Θ, what the camera pipeline saw, the finishing time."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.control import ControllerConfig
    from vertip.core.trajectories import PAPER_DURATIONS_S, make_trajectory
    from vertip.server.commands.bench_tracking import run_trial

    duration_s = PAPER_DURATIONS_S[task.trajectory] / task.speed
    traj = make_trajectory(task.trajectory, DEFAULT_GEOMETRY, duration_s=duration_s)
    gains: dict[str, Any] = dict(task.gains)  # field names checked by spec.parse_spec
    cfg = ControllerConfig(mode=task.loop, law=task.law, **gains)
    out = run_trial(
        traj,
        mode=task.loop,
        law=task.law,
        seed=task.seed,
        scenario=task.scenario,
        geometry=DEFAULT_GEOMETRY,
        controller=cfg,
        preroll_s=task.preroll_s,
    )
    return {
        "desired_mm": out["desired"],
        "true_tip_mm": out["gt_tip"],
        "true_theta_deg": out["gt_theta"],
        "camera_tip_mm": out["cam_tip"],
        "camera_theta_deg": out["cam_theta"],
        "finish_s": out["finish_s"],
        "degraded": out["degraded"],
        "duration_s": duration_s,
    }


def run_task(task: SweepTask) -> dict[str, Any]:
    """One row of the results table (flat scalars). Deterministic for a given task, wherever it runs."""
    from vertip.core.metrics import rmse_table

    t0 = time.perf_counter()
    c0 = time.process_time()
    r = simulate_trial(task)
    gt = rmse_table(r["desired_mm"], r["true_tip_mm"], r["true_theta_deg"])
    cam = rmse_table(r["desired_mm"], r["camera_tip_mm"], r["camera_theta_deg"])
    row: dict[str, Any] = {**task.params(), "duration_s": float(r["duration_s"]), "nodes": int(gt["nodes"])}
    for prefix, tab in (("true", gt), ("camera", cam)):
        for k in ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg"):
            row[f"{prefix}_rmse_{k}"] = float(tab[k])
    row["finish_s"] = float(r["finish_s"])
    row["degraded_ticks"] = int(sum(d != "ok" for d in r["degraded"]))
    row["max_error_mm"] = float(np.max(np.linalg.norm(r["true_tip_mm"] - r["desired_mm"], axis=1)))
    row["task_wall_s"] = time.perf_counter() - t0
    row["task_cpu_s"] = time.process_time() - c0
    row["worker_pid"] = os.getpid()
    return row


TIMING_COLUMNS = ("task_wall_s", "task_cpu_s", "worker_pid")  # differ run to run; everything else must not


def record_run(
    trajectory: str,
    recordings_dir,
    *,
    duration_s: float | None = None,
    trials: int = 1,
    loop: str = "closed",
    law: str = "improved",
    seed: int = 0,
    scenario: str = "paper",
):
    """A run as the console records it (the product's step on the simulator, manual clock: load on
    the machine cannot starve it) -> the recording's path. Second adapter onto
    ``bench_tracking.ProductLoop``; used for fresh Table I recordings in reports."""
    from pathlib import Path

    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.control import ControllerConfig
    from vertip.core.trajectories import make_trajectory
    from vertip.server.commands.bench_tracking import ProductLoop
    from vertip.server.runs import RunSpec
    from vertip.server.states import Request, State

    traj = make_trajectory(trajectory, DEFAULT_GEOMETRY, duration_s=duration_s)
    p = ProductLoop(
        DEFAULT_GEOMETRY,
        scenario=scenario,
        seed=seed,
        rate_hz=traj.rate_hz,
        controller=ControllerConfig(mode=loop, law=law),
        settle_s=3.0 if loop == "closed" else 0.5,
        recordings_dir=str(recordings_dir),
    )
    try:
        p.to_ready()
        p.request(
            Request.RUN,
            RunSpec(
                kind="trajectory",
                name=traj.name,
                t_s=traj.t_s,
                points_mm=traj.points_mm,
                duration_s=traj.duration_s,
                trials=trials,
                loop=loop,
                client_id="report",
            ),
        )
        recorder = p.loop.recorder
        if recorder is None:
            raise RuntimeError("the run request did not open a recording")
        rec_id = recorder.id
        for _ in range(int(10 * trials * (traj.duration_s + 60) * traj.rate_hz)):
            if p.loop.state != State.RUNNING:
                break
            p.tick()
        for _ in range(3):  # the end line goes out on the tick after the run ends
            p.tick()
        if p.loop.state != State.READY:
            raise RuntimeError(f"the run did not complete: {p.loop.state} {p.loop.fault}")
    finally:
        p.close()
    return Path(recordings_dir) / rec_id
