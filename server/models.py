"""Request models (pydantic -> OpenAPI). Strict on purpose: a number is a JSON number (never a
boolean or a string), an integer is an integer, every array has its shape, every speed,
duration and coordinate has a minimum and a maximum in the schema; unknown fields and NaN are
refused. Each refusal is a 422 that names its field.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from vertip.server.auth import CLIENT_ID_RE

# Strict bounded numbers. Spelled as `Annotated[...]` aliases (not built by a helper function)
# so the type checker sees a float/int and the schema still carries the bounds.
Coord_mm = Annotated[float, Field(strict=True, ge=-1000.0, le=1000.0, description="RCM-frame coordinate (mm)")]
Vec3_mm = tuple[Coord_mm, Coord_mm, Coord_mm]
Step_mm = Annotated[float, Field(strict=True, ge=-20.0, le=20.0, description="jog step component (mm)")]
Pixel = Annotated[float, Field(strict=True, ge=-100_000.0, le=100_000.0, description="image coordinate (px)")]
Px2 = tuple[Pixel, Pixel]
Surface_mm = Annotated[float, Field(strict=True, ge=-1000.0, le=1000.0, description="work-surface coordinate (mm)")]
Speed = Annotated[float, Field(strict=True, ge=0.05, le=20.0, description="replay speed factor")]
Duration_s = Annotated[float, Field(strict=True, ge=0.5, le=600.0, description="default: the paper's duration")]
Trials = Annotated[int, Field(strict=True, ge=1, le=20)]
JogSpeed_mm_s = Annotated[float, Field(strict=True, ge=0.1, le=20.0, description="jog speed (mm/s)")]
SeekTime_s = Annotated[float, Field(strict=True, ge=0.0, le=86400.0, description="seek target (s)")]
GridCells = Annotated[int, Field(strict=True, ge=1, le=200)]
Flow = Annotated[float, Field(strict=True, ge=1.0, le=1000.0, description="pump flow (ml/min)")]
Depth = Annotated[float, Field(strict=True, ge=0.0, le=10.0, description="suction depth below the level (mm)")]
SuctionSpeed = Annotated[float, Field(strict=True, ge=0.1, le=30.0, description="path speed (mm/s)")]
ClearedFraction = Annotated[float, Field(strict=True, gt=0.0, le=1.0, description="fraction of the region's blood")]


class Strict(BaseModel):
    """Request body base: unknown fields and NaN/inf are rejected with 422."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Empty(Strict):
    """A request that takes no fields."""


class AbortRequest(Strict):
    """Body of POST /api/abort: why the motion is stopped."""

    reason: str = Field("operator", max_length=200)


class TrajectoryRequest(Strict):
    """A trajectory by name, or ``custom`` with RCM-frame waypoints (mm) and a duration (s)."""

    name: str = Field(..., min_length=1, max_length=40, description="a name from GET /api/trajectories or 'custom'")
    points_mm: list[Vec3_mm] | None = Field(
        None, min_length=2, max_length=5000, description="custom only: RCM-frame waypoints (mm)"
    )
    duration_s: Duration_s | None = None


class RunRequest(TrajectoryRequest):
    """Body of POST /api/runs: a trajectory, how many trials, closed or open loop."""

    trials: Trials = 1
    loop: Literal["closed", "open"] = "closed"
    origin: Literal["api", "browser"] = "api"


class JogRequest(Strict):
    """Body of POST /api/jog: a relative step or an absolute target (RCM frame, mm), and a speed (mm/s)."""

    delta_mm: tuple[Step_mm, Step_mm, Step_mm] | None = Field(
        None, description="relative step in the RCM frame, each |component| <= 20 mm"
    )
    target_mm: Vec3_mm | None = Field(None, description="absolute RCM-frame target (mm)")
    speed_mm_s: JogSpeed_mm_s = 10.0


class ControlRequest(Strict):
    """Body of POST /api/control/acquire: client kind and display name."""

    client_id: str | None = Field(
        None,
        pattern=CLIENT_ID_RE.pattern,
        description="what kind of client this is ('browser', 'cli', ...): the start of "
        "its public id; identity is the lease secret, not this",
    )
    name: str = Field("", max_length=64, description="display name (the public id is appended)")


