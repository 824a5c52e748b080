"""The typed tick record: one conversion each to the recording row, telemetry and report input;
schema-1 recordings (the shipped demo) still read and replay."""

from pathlib import Path

import pandas as pd
from control_harness import StepRig

from vertip.server.control.records import (
    TICK_SCHEMA_VERSION,
    from_row,
    report_sample,
    telemetry_from_record,
    to_row,
    to_telemetry,
)
from vertip.server.recording import read_recording
from vertip.server.states import Request as R

DEMO = sorted((Path(__file__).parent.parent / "recordings").glob("*.jsonl"))


def test_a_run_recording_round_trips_through_the_typed_record_and_pandas_loads_it(tmp_path):
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    s.until(lambda: s.loop.run is None)
    s.tick(2)
    s.loop.shutdown()
    rec_id = next(iter(s.loop.run_infos.values()))["recording_id"]
    path = tmp_path / rec_id
    rec = read_recording(path)
    assert rec.complete and rec.header["tick_schema"] == TICK_SCHEMA_VERSION
    samples = 0
    for row in rec.ticks:
        t = from_row(row)
        assert to_row(t) == {k: v for k, v in row.items()}
        samples += report_sample(t) is not None
    assert samples == 21  # 1 s at 20 Hz, both ends
    live = [r for r in s.records if r.run is not None and r.run.sample]
    assert [to_telemetry(r)["tick"] for r in live] == [row["tick"] for row in rec.ticks if row["sample"]]
    df = pd.read_json(path, lines=True)
    ticks = df[df["type"] == "tick"]
    assert len(ticks) == len(rec.ticks) and {"tip_x_mm", "q5_mm", "schema"} <= set(ticks.columns)


def test_the_shipped_schema_1_demo_still_reads_and_replays():
    assert DEMO, "the demo recording ships in recordings/"
    rec = read_recording(DEMO[0])
    assert "tick_schema" not in rec.header
    msgs = [telemetry_from_record(row, 2, 6, replay=True) for row in rec.ticks]
    assert len(msgs) == len(rec.ticks) > 100
    assert all(m["replay"] and m["schema"] == 1 for m in msgs)
    with_tip = [m for m in msgs if m["tip_mm"] is not None]
    assert with_tip and all(len(m["tip_mm"]) == 3 and len(m["cables_mm"]) == 6 for m in with_tip)
