"""The measured blood enters the control step as a typed, timestamped input (server/control/inputs.py):
only the run it was measured for takes it, only from frames captured after that run started, and
"stop when cleared" ends the run on it. The product's step, the real simulator, a manual clock."""

import pytest
from control_harness import StepRig

from vertip.server.control.inputs import BloodInput
from vertip.server.states import Request as R


def _running_suction(tmp_path, cleared=0.9):
    s = StepRig(tmp_path)
    s.to_ready()
    s.request(R.RUN, s.run_spec(duration_s=6.0, meta={"stop_when_cleared": cleared})).result(0)
    s.until(lambda: s.loop.run is not None and s.loop.run.phase == "track")
    return s, s.loop.run.run_id, s.loop.run_started_s


def test_stop_when_cleared_takes_only_this_runs_fresh_measurement(tmp_path):
    s, rid, started = _running_suction(tmp_path)
    # captured before the run started (the previous run's clear field): ignored
    s.loop.submit_input(BloodInput(t_s=started - 0.01, run_id=rid, fraction_removed=1.0, area_mm2=0.0))
    s.tick(5)
    assert s.loop.run is not None and s.loop.run.run_id == rid
    # measured for another run: ignored
    s.loop.submit_input(BloodInput(t_s=s.clock.t, run_id="other", fraction_removed=1.0, area_mm2=0.0))
    s.tick(5)
    assert s.loop.run is not None
    assert "suction_fraction_removed" not in dict(s.records[-1].extra)
    # this run's, not yet clear: recorded with the tick, the run goes on
    s.loop.submit_input(BloodInput(t_s=s.clock.t, run_id=rid, fraction_removed=0.5, area_mm2=210.0))
    s.tick()
    extra = dict(s.records[-1].extra)
    assert extra["suction_fraction_removed"] == 0.5 and extra["suction_measured_area_mm2"] == 210.0
    assert s.loop.run is not None
    # this run's and clear: the run ends done at the next sampled tick
    s.loop.submit_input(BloodInput(t_s=s.clock.t, run_id=rid, fraction_removed=0.95, area_mm2=20.0))
    s.tick(2)
    assert s.loop.run is None and s.state == "READY"
    assert s.loop.run_infos[rid]["state"] == "done"
    assert any("region clear: 95.0 %" in e["message"] for e in s.loop.events)


def test_the_input_is_typed_and_checked():
    with pytest.raises(ValueError):
        BloodInput(t_s=1.0, run_id="r", fraction_removed=1.2, area_mm2=1.0)
    with pytest.raises(ValueError):
        BloodInput(t_s=float("nan"), run_id="r", fraction_removed=0.2, area_mm2=1.0)
    from vertip.server.control.step import ControlStep

    with pytest.raises(TypeError):
        ControlStep.submit_input(object.__new__(ControlStep), {"fraction_removed": 1.0})
