"""Recorder/reader: crash safety, torn lines, ids that cannot escape, report and replay."""

import asyncio
import json

import pandas as pd
import pytest
from fakes import ready, running_app, wait_run

from vertip.core.errors import InvalidInputError
from vertip.server.recording import Recorder, read_recording, recording_path, report
from vertip.server.replay import Replayer


def _ticks(n):
    return [
        {
            "type": "tick",
            "tick": i,
            "t_s": i * 0.05,
            "wall_s": 0.0,
            "state": "RUNNING",
            "phase": "track",
            "trial": 1,
            "des_x_mm": float(i),
            "des_y_mm": 0.0,
            "des_z_mm": 170.0,
            "tip_x_mm": float(i) + 1.0,
            "tip_y_mm": 0.0,
            "tip_z_mm": 170.0,
            "theta_deg": 2.0,
            "psi0_rad": 0.0,
            "psi1_rad": 0.0,
            "psi2_rad": 0.0,
            "psi3_rad": 0.0,
            "h_mm": 10.0,
        }
        for i in range(n)
    ]


def test_recorder_lines_report_and_pandas(tmp_path):
    rec = Recorder(tmp_path, "my run/../x", {"run": {"name": "oval", "trials": 1}})
    assert "/" not in rec.id and rec.path.parent == tmp_path
    for t in _ticks(20):
        rec.append([t, {"type": "event", "t_s": t["t_s"], "level": "info", "kind": "k", "message": "m"}])
    rec.close({"status": "done"})
    r = read_recording(rec.path)
    assert len(r.ticks) == 20 and len(r.events) == 20 and r.complete and not r.truncated
    rep = report(rec.path)
    assert rep["result"]["table"]["x_mm"] == pytest.approx(1.0)
    assert rep["result"]["table"]["theta_deg"] == pytest.approx(2.0)
    df = pd.read_json(rec.path, lines=True)
    assert len(df) == 1 + 40 + 1 and "tip_x_mm" in df.columns


def test_torn_last_line_is_reported_as_truncated(tmp_path):
    rec = Recorder(tmp_path, "torn", {"run": {"name": "x"}})
    rec.append(_ticks(5))
    rec.close()
    data = rec.path.read_bytes()
    end = data.rstrip(b"\n").rfind(b"\n")
    rec.path.write_bytes(data[: end + 1] + b'{"type":"tick","tick":99,"t_')  # crash mid-line
    r = read_recording(rec.path)
    assert r.truncated and len(r.ticks) == 5 and not r.complete


def test_ids_cannot_escape(tmp_path):
    for bad in ("../x.jsonl", "/etc/passwd", "..", "a/b.jsonl", "x.txt", "", ".hidden.jsonl"):
        with pytest.raises(InvalidInputError):
            recording_path(tmp_path, bad)
    assert recording_path(tmp_path, "20260101T000000Z-oval.jsonl").parent == tmp_path.resolve()
    (tmp_path / "junk.jsonl").write_text("hello\n")
    with pytest.raises(InvalidInputError):
        read_recording(tmp_path / "junk.jsonl")


def test_replayer_steps_seeks_and_marks_replay(tmp_path):
    rec = Recorder(tmp_path, "r", {"run": {"name": "x"}})
    rec.append(_ticks(21))
    rec.close()
    out = []
    rp = Replayer(read_recording(rec.path), rec.id, publish=out.append)
    assert rp.duration_s == pytest.approx(1.0)
    assert rp.step_to(0.5) == 11
    msgs = [json.loads(m) for m in out]
    assert all(m["replay"] for m in msgs) and msgs[-1]["tip_mm"] == [11.0, 0.0, 170.0]
    rp.seek(0.9)
    out.clear()
    rp.step_to(1.0)
    assert [json.loads(m)["tick"] for m in out] == [18, 19, 20] and rp.done


