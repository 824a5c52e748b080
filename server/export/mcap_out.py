"""Recording -> MCAP (JSON messages with JSON Schemas) that Foxglove opens.

Frames: ``world`` (z up) -> ``rcm`` (the RCM frame, +z toward the surface, so a half turn about
x) -> ``tip`` (measured tip position, orientation of the commanded configuration's model) and
``tip_reference``. 3-D positions are in metres, as Foxglove expects; the plain signal channels
keep the recording's units (mm, rad, deg) in their field names.

Timestamps: the loop's start wall time (``wall_s`` on every tick) + the tick's ``t_s``. Events
and state changes go to ``/log`` as foxglove.Log. The endoscope frames a suction run recorded
(2 Hz, JPEG) go to ``/endoscope/image``. The tracking camera's frames are not recorded; for a simulated
recording ``camera_hz`` > 0 re-renders the simulated RGB camera from the recorded commanded
configuration (channel metadata says so), which is what Foxglove's Image panel then shows.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vertip.core.config import RobotGeometry
from vertip.core.kinematics import forward
from vertip.server.recording import Recording, dumps

from .schemas import schema_bytes

M = 1e-3
LOG_LEVEL = {"debug": 1, "info": 2, "warning": 3, "warn": 3, "error": 4, "fault": 5, "critical": 5}
RCM_IN_WORLD = (1.0, 0.0, 0.0, 0.0)  # x, y, z, w: half turn about x (RCM +z points down)


def _time(t_s: float) -> dict[str, int]:
    ns = int(round(t_s * 1e9))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _v3(p, scale: float = M) -> dict[str, float]:
    return {"x": float(p[0]) * scale, "y": float(p[1]) * scale, "z": float(p[2]) * scale}


def _q(r: np.ndarray) -> dict[str, float]:
    x, y, z, w = Rotation.from_matrix(np.asarray(r, float)).as_quat()
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _vec(tick: dict[str, Any], prefix: str) -> list[float] | None:
    v = [tick.get(f"{prefix}_{a}_mm") for a in "xyz"]
    return [float(x) for x in v if x is not None] if all(x is not None for x in v) else None


@dataclass
class Channels:
    """Channel id per topic, registered on first use (so an absent signal has no channel)."""

    writer: Any
    ids: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, int] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)

    def write(self, topic: str, schema: str, t_s: float, msg: dict[str, Any] | str) -> None:
        """Write one JSON message on ``topic`` at ``t_s`` (s, stored as ns), registering the topic and its schema on
        first use."""
        if topic not in self.ids:
            if schema not in self.schemas:
                self.schemas[schema] = self.writer.register_schema(
                    name=schema, encoding="jsonschema", data=schema_bytes(schema)
                )
            self.ids[topic] = self.writer.register_channel(
                topic=topic,
                message_encoding="json",
                schema_id=self.schemas[schema],
                metadata=self.metadata.get(topic, {}),
            )
        ns = int(round(t_s * 1e9))
        data = (msg if isinstance(msg, str) else dumps(msg)).encode()
        n = self.counts.get(topic, 0)
        self.writer.add_message(channel_id=self.ids[topic], log_time=ns, publish_time=ns, sequence=n, data=data)
        self.counts[topic] = n + 1


def _static(ch: Channels, t0: float, ref_mm: np.ndarray | None) -> None:
    ch.write(
        "/tf_static",
        "foxglove.FrameTransform",
        t0,
        {
            "timestamp": _time(t0),
            "parent_frame_id": "world",
            "child_frame_id": "rcm",
            "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
            "rotation": dict(zip("xyzw", RCM_IN_WORLD, strict=False)),
        },
    )
    if ref_mm is not None and len(ref_mm) > 1:
        ch.write(
            "/reference_path",
            "foxglove.SceneUpdate",
            t0,
            {
                "deletions": [],
                "entities": [
                    {
                        "timestamp": _time(t0),
                        "frame_id": "rcm",
                        "id": "reference_path",
                        "lifetime": {"sec": 0, "nsec": 0},
                        "frame_locked": True,
                        "metadata": [],
                        "spheres": [],
                        "lines": [
                            {
                                "type": 0,
                                "pose": {"position": _v3((0, 0, 0)), "orientation": _q(np.eye(3))},
                                "thickness": 1.5,
                                "scale_invariant": True,
                                "points": [_v3(p) for p in ref_mm],
                                "color": {"r": 0.1, "g": 0.7, "b": 0.1, "a": 1.0},
                                "colors": [],
                                "indices": [],
                            }
                        ],
                    }
                ],
            },
        )


def _tick(ch: Channels, geometry: RobotGeometry, tick: dict[str, Any], t: float) -> None:
    ts = _time(t)
    n_seg, n_cab = geometry.n_segments, geometry.n_cables
    psi = [tick.get(f"psi{i}_rad") for i in range(2 * n_seg)]
    q = [tick.get(f"q{i}_mm") for i in range(n_cab)]
    have_psi = all(v is not None for v in psi)
    tip, des = _vec(tick, "tip"), _vec(tick, "des")
    r_tip = np.eye(3)
    if have_psi and tick.get("h_mm") is not None:
        pose = forward(geometry, np.asarray(psi, float), float(tick["h_mm"]))
        r_tip = pose.tip_rotation
    if tip is not None:
        ch.write(
            "/tf",
            "foxglove.FrameTransform",
            t,
            {
                "timestamp": ts,
                "parent_frame_id": "rcm",
                "child_frame_id": "tip",
                "translation": _v3(tip),
                "rotation": _q(r_tip),
            },
        )
        ch.write(
            "/tip/pose",
            "foxglove.PoseInFrame",
            t,
            {"timestamp": ts, "frame_id": "rcm", "pose": {"position": _v3(tip), "orientation": _q(r_tip)}},
        )
    if des is not None:  # the reference is a vertical tip: the RCM frame's own orientation
        ch.write(
            "/tip/reference",
            "foxglove.PoseInFrame",
            t,
            {"timestamp": ts, "frame_id": "rcm", "pose": {"position": _v3(des), "orientation": _q(np.eye(3))}},
        )
    segs = [_vec(tick, f"seg{k + 1}") for k in range(n_seg)]
    if any(s is not None for s in segs):
        spheres = [
            {
                "pose": {"position": _v3(p), "orientation": _q(np.eye(3))},
                "size": _v3((4.0, 4.0, 4.0)),
                "color": {"r": 0.15, "g": 0.35, "b": 1.0, "a": 1.0},
            }
            for p in segs
            if p is not None
        ]
        ch.write(
            "/markers",
            "foxglove.SceneUpdate",
            t,
            {
                "deletions": [],
                "entities": [
                    {
                        "timestamp": ts,
                        "frame_id": "rcm",
                        "id": "segment_tips",
                        "lifetime": {"sec": 0, "nsec": 0},
                        "frame_locked": False,
                        "metadata": [],
                        "spheres": spheres,
                        "lines": [],
                    }
                ],
            },
        )
    ch.write(
        "/measurement",
        "vertip.Measurement",
        t,
        {
            "timestamp": ts,
            "tip_mm": tip,
            "seg_tips_mm": segs,
            "theta_deg": tick.get("theta_deg"),
            "error_mm": tick.get("error_mm"),
            "degraded": tick.get("degraded"),
        },
    )
    if have_psi or any(v is not None for v in q):
        ch.write(
            "/cables",
            "vertip.Cables",
            t,
            {"timestamp": ts, "q_mm": q, "psi_rad": psi, "clamped": tick.get("clamped") or ""},
        )
    if tick.get("h_mm") is not None or tick.get("h_meas_mm") is not None:
        ch.write(
            "/slide", "vertip.Slide", t, {"timestamp": ts, "h_mm": tick.get("h_mm"), "h_meas_mm": tick.get("h_meas_mm")}
        )
    ch.write("/pump", "vertip.Pump", t, {"timestamp": ts, "on": tick.get("pump_on")})
    ch.write(
        "/loop",
        "vertip.Loop",
        t,
        {
            "timestamp": ts,
            **{
                k: tick.get(k)
                for k in ("tick", "state", "run_id", "trial", "phase", "period_ms", "compute_ms", "overrun")
            },
        },
    )
    if any(k.startswith("suction_") for k in tick):
        ch.write(
            "/suction",
            "vertip.Suction",
            t,
            {
                "timestamp": ts,
                **{
                    k: tick.get(f"suction_{k}")
                    for k in ("fraction_removed", "fraction_in_band", "immersion_mm", "volume_mm3")
                },
            },
        )
    ch.write("/vertip/tick", "vertip.TickRecord", t, dumps(tick))


def export_mcap(
    rec: Recording,
    out: Path,
    geometry: RobotGeometry,
    *,
    camera_hz: float = 0.0,
    render: Callable[[dict[str, Any]], bytes | None] | None = None,
) -> dict[str, int]:
    """Write ``rec`` to ``out``; returns the message count per topic. ``render(tick) -> JPEG``
    supplies camera frames at ``camera_hz`` (None: no camera channel; a tick it returns None
    for gets no frame)."""
    from mcap.writer import CompressionType, Writer

    ticks = rec.ticks
    base = float(ticks[0].get("wall_s") or 0.0) if ticks else 0.0
    t0 = base + (float(ticks[0]["t_s"]) if ticks else 0.0)
    run = rec.header.get("run") or {}
    ref = np.asarray(run["points_mm"], float) if run.get("points_mm") else None
    with open(out, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="vertip")
        w.add_metadata("vertip.header", {k: json.dumps(v, default=str) for k, v in rec.header.items()})
        w.add_metadata(
            "vertip.end", {"end": json.dumps(rec.end), "truncated": str(rec.truncated), "complete": str(rec.complete)}
        )
        ch = Channels(w)
        if render is not None:
            ch.metadata["/camera/color"] = {
                "source": "re-rendered by the simulator's camera model from the recorded "
                "commanded configuration; the recording stores no images",
                "rate_hz": f"{camera_hz:g}",
            }
        if rec.endoscope:
            ch.metadata["/endoscope/image"] = {
                "source": "the endoscope frames the console recorded during the run (reduced rate, halved size)"
            }
        _static(ch, t0, ref)
        _log_events(ch, rec, base, ticks)
        for row in rec.endoscope:  # already JPEG + base64 in the recording: passed through as recorded
            t = base + float(row["t_s"])
            ch.write(
                "/endoscope/image",
                "foxglove.CompressedImage",
                t,
                {"timestamp": _time(t), "frame_id": "endoscope", "format": "jpeg", "data": row["jpeg_b64"]},
            )
        next_frame = -np.inf
        for tick in ticks:
            t = base + float(tick["t_s"])
            _tick(ch, geometry, tick, t)
            if render is not None and camera_hz > 0 and t >= next_frame:
                jpeg = render(tick)
                if jpeg is not None:
                    ch.write(
                        "/camera/color",
                        "foxglove.CompressedImage",
                        t,
                        {
                            "timestamp": _time(t),
                            "frame_id": "camera",
                            "format": "jpeg",
                            "data": base64.b64encode(jpeg).decode(),
                        },
                    )
                    next_frame = t + 1.0 / camera_hz
        w.finish()
    return dict(ch.counts)


def _log_events(ch: Channels, rec: Recording, base: float, ticks: Iterable[dict[str, Any]]) -> None:
    """Events and every state change, as foxglove.Log on /log (time order is not required by MCAP)."""
    for e in rec.events:
        t = base + float(e.get("t_s") or 0.0)
        ch.write(
            "/log",
            "foxglove.Log",
            t,
            {
                "timestamp": _time(t),
                "level": LOG_LEVEL.get(str(e.get("level")), 0),
                "message": str(e.get("message", "")),
                "name": str(e.get("kind", "event")),
                "file": "",
                "line": 0,
            },
        )
    last = None
    for tick in ticks:
        s = tick.get("state")
        if s != last:
            t = base + float(tick["t_s"])
            ch.write(
                "/log",
                "foxglove.Log",
                t,
                {
                    "timestamp": _time(t),
                    "level": 2,
                    "message": f"state {last} -> {s}",
                    "name": "state",
                    "file": "",
                    "line": 0,
                },
            )
            last = s
