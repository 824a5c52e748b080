"""Endoscope frames go into the run's recording at a reduced rate (server/endoscope_record.py),
JPEG-encoded on the recorder's thread; none outside a run."""

import base64
import json
import threading

import cv2
import numpy as np
from control_harness import StepRig

from vertip.drivers.sim import make_sim_rig
from vertip.server.config import ServerConfig
from vertip.server.endoscope_record import EndoscopeRecorder, LazyJpeg
from vertip.server.states import Request as R


def test_frames_are_recorded_only_during_a_run_and_decode(tmp_path):
    cfg = ServerConfig(viser=False, recordings_dir=tmp_path, token="test-token-123")
    box = {}  # the rig reads the harness's manual clock (made with the harness, after the rig)
    rig = make_sim_rig(
        cfg.geometry, scenario="ideal", seed=1, clock=lambda: box["clock"]() if box else 100.0, with_endoscope=True
    )
    s = StepRig(tmp_path, rig=rig)
    box["clock"] = s.clock
    s.to_ready()
    frames = EndoscopeRecorder(s.loop)
    assert frames.sample_once() is False  # no run: nothing recorded
    s.request(R.RUN, s.run_spec(duration_s=1.0)).result(0)
    for _ in range(3):
        s.tick(2)
        assert frames.sample_once() is True
    rec = s.loop.recorder
    s.request(R.ABORT).result(0)
    s.tick()
    rec.close()
    assert frames.sample_once() is False
    rows = [json.loads(ln) for ln in open(rec.path)]
    shots = [r for r in rows if r["type"] == "endoscope"]
    assert len(shots) == 3 and all(r["run_id"] == rows[0]["run"]["run_id"] for r in shots)
    img = cv2.imdecode(np.frombuffer(base64.b64decode(shots[-1]["jpeg_b64"]), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (shots[-1]["height"], shots[-1]["width"], 3) == (240, 320, 3)
    ticks = [r["t_s"] for r in rows if r["type"] == "tick"]
    assert ticks[0] <= shots[0]["t_s"] <= ticks[-1]  # on the ticks' time base


def test_the_jpeg_is_encoded_where_it_is_serialised_not_when_queued():
    seen = []

    class Spy(LazyJpeg):
        def __str__(self):
            seen.append(threading.current_thread().name)
            return super().__str__()

    j = Spy(np.zeros((480, 640, 3), np.uint8))
    assert seen == []
    t = threading.Thread(target=lambda: str(j), name="recording-writer")
    t.start(), t.join()
    assert seen == ["recording-writer"]
