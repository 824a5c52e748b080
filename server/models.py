"""Request models (pydantic -> OpenAPI). Unknown fields, NaN and out-of-range values are refused."""
from __future__ import annotations

from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field

Vec3 = tuple[float, float, float]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Empty(Strict):
    pass


class AbortRequest(Strict):
    reason: str = Field("operator", max_length=200)


class TrajectoryRequest(Strict):
    name: str = Field(..., min_length=1, max_length=40, description="a name from GET /api/trajectories or 'custom'")
    points_mm: Optional[list[Vec3]] = Field(None, min_length=2, max_length=5000,
                                            description="custom only: RCM-frame waypoints (mm)")
    duration_s: Optional[float] = Field(None, gt=0.0, le=600.0, description="default: the paper's duration")


class RunRequest(TrajectoryRequest):
    trials: int = Field(1, ge=1, le=20)
    loop: Literal["closed", "open"] = "closed"
    origin: Literal["api", "browser"] = "api"


class JogRequest(Strict):
    delta_mm: Optional[Vec3] = Field(None, description="relative step in the RCM frame, each |component| <= 20 mm")
    target_mm: Optional[Vec3] = Field(None, description="absolute RCM-frame target (mm)")
    speed_mm_s: float = Field(10.0, gt=0.0, le=20.0)


class ControlRequest(Strict):
    client_id: str = Field(..., pattern=r"^[A-Za-z0-9_.\-]{1,64}$")
    name: str = Field("", max_length=64)


class ReplayRequest(Strict):
    recording_id: str = Field(..., min_length=1, max_length=140)
    speed: float = Field(1.0, gt=0.0, le=20.0)


class ReplayControl(Strict):
    action: Literal["pause", "play", "seek", "speed", "stop"]
    t_s: Optional[float] = Field(None, ge=0.0)
    speed: Optional[float] = Field(None, gt=0.0, le=20.0)


class CalibrationRequest(Strict):
    image_id: Optional[str] = Field(None, max_length=40)
    pixels: list[tuple[float, float]] = Field(..., min_length=4, max_length=100)
    rcm_mm: list[list[float]] = Field(..., min_length=4, max_length=100)


class PlanRequest(Strict):
    image_id: str = Field(..., max_length=40)
    seed_px: Optional[tuple[float, float]] = None
    polygon_px: Optional[list[tuple[float, float]]] = Field(None, min_length=3, max_length=500)
    grid: Optional[tuple[int, int]] = None
    method: Literal["default", "paper"] = "default"
    # level following is planned with these (the start request may change them: the plan is then redone)
    flow_ml_min: float = Field(80.0, gt=0.0, le=1000.0)
    depth_mm: float = Field(1.0, ge=0.0, le=10.0)
    speed_mm_s: Optional[float] = Field(None, gt=0.0, le=30.0)


class SuctionStartRequest(Strict):
    plan_id: str = Field(..., max_length=40)
    # None = as planned; a different value re-plans the level following before starting
    flow_ml_min: Optional[float] = Field(None, gt=0.0, le=1000.0)
    depth_mm: Optional[float] = Field(None, ge=0.0, le=10.0)
    speed_mm_s: Optional[float] = Field(None, gt=0.0, le=30.0)
    # finish (pump off) once this fraction of the region's blood is gone, where the rig measures it
    # (the simulator's pool); None = follow the whole path. Where nothing measures it: the whole path.
    stop_when_cleared: Optional[float] = Field(0.98, gt=0.0, le=1.0)
    origin: Literal["api", "browser"] = "api"
