"""`vertip export`: MCAP round trip (every channel and message count matches the recording) and Parquet."""

from __future__ import annotations

import base64
import json
from collections import Counter
from pathlib import Path

import cv2
import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader

from vertip.server.cli import main
from vertip.server.recording import Recorder, read_recording

ROOT = Path(__file__).resolve().parent.parent
DEMO = sorted((ROOT / "recordings").glob("demo-*.jsonl"))[0]


def _expected_counts(path: Path, camera: int | None) -> dict[str, int]:
    """Per channel, what the recording holds (written from the spec, not from the exporter)."""
    rec = read_recording(path)
    ticks = rec.ticks

    def has(*keys):
        return sum(all(t.get(k) is not None for k in keys) for t in ticks)

    states = [t["state"] for t in ticks]
    changes = sum(1 for i, s in enumerate(states) if i == 0 or s != states[i - 1])
    out = {
        "/tf_static": 1,
        "/reference_path": 1 if (rec.header.get("run") or {}).get("points_mm") else 0,
        "/log": len(rec.events) + changes,
        "/tf": has("tip_x_mm"),
        "/tip/pose": has("tip_x_mm"),
        "/tip/reference": has("des_x_mm"),
        "/markers": has("seg1_x_mm"),
        "/measurement": len(ticks),
        "/cables": has("psi0_rad"),
        "/slide": has("h_mm"),
        "/pump": len(ticks),
        "/loop": len(ticks),
        "/vertip/tick": len(ticks),
        "/suction": sum(any(k.startswith("suction_") for k in t) for t in ticks),
        "/endoscope/image": len(rec.endoscope),
    }
    if camera is not None:
        out["/camera/color"] = camera
    return {k: v for k, v in out.items() if v}


