"""JSON Schemas for the MCAP export: Foxglove's well-known message types (written from their
documented field layout, JSON encoding: ``bytes`` fields are base64 strings, times are
{sec, nsec}) and a few Vertip ones for the plain signals Foxglove plots as they are.

A schema named ``foxglove.X`` with ``jsonschema`` encoding is what Foxglove's 3-D, Image and
Log panels recognise."""

from __future__ import annotations

import json
from typing import Any

_NUM = {"type": "number"}
_STR = {"type": "string"}
_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_VEC3 = {"type": "object", "title": "foxglove.Vector3", "properties": {"x": _NUM, "y": _NUM, "z": _NUM}}
_QUAT = {"type": "object", "title": "foxglove.Quaternion", "properties": {"x": _NUM, "y": _NUM, "z": _NUM, "w": _NUM}}
_POSE = {"type": "object", "title": "foxglove.Pose", "properties": {"position": _VEC3, "orientation": _QUAT}}
_COLOR = {"type": "object", "title": "foxglove.Color", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM}}


def _obj(title: str, description: str, **props: Any) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "description": description,
        "type": "object",
        "properties": props,
    }


FOXGLOVE: dict[str, dict[str, Any]] = {
    "foxglove.FrameTransform": _obj(
        "foxglove.FrameTransform",
        "A transform between two reference frames in 3D space",
        timestamp=_TIME,
        parent_frame_id=_STR,
        child_frame_id=_STR,
        translation=_VEC3,
        rotation=_QUAT,
    ),
    "foxglove.PoseInFrame": _obj(
        "foxglove.PoseInFrame",
        "A timestamped pose for an object or reference frame in 3D space",
        timestamp=_TIME,
        frame_id=_STR,
        pose=_POSE,
    ),
    "foxglove.Log": _obj(
        "foxglove.Log",
        "A log message",
        timestamp=_TIME,
        level={
            "type": "integer",
            "description": "0 UNKNOWN, 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL",
            "oneOf": [{"const": i} for i in range(6)],
        },
        message=_STR,
        name=_STR,
        file=_STR,
        line={"type": "integer", "minimum": 0},
    ),
    "foxglove.CompressedImage": _obj(
        "foxglove.CompressedImage",
        "A compressed image",
        timestamp=_TIME,
        frame_id=_STR,
        data={"type": "string", "contentEncoding": "base64"},
        format=_STR,
    ),
    "foxglove.SceneUpdate": _obj(
        "foxglove.SceneUpdate",
        "An update to the entities displayed in a 3D scene",
        deletions={
            "type": "array",
            "items": {"type": "object", "properties": {"timestamp": _TIME, "type": {"type": "integer"}, "id": _STR}},
        },
        entities={
            "type": "array",
            "items": {
                "type": "object",
                "title": "foxglove.SceneEntity",
                "properties": {
                    "timestamp": _TIME,
                    "frame_id": _STR,
                    "id": _STR,
                    "lifetime": {
                        "type": "object",
                        "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
                    },
                    "frame_locked": {"type": "boolean"},
                    "metadata": {
                        "type": "array",
                        "items": {"type": "object", "properties": {"key": _STR, "value": _STR}},
                    },
                    "spheres": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "title": "foxglove.SpherePrimitive",
                            "properties": {"pose": _POSE, "size": _VEC3, "color": _COLOR},
                        },
                    },
                    "lines": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "title": "foxglove.LinePrimitive",
                            "properties": {
                                "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
                                "pose": _POSE,
                                "thickness": _NUM,
                                "scale_invariant": {"type": "boolean"},
                                "points": {"type": "array", "items": _VEC3},
                                "color": _COLOR,
                                "colors": {"type": "array", "items": _COLOR},
                                "indices": {"type": "array", "items": {"type": "integer"}},
                            },
                        },
                    },
                },
            },
        },
    ),
}

_VEC = {"type": "array", "items": {"type": ["number", "null"]}}

VERTIP: dict[str, dict[str, Any]] = {
    "vertip.Cables": _obj(
        "vertip.Cables",
        "Commanded cable displacements (mm) and configuration psi (rad), after clamping",
        timestamp=_TIME,
        q_mm=_VEC,
        psi_rad=_VEC,
        clamped=_STR,
    ),
    "vertip.Measurement": _obj(
        "vertip.Measurement",
        "What the tracker and estimator saw (RCM frame, mm)",
        timestamp=_TIME,
        tip_mm=_VEC,
        seg_tips_mm={"type": "array", "items": _VEC},
        theta_deg={"type": ["number", "null"]},
        error_mm={"type": ["number", "null"]},
        degraded={"type": ["string", "null"]},
    ),
    "vertip.Slide": _obj(
        "vertip.Slide",
        "Insertion slide: commanded and measured position (mm)",
        timestamp=_TIME,
        h_mm={"type": ["number", "null"]},
        h_meas_mm={"type": ["number", "null"]},
    ),
    "vertip.Pump": _obj("vertip.Pump", "Suction pump", timestamp=_TIME, on={"type": ["boolean", "null"]}),
    "vertip.Loop": _obj(
        "vertip.Loop",
        "Control tick timing and state",
        timestamp=_TIME,
        tick={"type": "integer"},
        state=_STR,
        run_id={"type": ["string", "null"]},
        trial={"type": ["integer", "null"]},
        phase={"type": ["string", "null"]},
        period_ms={"type": ["number", "null"]},
        compute_ms={"type": ["number", "null"]},
        overrun={"type": ["boolean", "null"]},
    ),
    "vertip.Suction": _obj(
        "vertip.Suction",
        "Suction progress (fractions 0..1, immersion mm, volume mm^3)",
        timestamp=_TIME,
        fraction_removed={"type": ["number", "null"]},
        fraction_in_band={"type": ["number", "null"]},
        immersion_mm={"type": ["number", "null"]},
        volume_mm3={"type": ["number", "null"]},
    ),
    "vertip.TickRecord": _obj("vertip.TickRecord", "The recording's flat tick row, unchanged (lossless)"),
}


def schema_bytes(name: str) -> bytes:
    """The JSON Schema named ``name`` (Foxglove or Vertip), compact bytes. Raises KeyError for an unknown name."""
    s = FOXGLOVE.get(name) or VERTIP.get(name)
    if s is None:
        raise KeyError(name)
    return json.dumps(s, separators=(",", ":")).encode()
