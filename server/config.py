"""The console server's frozen configuration (one concern: how the server runs)."""
from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field, fields, asdict, replace
from pathlib import Path
from typing import Any, Mapping

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.errors import ConfigError

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


@dataclass(frozen=True)
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None  # None: a random one is generated (only allowed on localhost)
    rate_hz: float = 20.0
    recordings_dir: Path = Path("recordings")
    scenario: str = "paper"
    seed: int = 0
    hardware: str | None = None  # path of a hardware TOML; None = simulator
    camera_calibration: str | None = None  # hardware: JSON {"camera_to_rcm": 4x4}
    cable_calibration: str | None = None  # hardware: pretension zero file (drivers/zeroing.py), applied explicitly
    viser: bool = True
    viser_port: int = 0  # 0 = any free port (read back with get_port())
    lease_s: float = 3.0  # control lease lapses after this silence
    browser_silence_s: float = 1.0  # a browser-started run pauses after this silence
    max_body_bytes: int = 2_000_000
    max_image_bytes: int = 25_000_000
    jog_speed_max_mm_s: float = 20.0
    approach_speed_mm_s: float = 25.0  # move to a trajectory's first point before timing starts
    camera_stale_s: float = 0.5  # no new frame for this long -> FAULT
    marker_fault_s: float = 1.0  # a marker unseen this long while moving -> FAULT
    homing_timeout_s: float = 30.0
    home_cable_speed_mm_s: float = 10.0
    telemetry_queue: int = 8
    geometry: RobotGeometry = field(default_factory=lambda: DEFAULT_GEOMETRY)
    camera_fps: float = 20.0
    control_nice: int | None = -10  # nice of the control thread (needs the permission; None: leave it)
    # SCHED_FIFO priority of the control thread when it has its own process (needs the permission,
    # else control_nice applies; the kernel's RT throttling still leaves the machine 5 %). None: off
    control_rt_priority: int | None = 20
    # the control loop in its own process (serve's default: no GIL shared with the API); off:
    # a thread of this process (tests with stand-in rigs, `vertip run` in-process)
    control_process: bool = False
    planner_process: bool = True  # suction planning in a child process (off: a thread, e.g. in tests)

    def __post_init__(self) -> None:
        if not (1.0 <= float(self.rate_hz) <= 500.0) or not math.isfinite(self.rate_hz):
            raise ConfigError(f"rate_hz must be in [1, 500], got {self.rate_hz}")
        if not (0 <= int(self.port) <= 65535):
            raise ConfigError(f"port must be in [0, 65535], got {self.port}")
        if self.host not in LOCAL_HOSTS and not self.token:
            raise ConfigError(
                f"binding to {self.host!r} (beyond localhost) needs an explicit --token; "
                "generate one with: python -c 'import secrets; print(secrets.token_urlsafe(24))'")
        if self.token is not None and len(self.token) < 8:
            raise ConfigError("token must be at least 8 characters")
        for name in ("lease_s", "browser_silence_s", "jog_speed_max_mm_s", "approach_speed_mm_s",
                     "camera_stale_s", "marker_fault_s", "homing_timeout_s", "home_cable_speed_mm_s",
                     "camera_fps"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if self.control_rt_priority is not None and not (1 <= int(self.control_rt_priority) <= 99):
            raise ConfigError(f"control_rt_priority must be in [1, 99] or None, got {self.control_rt_priority}")
        object.__setattr__(self, "recordings_dir", Path(self.recordings_dir))

    @property
    def period_s(self) -> float:
        return 1.0 / float(self.rate_hz)

    def with_token(self) -> "ServerConfig":
        """Same config with a token filled in (random when none was configured)."""
        return self if self.token else replace(self, token=secrets.token_urlsafe(18))

    def to_dict(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["recordings_dir"] = str(self.recordings_dir)
        d["geometry"] = self.geometry.to_dict()
        d["token"] = "***" if self.token else None  # never written to recordings
        return d