def _read(path: Path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        counts = {summary.channels[cid].topic: n for cid, n in summary.statistics.channel_message_counts.items()}
        msgs = [
            (s.name, json.loads(s.data), c.topic, c.metadata, m.log_time, json.loads(m.data))
            for s, c, m in reader.iter_messages(log_time_order=False)
        ]
        meta = {r.name: r.metadata for r in reader.iter_metadata()}
    return counts, msgs, meta


def test_mcap_round_trip_of_the_demo_matches_every_channel_and_count(tmp_path, capsys):
    out = tmp_path / "demo.mcap"
    assert main(["export", str(DEMO), "--mcap", str(out), "--camera-hz", "2", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    counts, msgs, meta = _read(out)
    rec = read_recording(DEMO)
    duration = rec.ticks[-1]["t_s"] - rec.ticks[0]["t_s"]
    n_cam = counts.get("/camera/color", 0)
    assert 0.8 * 2 * duration <= n_cam <= 2 * duration + 1  # a reduced rate: 2 Hz, not the 20 Hz ticks
    assert counts == _expected_counts(DEMO, n_cam)
    assert printed["mcap"]["messages"] == counts
    # every message reads back, matches its (well-known) schema, and the lossless tick channel is the recording
    seen = Counter(t for _, _, t, _, _, _ in msgs)
    assert dict(seen) == counts
    validators = {}
    for name, schema, _topic, _, _, data in msgs:
        validators.setdefault(name, jsonschema.Draft202012Validator(schema)).validate(data)
    by_topic: dict[str, list] = {}
    for name, _, topic, md, log_ns, data in msgs:
        by_topic.setdefault(topic, []).append((name, md, log_ns, data))
    assert {n for n, *_ in by_topic["/tip/pose"]} == {"foxglove.PoseInFrame"}
    assert {n for n, *_ in by_topic["/log"]} == {"foxglove.Log"}
    assert {n for n, *_ in by_topic["/camera/color"]} == {"foxglove.CompressedImage"}
    assert {n for n, *_ in by_topic["/tf"]} == {"foxglove.FrameTransform"}
    assert [d for *_, d in by_topic["/vertip/tick"]] == [json.loads(json.dumps(t)) for t in rec.ticks]
    base = rec.ticks[0]["wall_s"]
    for (_, _, log_ns, pose), tick in zip(by_topic["/tip/pose"], rec.ticks, strict=False):
        assert log_ns == int(round((base + tick["t_s"]) * 1e9))
        assert pose["frame_id"] == "rcm"
        assert [pose["pose"]["position"][a] for a in "xyz"] == pytest.approx(
            [tick[f"tip_{a}_mm"] * 1e-3 for a in "xyz"]
        )
        q = pose["pose"]["orientation"]
        assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)
    msgs_log = [d["message"] for *_, d in by_topic["/log"]]
    for e in rec.events:
        assert e["message"] in msgs_log
    warn = [d for *_, d in by_topic["/log"] if d["name"] == "overrun"]
    assert warn and all(d["level"] == 3 for d in warn)
    name, md, _, img = by_topic["/camera/color"][len(by_topic["/camera/color"]) // 2]
    assert "re-rendered" in md["source"] and img["format"] == "jpeg"
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(img["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert frame.shape == (480, 640, 3) and frame.std() > 5
    assert json.loads(meta["vertip.header"]["run"])["name"] == "oval"


def test_a_suction_recording_gets_its_suction_channel_and_no_camera_when_asked(tmp_path):
    ticks = []
    for i in range(40):
        ticks.append(
            {
                "type": "tick",
                "tick": i,
                "t_s": 0.05 * i,
                "wall_s": 1000.0,
                "state": "RUNNING" if i else "READY",
                "run_id": "r1",
                "trial": 1,
                "phase": "track",
                "pump_on": True,
                "tip_x_mm": 1.0,
                "tip_y_mm": 2.0,
                "tip_z_mm": 170.0,
                "des_x_mm": 1.0,
                "des_y_mm": 2.0,
                "des_z_mm": 170.0,
                "h_mm": None,
                "suction_fraction_removed": i / 40,
                "suction_immersion_mm": 1.0,
            }
        )
    rec = Recorder(tmp_path, "suction", {"run": {"kind": "suction", "name": "suction"}})
    rec.append(ticks)
    rec.append([{"type": "event", "t_s": 1.0, "level": "error", "kind": "fault", "message": "pump stalled"}])
    # the endoscope rows the console records during a suction run (server/endoscope_record.py), 2 Hz
    shades = (40, 120, 200, 250)
    jpegs = [cv2.imencode(".jpg", np.full((240, 320, 3), v, np.uint8))[1].tobytes() for v in shades]
    rec.append(
        [
            {
                "type": "endoscope",
                "t_s": 0.5 * k,
                "run_id": "r1",
                "width": 320,
                "height": 240,
                "jpeg_b64": base64.b64encode(j).decode(),
            }
            for k, j in enumerate(jpegs)
        ]
    )
    rec.close({"status": "fault"})
    out = tmp_path / "s.mcap"
    assert main(["export", str(rec.path), "--mcap", str(out), "--camera-hz", "0"]) == 0
    counts, msgs, _ = _read(out)
    assert counts == _expected_counts(rec.path, None)
    assert counts["/suction"] == 40 and "/cables" not in counts and "/camera/color" not in counts
    endo = [(md, ns, d) for _, _, t, md, ns, d in msgs if t == "/endoscope/image"]
    assert [ns for _, ns, _ in endo] == [int(round((1000.0 + 0.5 * k) * 1e9)) for k in range(4)]
    for (md, _, d), v in zip(endo, shades, strict=True):  # the recorded pictures, in order
        assert d["format"] == "jpeg" and d["frame_id"] == "endoscope" and "recorded" in md["source"]
        img = cv2.imdecode(np.frombuffer(base64.b64decode(d["data"]), np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (240, 320, 3) and abs(float(img.mean()) - v) < 3
    fault = [d for _, _, t, _, _, d in msgs if t == "/log" and d["name"] == "fault"]
    assert fault == [
        {
            "timestamp": {"sec": 1001, "nsec": 0},
            "level": 4,
            "message": "pump stalled",
            "name": "fault",
            "file": "",
            "line": 0,
        }
    ]


def test_parquet_export_holds_every_tick_column_and_the_events(tmp_path):
    import pandas as pd
    import pyarrow.parquet as pq

    out = tmp_path / "demo.parquet"
    assert main(["export", str(DEMO), "--parquet", str(out)]) == 0
    rec = read_recording(DEMO)
    df = pd.read_parquet(out)
    assert len(df) == len(rec.ticks)
    assert set(df.columns) == {k for t in rec.ticks for k in t} - {"type"}
    assert df["tip_x_mm"].to_numpy() == pytest.approx([t["tip_x_mm"] for t in rec.ticks])
    ev = pd.read_parquet(tmp_path / "demo.events.parquet")
    assert list(ev["message"]) == [e["message"] for e in rec.events]
    header = json.loads(pq.read_schema(out).metadata[b"vertip.header"])
    assert header["run"]["name"] == "oval"


def test_export_refuses_missing_input_and_an_empty_request(tmp_path, capsys):
    assert main(["export", str(tmp_path / "nope.jsonl"), "--mcap", str(tmp_path / "x.mcap")]) == 2
    assert main(["export", str(DEMO)]) == 2
    err = capsys.readouterr().err
    assert "does not exist" in err and "--mcap" in err
