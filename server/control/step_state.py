"""The step's state as the request, recovery and health mixins see it: declarations only, no behaviour.

``ControlStep`` (step.py) creates and owns every attribute named here; ``RequestsMixin`` and
``RecoveryMixin`` read and write them through ``self``. This base only gives them their types.
"""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from vertip.core.config import RobotGeometry
    from vertip.core.types import Command, TipState
    from vertip.drivers.interfaces import CableReading, SlideState
    from vertip.server.config import ServerConfig
    from vertip.server.control.devices import DeviceIO
    from vertip.server.control.motion import Homing, Jog, Settle
    from vertip.server.control.recovery import Recovery
    from vertip.server.control.supervisor import Supervisor
    from vertip.server.pipeline import Pipeline
    from vertip.server.runs import RunState
    from vertip.server.states import State


class StepState:
    """Attribute and method declarations the mixins share with ControlStep (types only)."""

    cfg: ServerConfig
    rig: Any
    pipe: Pipeline
    clock: Callable[[], float]
    geometry: RobotGeometry
    sup: Supervisor
    io: DeviceIO
    controller: Any
    fault: dict[str, Any] | None
    health_issue: str | None
    run: RunState | None
    motion: Jog | Homing | Recovery | Settle | None
    runs: collections.OrderedDict[str, RunState]
    last_cmd: Command | None
    slide_target: float | None
    pump_on: bool
    homed: bool
    camera_absent: bool  # [camera] kind = "absent": the console runs open loop
    device_issues: dict[str, str]
    lease: Any
    _last_seq: int | None
    _last_frame_at: float
    tip_state: TipState | None
    last_desired: np.ndarray | None  # the reference of the last tick's motion
    reading: CableReading | None
    slide_state: SlideState | None
    run_started_s: float | None
    tick_n: int
    t0: float
    abort_latency_ms: collections.deque[float]
    abort_ticks: collections.deque[int]
    on_applied: Callable[[float], dict[str, Any]]
    on_run_start: Callable[[RunState], None]
    on_run_end: Callable[[RunState, dict[str, Any]], None]

    if TYPE_CHECKING:  # defined by ControlStep or the other mixin

        @property
        def state(self) -> State: ...

        def _event(self, level: str, kind: str, message: str) -> None: ...

        def _safe_call(self, device: str, fn: Callable[..., Any], *args: Any) -> bool: ...

        def _hold_here(self) -> None: ...

        def _settle_at(self, point_mm: np.ndarray | None) -> None: ...

        def measured_tip(self) -> np.ndarray | None: ...

        def stop_point(self) -> np.ndarray | None: ...

        def _reseed(self) -> None: ...

        def _set_pump(self, on: bool) -> None: ...

        def _guarded(self, cmd: Command) -> Command | None: ...

        def _write(self, cmd: Command) -> None: ...

        def _fault(self, kind: str, detail: str, device: str | None = None) -> None: ...

        def _pause(self, why: str) -> None: ...

        @property
        def jog(self) -> Jog | None: ...

        def _stale(self, ts: TipState | None, bound_s: float) -> list[str]: ...

        def _recoverable(self) -> bool: ...

        def _lose_tracking(self, now: float, stale: list[str], why: str) -> None: ...

        def commanded_tip(self) -> np.ndarray: ...

        def reference_tip(self) -> np.ndarray: ...
