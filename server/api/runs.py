"""Trajectory library, preview and runs."""

from __future__ import annotations

import asyncio

import numpy as np
from fastapi import APIRouter, Depends, Request

from vertip.core.errors import VertipError
from vertip.core.ik import ik_vertical, plane_reach_mm
from vertip.core.trajectories import PAPER_DURATIONS_S, TRAJECTORY_NAMES, make_trajectory, trajectory_from_points
from vertip.server.deps import AppContext, ctx, lease_header, may_touch_shared_view, require_token, take_control
from vertip.server.errors import NotFound, field_error as _field_error
from vertip.server.models import RunRequest, TrajectoryRequest
from vertip.server.runs import RunSpec
from vertip.server.states import Request as Req
from vertip.server.suction_continuous import end_continuous

router = APIRouter(prefix="/api", tags=["runs"], dependencies=[Depends(require_token)])
TRAJ_RATE_HZ = 20.0


def build_trajectory(c: AppContext, body: TrajectoryRequest):
    """The trajectory a run request names: a paper trajectory by name, or ``custom`` from ``points_mm`` (RCM frame, mm).
    Raises a 422 field error for an unknown name or bad points."""
    g = c.config.geometry
    if body.name == "custom":
        if not body.points_mm:
            raise _field_error("custom trajectory needs points_mm: [[x, y, z], ...] in the RCM frame (mm)", "points_mm")
        dur = body.duration_s or 20.0
        try:
            return trajectory_from_points(np.asarray(body.points_mm, float), duration_s=dur, rate_hz=TRAJ_RATE_HZ)
        except VertipError as exc:
            if exc.field is None:
                exc.field = "points_mm"
            raise
    if body.name not in TRAJECTORY_NAMES:
        raise _field_error(
            f"unknown trajectory {body.name!r}; choose one of {list(TRAJECTORY_NAMES)} or 'custom'", "name"
        )
    if body.points_mm is not None:
        raise _field_error("points_mm is only for name='custom'", "points_mm")
    try:
        return make_trajectory(body.name, g, duration_s=body.duration_s, rate_hz=TRAJ_RATE_HZ)
    except VertipError as exc:
        if exc.field is None:
            exc.field = "duration_s"
        raise


async def prepare_trajectory(c: AppContext, body: TrajectoryRequest):
    """``build_trajectory`` and ``reach_report`` in the worker threads: resampling and IK of a
    trajectory take 10-30 ms of CPU, which on the event loop held every viewer's telemetry (a
    30 Hz viewer loses its slot after 33 ms)."""

    def work():
        traj = build_trajectory(c, body)
        return traj, reach_report(c, traj)

    if c.executor is None:
        return work()
    return await asyncio.get_running_loop().run_in_executor(c.executor, work)


def reach_report(c: AppContext, traj) -> tuple[bool, dict]:
    """Whether every trajectory point (RCM frame, mm) is reachable by the verticalised IK, and the IK report."""
    ik = ik_vertical(c.config.geometry, traj.points_mm, project=True)
    rep = ik.report()
    return rep["n_unreachable"] == 0, rep


@router.get("/trajectories")
async def trajectories(c: AppContext = Depends(ctx)):
    """Trajectory names with their default durations (s), and the reach on the work plane (rho, mm; z in the RCM
    frame)."""
    g = c.config.geometry
    r = plane_reach_mm(g, g.work_plane_z_mm)
    return {
        "names": list(TRAJECTORY_NAMES),
        "default_durations_s": PAPER_DURATIONS_S,
        "custom": True,
        "work_plane_z_mm": g.work_plane_z_mm,
        "reach": {"rho_min_mm": r.rho_min_mm, "rho_max_mm": r.rho_max_mm},
    }


@router.post("/trajectories/preview")
async def preview(request: Request, body: TrajectoryRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Preview a trajectory; it is drawn in the shared 3-D scene only for the lease holder."""
    traj, (ok, rep) = await prepare_trajectory(c, body)
    if c.scene is not None and may_touch_shared_view(c, request):
        c.scene.set_planned_path(traj.points_mm)
    return {
        "name": traj.name,
        "duration_s": traj.duration_s,
        "rate_hz": traj.rate_hz,
        "n_points": len(traj.points_mm),
        "length_mm": traj.length_mm,
        "points_mm": np.round(traj.points_mm, 3).tolist(),
        "reachable": ok,
        "report": rep,
    }


@router.post("/runs", status_code=201)
async def start_run(request: Request, body: RunRequest, c: AppContext = Depends(ctx), _=Depends(lease_header)):
    """Start a tracking run on a named or custom trajectory (201 with the run). 422 when a point leaves the verticalised
    workspace; 409 when another client holds control or the state does not allow it."""
    client_id = take_control(c, request)
    end_continuous(c, "a trajectory run was requested")
    traj, (ok, rep) = await prepare_trajectory(c, body)
    if not ok:
        raise _field_error(
            f"trajectory leaves the verticalised workspace: {rep}", "points_mm" if body.name == "custom" else "name"
        )
    spec = RunSpec(
        kind="trajectory",
        name=traj.name,
        t_s=traj.t_s,
        points_mm=traj.points_mm,
        duration_s=traj.duration_s,
        trials=body.trials,
        loop=body.loop,
        origin=body.origin,
        client_id=client_id,
    )
    if c.scene is not None:
        c.scene.set_planned_path(traj.points_mm)
    snap = await c.loop.request(Req.RUN, spec)
    run = snap["run"]
    return {"run_id": run["run_id"], "recording_id": run["recording_id"], "run": run}


@router.get("/runs")
async def list_runs(c: AppContext = Depends(ctx)):
    """Every run of this server, newest first: id, kind, state, trajectory and progress."""
    return {"runs": list(reversed(list(c.loop.run_infos.values())))}


@router.get("/runs/{run_id}")
async def get_run(run_id: str, c: AppContext = Depends(ctx)):
    """One run's state and progress. 404 for an unknown run id."""
    info = c.loop.run_info(run_id)
    if info is None:
        raise NotFound(f"no run {run_id!r}; GET /api/runs lists them")
    return info
