"""The tick's typed record and its three readings: recording row, telemetry message, report input.

One frozen, versioned ``TickRecord`` per control tick; the recorder, the telemetry fan-out, the
replayer and the report all go through the conversions here, so a column is named in one place.
The recording row stays the flat scalar JSON line pandas loads (schema 1 recordings, such as the
shipped demo, are read by the same ``from_row``: missing columns become None).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, overload

import numpy as np
from numpy.typing import ArrayLike

TICK_SCHEMA_VERSION = 2  # 1: flat rows without the "schema" column (before server/control/)

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class EventRecord:
    """Something a person should see: a fault, a state change, a warning. ``t_s`` since loop start."""

    t_s: float
    level: str  # info | warning | error
    kind: str  # e.g. "fault.slide", "abort", "run_end"
    message: str

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form."""
        return {"t_s": self.t_s, "level": self.level, "kind": self.kind, "message": self.message}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> EventRecord:
        """From the plain-JSON form (missing fields default)."""
        return EventRecord(
            float(d.get("t_s") or 0.0), str(d.get("level", "info")), str(d.get("kind", "")), str(d.get("message", ""))
        )


@dataclass(frozen=True)
class RunTag:
    """Which run (and where in it) a tick belongs to."""

    run_id: str
    trial: int
    phase: str  # approach | settle | track
    run_t_s: float
    sample: bool  # this tick is a tracking sample of the run's table
    progress: float | None = None


@dataclass(frozen=True)
class TickRecord:
    """Everything one tick did, in the RCM frame (mm, rad, deg only for Θ)."""

    tick: int
    t_s: float  # since loop start (loop clock)
    wall_s: float  # UNIX time at tick start
    state: str
    run: RunTag | None
    desired_tip_mm: Vec3 | None
    tip_mm: Vec3 | None  # estimated (camera) tip
    seg_tips_mm: tuple[Vec3, ...] | None
    error_mm: float | None
    theta_deg: float | None
    psi_rad: tuple[float, ...] | None  # commanded, after the limits guard
    cables_mm: tuple[float, ...] | None  # what was actually sent
    h_mm: float | None
    h_meas_mm: float | None
    pump_on: bool
    degraded: str | None
    clamped: tuple[str, ...]
    period_ms: float | None
    compute_ms: float
    overrun: bool
    device_errors: tuple[str, ...] = ()  # per-device read/write failures of this tick, named
    extra: tuple[tuple[str, float], ...] = ()  # scalar measurements (e.g. suction_fraction_removed)
    events: tuple[EventRecord, ...] = field(default_factory=tuple)
    schema: int = TICK_SCHEMA_VERSION


@overload
def vec3(v: ArrayLike) -> Vec3:
    """Array-like (3,) -> a plain float triple."""


@overload
def vec3(v: None) -> None:
    """None stays None."""


def vec3(v: ArrayLike | None) -> Vec3 | None:
    """Array-like (3,) -> a plain float triple (None stays None)."""
    if v is None:
        return None
    a = np.asarray(v, float).reshape(-1)
    return (float(a[0]), float(a[1]), float(a[2]))


def to_row(t: TickRecord) -> dict[str, Any]:
    """The recording's tick line: flat scalars (``pandas.read_json(lines=True)`` gives a table)."""
    r = t.run
    row: dict[str, Any] = {
        "type": "tick",
        "schema": t.schema,
        "tick": t.tick,
        "t_s": round(t.t_s, 6),
        "wall_s": t.wall_s,
        "state": t.state,
        "run_id": None if r is None else r.run_id,
        "trial": None if r is None else r.trial,
        "phase": None if r is None else r.phase,
        "run_t_s": None if r is None else round(r.run_t_s, 6),
        "sample": bool(r.sample) if r is not None else False,
        "error_mm": t.error_mm,
        "theta_deg": t.theta_deg,
        "h_mm": t.h_mm,
        "h_meas_mm": t.h_meas_mm,
        "pump_on": t.pump_on,
        "degraded": t.degraded,
        "clamped": ",".join(t.clamped),
        "period_ms": t.period_ms,
        "compute_ms": round(t.compute_ms, 3),
        "overrun": t.overrun,
        "device_errors": "; ".join(t.device_errors),
    }
    for i, a in enumerate("xyz"):
        row[f"des_{a}_mm"] = None if t.desired_tip_mm is None else t.desired_tip_mm[i]
        row[f"tip_{a}_mm"] = None if t.tip_mm is None else t.tip_mm[i]
    for k, p in enumerate(t.seg_tips_mm or ()):
        for i, a in enumerate("xyz"):
            row[f"seg{k + 1}_{a}_mm"] = p[i]
    for i, v in enumerate(t.psi_rad or ()):
        row[f"psi{i}_rad"] = v
    for i, v in enumerate(t.cables_mm or ()):
        row[f"q{i}_mm"] = v
    for key, v in t.extra:
        row[key] = v
    return row


def event_rows(t: TickRecord) -> list[dict[str, Any]]:
    """The tick's events as recording rows (``type: event``)."""
    return [{"type": "event", **e.to_dict()} for e in t.events]


