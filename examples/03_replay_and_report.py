"""Replay a recording tick by tick and print its report, no robot and no server.

The shipped demo recording (a simulated oval run) is the default input:

    python examples/03_replay_and_report.py [path/to/recording.jsonl]
"""

from __future__ import annotations

import sys
from pathlib import Path

import vertip.recordings
from vertip.server.recording import read_recording, report
from vertip.server.replay import Replayer

DEMO = next(Path(vertip.recordings.__path__[0]).glob("demo-*.jsonl"))


def main(argv: list[str]) -> None:
    path = Path(argv[0]) if argv else DEMO
    rec = read_recording(path)
    print(f"{path.name}: {len(rec.ticks)} ticks over {rec.duration_s:.1f} s")

    player = Replayer(rec, path.name, speed=1.0)  # no scene: just the ticks, as fast as we step
    while not player.done:
        player.step_to(player.t_s + 0.5)  # seconds of recording per step
    print(f"replayed {player.emitted} ticks")

    rep = report(path)  # the same numbers as `vertip report FILE`
    run = rep["run"] or {}
    print(f"run {run.get('name')!r} ({run.get('loop')} loop, {run.get('trials')} trial(s))")
    print(f"problems: {rep['problems']}")
    table = rep["result"]["table"]
    print("RMSE " + "  ".join(f"{k} {table[k]:.3f}" for k in ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg")))


if __name__ == "__main__":
    main(sys.argv[1:])