class ReleaseRequest(Strict):
    """Body of POST /api/control/release (the lease is the X-Lease header)."""

    client_id: str | None = Field(None, pattern=CLIENT_ID_RE.pattern, description="ignored (kept for old clients)")


class ReplayRequest(Strict):
    """Body of POST /api/replays: the recording, speed factor, and the telemetry stream to play into."""

    recording_id: str = Field(..., min_length=1, max_length=140)
    speed: Speed = 1.0
    stream_id: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9_\-]{8,64}$",
        description="the telemetry socket's stream_id (from its hello message): the "
        "replay plays only there. Without it the replay plays into the shared "
        "view (every stream and the 3-D scene) and needs the lease",
    )


class ReplayControl(Strict):
    """Body of a replay control request: pause, play, seek to ``t_s`` (s), change speed, stop."""

    action: Literal["pause", "play", "seek", "speed", "stop"]
    t_s: SeekTime_s | None = None
    speed: Speed | None = None


class CalibrationRequest(Strict):
    """Body of POST /api/suction/calibration: image px and matching RCM-frame points (mm), at least 4 pairs."""

    image_id: str | None = Field(None, max_length=40)
    pixels: list[Px2] = Field(..., min_length=4, max_length=100)
    rcm_mm: list[tuple[Surface_mm, Surface_mm] | tuple[Surface_mm, Surface_mm, Surface_mm]] = Field(
        ..., min_length=4, max_length=100, description="[x, y] or [x, y, z] per pixel (mm)"
    )


class PlanRequest(Strict):
    """Body of POST /api/suction/plan: region (seed or polygon, image px), grid, method, and flow (ml/min), depth (mm),
    speed (mm/s) for level following."""

    image_id: str = Field(..., max_length=40)
    seed_px: Px2 | None = None
    polygon_px: list[Px2] | None = Field(None, min_length=3, max_length=500)
    grid: tuple[GridCells, GridCells] | None = None
    method: Literal["default", "paper"] = "default"
    # level following is planned with these (the start request may change them: the plan is then redone)
    flow_ml_min: Flow = 80.0
    depth_mm: Depth = 1.0
    speed_mm_s: SuctionSpeed | None = None


class SuctionStartRequest(Strict):
    """Body of POST /api/suction/start: the plan, optional flow/depth/speed overrides (a change re-plans), the
    cleared fraction to stop at, and whether to re-plan and go on until the field is clear (``continuous``)."""

    plan_id: str | None = Field(None, max_length=40, description="the plan to follow (strategy 'path' only)")
    strategy: Literal["path", "live"] | None = Field(
        None,
        description="'path': follow the plan's path with its level schedule (needs plan_id); 'live': drain each "
        "measured pool from its lowest point on the site's tissue map, re-deciding on every endoscope measurement, "
        "until the field is measured clear or t_max_s (no plan_id; needs a tissue map, the simulator's field has "
        "one). Default: 'path' with a plan_id, else 'live'",
    )
    t_max_s: float = Field(
        120.0, strict=True, ge=5.0, le=1800.0, description="strategy 'live' only: the run's time limit (s)"
    )
    # None = as planned; a different value re-plans the level following before starting
    flow_ml_min: Flow | None = None
    depth_mm: Depth | None = None
    speed_mm_s: SuctionSpeed | None = None
    # finish (pump off) once this fraction of the region's blood is gone, where the rig measures it
    # (the simulator's pool); None = follow the whole path. Where nothing measures it: the whole path.
    stop_when_cleared: ClearedFraction | None = 0.98
    origin: Literal["api", "browser"] = "api"
    continuous: bool = Field(
        False,
        strict=True,
        description="continuous suction (needs a plan on a captured endoscope frame): when the run completes and the "
        "live measurement still shows blood worth a plan (blood left, or outside the plan), the console captures a "
        "frame, re-plans from the measured blood (same flow, depth, speed, stop_when_cleared) and starts the next run "
        "on its own, until the field is measured clear, max_replans is reached, or the operator aborts, pauses or "
        "loses the lease (any of which ends the mode for good). Each re-plan is a 'replan' event in the recording "
        "of the run it starts. With strategy 'live': keep watching (and draining new bleeding) after the field is "
        "measured clear, until t_max_s",
    )
    max_replans: int = Field(
        20, strict=True, ge=1, le=100, description="continuous only: the most re-plans (runs after the first) it makes"
    )