def test_replay_and_report_endpoints(tmp_path):
    async def main():
        async with running_app(tmp_path) as c:
            await ready(c)
            rid = (await c.post("/api/runs", json={"name": "oval", "duration_s": 0.5})).json()["run_id"]
            info = await wait_run(c, rid)
            recs = (await c.get("/api/recordings")).json()["recordings"]
            assert recs[0]["id"] == info["recording_id"]
            r = await c.get(f"/api/recordings/{info['recording_id']}")
            assert r.status_code == 200 and r.text.startswith('{"type":"header"')
            rep = (await c.get(f"/api/recordings/{info['recording_id']}/report")).json()
            assert rep["result"]["table"]["norm_mm"] == pytest.approx(info["result"]["table"]["norm_mm"], rel=1e-6)
            r = await c.post("/api/replays", json={"recording_id": info["recording_id"], "speed": 4})
            assert r.status_code == 201
            pid = r.json()["replay_id"]
            await asyncio.sleep(0.2)
            r = await c.post(f"/api/replays/{pid}/control", json={"action": "pause"})
            assert r.json()["paused"]
            r = await c.post(f"/api/replays/{pid}/control", json={"action": "seek", "t_s": 0.1})
            assert r.json()["t_s"] == pytest.approx(0.1)
            assert (await c.post(f"/api/replays/{pid}/control", json={"action": "jump"})).status_code == 422
            assert (await c.post("/api/replays", json={"recording_id": "nope.jsonl"})).status_code == 404

    asyncio.run(main())


def test_shipped_demo_recording_reports_and_loads(capsys):
    from pathlib import Path

    from vertip.server.cli import main

    demo = sorted((Path(__file__).resolve().parent.parent / "recordings").glob("demo-*.jsonl"))
    assert demo, "a demo recording must ship in recordings/"
    rec = read_recording(demo[0])
    assert rec.complete and not rec.truncated and len(rec.ticks) > 100
    assert main(["report", str(demo[0]), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["result"]["table"]["norm_mm"] < 10.0
    assert main(["replay", str(demo[0]), "--speed", "100", "--no-viser"]) == 0
    assert "played" in capsys.readouterr().out


def test_one_writer_thread_serves_many_recordings_and_reports_disk_errors(tmp_path):
    from vertip.server.recording import RecordingWriter

    w = RecordingWriter()
    a = Recorder(tmp_path, "a", {"run": {"name": "a"}}, writer=w)
    b = Recorder(tmp_path, "b", {"run": {"name": "b"}}, writer=w)
    for t in _ticks(30):
        a.append([t])
        b.append([t, t])
    a.close_soon({"status": "done"})  # returns at once; the writer syncs and closes
    b.close({"status": "aborted"})  # waits: everything queued before it is on disk
    a.close()
    ra, rb = read_recording(a.path), read_recording(b.path)
    assert ra.complete and rb.complete and len(ra.ticks) == 30 and len(rb.ticks) == 60
    assert ra.end["status"] == "done" and rb.end["status"] == "aborted"
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("x")
    bad = Recorder(blocker, "c", {"run": {"name": "c"}}, writer=w)  # the folder cannot be made
    bad.append(_ticks(2))
    bad.close()  # no exception on the caller's (control) thread: the errors are reported
    assert bad.errors and any("open" in e for e in bad.errors)
    w.stop()


def test_a_recording_that_cannot_be_written_is_shown_and_the_run_goes_on(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("x")

    async def main():
        async with running_app(tmp_path, recordings_dir=blocker) as c:
            await ready(c)
            r = await c.post("/api/runs", json={"name": "oval", "duration_s": 5.0})
            assert r.status_code == 201
            for _ in range(100):
                st = (await c.get("/api/status")).json()
                if st["recording_errors"]:
                    break
                await asyncio.sleep(0.02)
            assert st["recording_errors"] and st["state"] == "RUNNING"

    asyncio.run(main())