def from_row(
    row: Mapping[str, Any], n_segments: int = 2, n_cables: int = 6, events: tuple[EventRecord, ...] = ()
) -> TickRecord:
    """A recording row (schema 1 or 2) back into a TickRecord."""

    def v3(p):
        return None if row.get(f"{p}_x_mm") is None else tuple(float(row[f"{p}_{a}_mm"]) for a in "xyz")

    segs = tuple(v3(f"seg{k + 1}") for k in range(n_segments))
    psi: list[Any] = [row.get(f"psi{i}_rad") for i in range(2 * n_segments)]
    q: list[Any] = [row.get(f"q{i}_mm") for i in range(n_cables)]
    run = None
    if row.get("run_id") is not None:
        run = RunTag(
            str(row["run_id"]),
            int(row.get("trial") or 1),
            str(row.get("phase") or ""),
            float(row.get("run_t_s") or 0.0),
            bool(row.get("sample", False)),
        )
    extra = tuple(
        (k, v)
        for k, v in row.items()
        if k.startswith(("suction_", "truth_")) and isinstance(v, (int, float)) and not isinstance(v, bool)
    )
    devs = row.get("device_errors") or ""
    return TickRecord(
        tick=int(row["tick"]),
        t_s=float(row["t_s"]),
        wall_s=float(row.get("wall_s") or 0.0),
        state=str(row["state"]),
        run=run,
        desired_tip_mm=v3("des"),
        tip_mm=v3("tip"),
        seg_tips_mm=None if segs[0] is None else segs,
        error_mm=row.get("error_mm"),
        theta_deg=row.get("theta_deg"),
        psi_rad=None if psi[0] is None else tuple(psi),
        cables_mm=None if q[0] is None else tuple(q),
        h_mm=row.get("h_mm"),
        h_meas_mm=row.get("h_meas_mm"),
        pump_on=bool(row.get("pump_on")),
        degraded=row.get("degraded"),
        clamped=tuple(c for c in str(row.get("clamped") or "").split(",") if c),
        period_ms=row.get("period_ms"),
        compute_ms=float(row.get("compute_ms") or 0.0),
        overrun=bool(row.get("overrun", False)),
        device_errors=tuple(d for d in devs.split("; ") if d),
        extra=extra,
        events=events,
        schema=int(row.get("schema", 1)),
    )


def to_telemetry(t: TickRecord, *, replay: bool = False) -> dict[str, Any]:
    """The WebSocket message of one tick (what the page and the scene draw)."""
    r = t.run
    return {
        "type": "tick",
        "replay": replay,
        "tick": t.tick,
        "t_s": t.t_s,
        "wall_s": t.wall_s,
        "state": t.state,
        "schema": t.schema,
        "desired_tip_mm": None if t.desired_tip_mm is None else list(t.desired_tip_mm),
        "tip_mm": None if t.tip_mm is None else list(t.tip_mm),
        "seg_tips_mm": [None] * 2 if t.seg_tips_mm is None else [list(p) for p in t.seg_tips_mm],
        "error_mm": t.error_mm,
        "theta_deg": t.theta_deg,
        "psi_rad": None if t.psi_rad is None else list(t.psi_rad),
        "cables_mm": None if t.cables_mm is None else list(t.cables_mm),
        "h_mm": t.h_mm,
        "pump_on": t.pump_on,
        "degraded": t.degraded,
        "device_errors": list(t.device_errors),
        "run": None if r is None else {"run_id": r.run_id, "trial": r.trial, "phase": r.phase, "progress": r.progress},
        "events": [e.to_dict() for e in t.events],
        "loop": {"period_ms": t.period_ms, "compute_ms": t.compute_ms, "overrun": t.overrun},
        # simulator only: the true tip error/Θ beside the camera's (None on hardware)
        "truth": {k[len("truth_") :]: v for k, v in t.extra if k.startswith("truth_")} or None,
    }


def telemetry_from_record(
    row: Mapping[str, Any], n_segments: int, n_cables: int, run: Any = None, replay: bool = False
) -> dict[str, Any]:
    """A recorded row (any schema) as the telemetry message a live tick would have sent."""
    evs = tuple(EventRecord.from_dict(e) for e in row.get("events", ()) or ())
    return to_telemetry(from_row(row, n_segments, n_cables, evs), replay=replay)


def report_sample(t: TickRecord) -> tuple[Vec3, Vec3, float] | None:
    """The report's input from one tick: (desired, measured, Θ) when it is a tracking sample."""
    if t.run is None or not t.run.sample or t.desired_tip_mm is None or t.tip_mm is None:
        return None
    return t.desired_tip_mm, t.tip_mm, float(t.theta_deg or 0.0)


class TelemetryText:
    """One tick's telemetry JSON, serialised where it is sent instead of inside the tick: on the
    control process's outbox thread when the message is pickled (``__reduce__``: the API process
    receives a plain ``str``), or by ``str()`` on the event loop when the loop runs in-process."""

    __slots__ = ("_rec", "_text")

    def __init__(self, rec: TickRecord):
        self._rec = rec
        self._text: str | None = None

    def __str__(self) -> str:
        if self._text is None:
            from vertip.server.recording import dumps

            self._text = dumps(to_telemetry(self._rec))
        return self._text

    def __reduce__(self):
        return (str, (str(self),))
