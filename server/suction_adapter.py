"""Adapts vertip.core.suction (planning, level following) to the console's runs and JSON."""

from __future__ import annotations

from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry
from vertip.core.errors import InvalidInputError
from vertip.server.runs import RunSpec

INITIAL_HEIGHT_MM = 3.0  # assumed liquid height (a monocular image cannot see it)


def sim_endoscope_homography(endoscope: Any, work_plane_z_mm: float):
    """The sim endoscope's exact image->plane map (u = cx + x/s, v = cy + y/s)."""
    from vertip.core.suction import PlaneHomography

    k, s = endoscope.intrinsics, float(endoscope.mm_per_px)
    h = np.array([[s, 0.0, -k.cx * s], [0.0, s, -k.cy * s], [0.0, 0.0, 1.0]])
    return PlaneHomography(h)


def make_plan(geometry: RobotGeometry, image: dict[str, Any], body: Any) -> dict[str, Any]:
    """Plan suction on a stored image from a PlanRequest-like ``body`` (seed or polygon in image px; path in the RCM
    frame, mm, when the image is calibrated). Raises InvalidInputError for both a seed and a polygon, or a grid outside
    1..400."""
    from vertip.core.suction import Polygon, Seed, plan_suction

    region: Any = None  # a Seed or a Polygon
    if body.seed_px is not None and body.polygon_px is not None:
        raise InvalidInputError("give seed_px or polygon_px, not both")
    if body.seed_px is not None:
        region = Seed(float(body.seed_px[0]), float(body.seed_px[1]))
    elif body.polygon_px is not None:
        region = Polygon(tuple((float(u), float(v)) for u, v in body.polygon_px))
    hom = image.get("calibration")
    kw: dict[str, Any] = {}
    if body.grid is not None:
        if min(body.grid) < 1 or max(body.grid) > 400:
            raise InvalidInputError(f"grid must be (U, V) within 1..400, got {list(body.grid)}")
        kw["grid"] = tuple(int(g) for g in body.grid)
    if body.speed_mm_s is not None:
        kw["max_tip_speed_mm_s"] = float(body.speed_mm_s)
    plan = plan_suction(
        image["rgb"],
        region=region,
        homography=hom,
        geometry=geometry,
        method="paper" if body.method == "paper" else "robust",
        allow_uncalibrated=hom is None,
        initial_height_mm=INITIAL_HEIGHT_MM,
        flow_ml_min=float(body.flow_ml_min),
        depth_mm=float(body.depth_mm),
        **kw,
    )
    d = plan.to_dict()
    warnings = list(d.get("warnings", []))
    if hom is None:
        warnings.append(
            "image is not calibrated to the work surface: pixel preview only; "
            "POST /api/suction/calibration with >= 4 points before starting suction"
        )
    d.update(
        area_mm2=plan.region_area_mm2,
        est_time_s=plan.estimated_time_s,
        warnings=warnings,
        mask=np.asarray(plan.mask),
        _plan=plan,
        _request=body,
    )
    if plan.path_rcm_mm is not None:
        xy = np.asarray(plan.path_rcm_mm)[:, :2]
        d["region_rcm_mm"] = None
        if hom is not None:
            ys, xs = np.nonzero(plan.mask[::8, ::8])
            if len(xs):
                uv = np.column_stack([xs * 8.0, ys * 8.0])
                pm = hom.to_plane(uv)
                d["region_rcm_mm"] = np.column_stack([pm, np.full(len(pm), geometry.work_plane_z_mm)])
        del xy
    return d


def needs_replan(plan_d: dict[str, Any], body: Any) -> dict[str, float]:
    """Plan-request changes implied by a start request (flow, depth, speed differ from the plan's)."""
    req = plan_d["_request"]
    changes: dict[str, float] = {}
    for name in ("flow_ml_min", "depth_mm", "speed_mm_s"):
        v = getattr(body, name, None)
        if v is not None and v != getattr(req, name):
            changes[name] = float(v)
    return changes


def make_suction_spec(
    geometry: RobotGeometry,
    plan_d: dict[str, Any],
    body: Any,
    client_id: str,
    tissue_map: dict[str, Any] | None = None,
) -> RunSpec:
    """The plan's own timed path: level-following z per point (each pool with its own clock and
    area, lift-travel-dip between pools) and the pump off on transit hops (piece == -1).

    The plan's schedule assumes flat tissue at the work plane. With a ``tissue_map`` (the site's
    tissue elevation grid: ``floor_mm``, ``origin_mm``, ``cell_mm``; the simulator's field has
    one, hardware none) no point is commanded closer than the floor margin to the highest tissue
    under the opening: the schedule alone would push the tip into tissue wherever it rises above
    the work plane."""
    from vertip.core.suction.field import highest_tissue_mm
    from vertip.core.suction.level import DEFAULT_FLOOR_MARGIN_MM

    plan = plan_d["_plan"]
    path = np.asarray(plan.robot_path_mm(), float).copy()  # CalibrationRequiredError (422) when uncalibrated
    t = np.asarray(plan.path_t_s, float)
    path[:, 2] = np.asarray(plan.tip_z_setpoint_mm, float)
    raised = 0
    if tissue_map is not None:
        top = highest_tissue_mm(
            tissue_map["floor_mm"],
            tissue_map["origin_mm"],
            float(tissue_map["cell_mm"]),
            path[:, :2],
            geometry.suction_channel_mm,
        )
        limit = geometry.work_plane_z_mm - top - DEFAULT_FLOOR_MARGIN_MM  # +z toward the tissue
        raised = int(np.sum(path[:, 2] > limit + 1e-9))
        path[:, 2] = np.minimum(path[:, 2], limit)
    sucking = np.asarray(plan.piece) >= 0
    keep = np.concatenate([[True], np.diff(t) > 1e-6])
    path, t, sucking = path[keep], t[keep] - t[0], sucking[keep]
    if len(path) < 2:
        raise InvalidInputError("the suction path has fewer than 2 distinct points; pick a larger region")
    req = plan_d["_request"]
    return RunSpec(
        kind="suction",
        name="suction",
        t_s=t,
        points_mm=path,
        duration_s=float(t[-1]),
        trials=1,
        loop="closed",
        origin=body.origin,
        client_id=client_id,
        pump=True,
        pump_schedule=sucking,
        meta={
            "plan": {
                k: plan_d.get(k)
                for k in (
                    "plan_id",
                    "image_id",
                    "area_mm2",
                    "coverage",
                    "reachable_fraction",
                    "path_length_mm",
                    "est_time_s",
                )
            },
            "flow_ml_min": float(req.flow_ml_min),
            "depth_mm": float(req.depth_mm),
            "stop_when_cleared": getattr(body, "stop_when_cleared", None),
            "raised_over_tissue_points": raised,  # points lifted to the tissue map's floor margin
        },
    )
