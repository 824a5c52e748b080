"""The console server's frozen configuration (one concern: how the server runs)."""

from __future__ import annotations

import secrets
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.errors import ConfigError
from vertip.core.validation import check, check_choice, require

LOCAL_HOSTS = ("127.0.0.1", "localhost", "::1")


def parse_camera_profile(text: str) -> tuple[tuple[int, int], float]:
    """``"848x480@60"`` -> ((848, 480), 60.0); ConfigError naming the accepted form."""
    import re

    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*@\s*([0-9.]+)\s*", str(text))
    if not m:
        raise ConfigError(f"camera profile must look like 848x480@60 (WIDTHxHEIGHT@FPS), got {text!r}")
    fps = check("camera_fps", float(m.group(3)), gt=0.0, le=240.0)
    return (int(m.group(1)), int(m.group(2))), fps


@dataclass(frozen=True)
class ServerConfig:
    """Everything the console server runs with (CLI flags and TOML); validated on construction, raising
    InvalidInputError for out-of-range values."""

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None  # None: a random one is generated (only allowed on localhost)
    rate_hz: float = 20.0
    recordings_dir: Path = Path("recordings")
    scenario: str = "paper"
    seed: int = 0
    hardware: str | None = None  # path of a hardware TOML; None = simulator
    camera_calibration: str | None = None  # hardware: JSON {"camera_to_rcm": 4x4}
    dynamics_calibration: str | None = None  # `vertip calibrate dynamics` file (default law's model)
    cable_calibration: str | None = None  # hardware: pretension zero file (drivers/zeroing.py), applied explicitly
    viser: bool = True
    viser_port: int = 0  # 0 = any free port (read back with get_port())
    lease_s: float = 3.0  # control lease lapses after this silence
    # dead-man: any motion (run, jog, homing) whose owner's heartbeat is silent this long pauses
    # (a run) or stops (a jog, homing); None switches it off (only for tests of other things)
    deadman_s: float | None = 1.0
    run_settle_s: float = 2.0  # a run holds its first point this long before timing starts
    device_budget_s: float = 0.025  # hardware: longest a tick waits for one device call (late twice: FAULT)
    action_budget_s: float = 2.0  # hardware: longest an operator action (enable, reset, reboot) waits
    slide_status_max_age_s: float = 0.3  # a slide status older than this (GRBL silent) is a FAULT
    max_body_bytes: int = 2_000_000
    max_image_bytes: int = 25_000_000
    jog_speed_max_mm_s: float = 20.0
    approach_speed_mm_s: float = 25.0  # move to a trajectory's first point before timing starts
    camera_stale_s: float = 0.5  # no new frame for this long -> FAULT
    camera_first_frame_s: float = 3.0  # a camera just opened (a RealSense takes ~1-2 s to stream) gets this long
    marker_fault_s: float = 1.0  # a marker unseen this long while moving -> FAULT
    homing_timeout_s: float = 30.0
    home_cable_speed_mm_s: float = 10.0
    telemetry_queue: int = 8
    telemetry_rate_hz: float = 30.0  # a viewer's default rate (newest wins); ?rate_hz= on the socket picks its own
    geometry: RobotGeometry = field(default_factory=lambda: DEFAULT_GEOMETRY)
    camera_fps: float = 20.0
    # a simulated camera's grabber renders only between control ticks (its numpy/OpenCV work would
    # otherwise take the GIL from the tick at every hand-over); off: renders whenever a frame is due
    camera_between_ticks: bool = True
    # track each new frame on a worker thread right after a tick ends (server/control/vision.py),
    # not inside the tick that first sees it. None: when the loop outruns the camera (100 Hz on
    # 60 fps), where a frame's tracking set the tick's p99; at 20 Hz on 20 fps it would add a tick
    # of latency to every measurement
    track_between_ticks: bool | None = None
    camera_size_px: tuple[int, int] = (640, 480)  # colour+aligned depth stream (sim: 640x480 or 848x480)
    control_nice: int | None = -10  # nice of the control thread (needs the permission; None: leave it)
    # SCHED_FIFO priority of the control thread when it has its own process (needs the permission,
    # else control_nice applies; the kernel's RT throttling still leaves the machine 5 %). None: off
    control_rt_priority: int | None = 20
    # the control loop in its own process (serve's default: no GIL shared with the API); off:
    # a thread of this process (tests with stand-in rigs, `vertip run` in-process)
    control_process: bool = False
    planner_process: bool = True  # suction planning in a child process (off: a thread, e.g. in tests)
    # Host names the console answers to besides 127.0.0.1, localhost, [::1] and the bind address
    # (DNS-rebinding guard): e.g. ("vertip-or3.hospital.lan",)
    allowed_hosts: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        check("rate_hz", self.rate_hz, ge=1.0, le=500.0)
        check("port", self.port, ge=0, le=65535, integer=True)
        if self.host not in LOCAL_HOSTS and not self.token:
            raise ConfigError(
                f"binding to {self.host!r} (beyond localhost) needs an explicit --token; "
                "generate one with: python -c 'import secrets; print(secrets.token_urlsafe(24))'"
            )
        require(self.token is None or len(self.token) >= 8, "token", "***", "at least 8 characters")
        for name in (
            "lease_s",
            "jog_speed_max_mm_s",
            "approach_speed_mm_s",
            "camera_stale_s",
            "camera_first_frame_s",
            "marker_fault_s",
            "homing_timeout_s",
            "home_cable_speed_mm_s",
            "camera_fps",
            "device_budget_s",
            "action_budget_s",
            "slide_status_max_age_s",
            "telemetry_rate_hz",
        ):
            check(name, getattr(self, name), gt=0.0)
        if self.deadman_s is not None:
            check("deadman_s", self.deadman_s, gt=0.0, lt=float(self.lease_s) + 60.0)
        check("run_settle_s", self.run_settle_s, ge=0.0, le=30.0)
        if self.control_rt_priority is not None:
            check("control_rt_priority", self.control_rt_priority, ge=1, le=99, integer=True)
        from vertip.core.types import D435_PROFILES

        size = tuple(int(v) for v in self.camera_size_px)
        check_choice("camera_size_px", size, sorted(D435_PROFILES))
        object.__setattr__(self, "camera_size_px", size)
        object.__setattr__(self, "recordings_dir", Path(self.recordings_dir))
        object.__setattr__(self, "allowed_hosts", tuple(str(h).strip().lower() for h in self.allowed_hosts))

    @property
    def period_s(self) -> float:
        """Control tick period, s (1 / ``rate_hz``)."""
        return 1.0 / float(self.rate_hz)

    @property
    def camera_profile(self) -> str:
        """``WxH@FPS`` (what ``--camera`` takes)."""
        return f"{self.camera_size_px[0]}x{self.camera_size_px[1]}@{self.camera_fps:g}"

    def with_token(self) -> ServerConfig:
        """Same config with a token filled in (random when none was configured)."""
        return self if self.token else replace(self, token=secrets.token_urlsafe(18))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready copy for recordings and /api/config: paths as strings, geometry as a dict, token masked."""
        d = {f.name: getattr(self, f.name) for f in fields(self)}
        d["recordings_dir"] = str(self.recordings_dir)
        d["geometry"] = self.geometry.to_dict()
        d["token"] = "***" if self.token else None  # never written to recordings
        return d
