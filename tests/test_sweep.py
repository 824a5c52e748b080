"""`vertip sweep`: spec parsing, and the same small sweep serially, on a local pool and on local Ray."""

from __future__ import annotations

import json
import textwrap

import pytest

from vertip.core.errors import ConfigError
from vertip.server.cli import main
from vertip.server.commands.sweep import compare_rows
from vertip.server.sweep import TIMING_COLUMNS, parse_spec, run_local, run_ray

# two tiny trials: the square at 10x the paper's speed (1.6 s, 33 nodes), closed and open loop
TINY = {
    "sweep": {"name": "tiny", "preroll_s": 0.25},
    "axes": {"trajectory": ["square"], "speed": [10.0], "loop": ["closed", "open"], "seed": [3]},
}


def test_grid_is_the_full_product_and_random_is_a_reproducible_draw():
    spec = parse_spec(
        {
            "axes": {
                "trajectory": ["oval", "square", "star"],
                "law": ["improved", "paper"],
                "seed": [0, 1],
                "speed": [1.0, 1.5],
            },
            "gains": {"k_task": [0.3, 0.35]},
        }
    )
    tasks = spec.tasks()
    assert len(tasks) == 3 * 2 * 2 * 2 * 2
    assert len({(t.trajectory, t.law, t.seed, t.speed, t.gains) for t in tasks}) == len(tasks)
    assert [t.index for t in tasks] == list(range(len(tasks)))
    assert {t.scenario for t in tasks} == {"paper"} and {t.loop for t in tasks} == {"closed"}  # defaults
    rnd = {
        "sweep": {"mode": "random", "samples": 30, "seed": 7},
        "axes": {"trajectory": ["oval", "heart"], "seed": [0, 1, 2, 3]},
        "gains": {"k_task": {"min": 0.2, "max": 0.5}},
    }
    a, b = parse_spec(rnd).tasks(), parse_spec(rnd).tasks()
    assert a == b and len(a) == 30
    ks = [dict(t.gains)["k_task"] for t in a]
    assert all(0.2 <= k <= 0.5 for k in ks) and len(set(ks)) == 30
    rnd["sweep"]["seed"] = 8
    assert parse_spec(rnd).tasks() != a


@pytest.mark.parametrize(
    "data, needle",
    [
        ({"axes": {"trajectori": ["oval"]}}, "trajectori"),
        ({"sweep": {"mode": "latin"}}, "mode"),
        ({"axes": {"law": ["pid"]}}, "pid"),
        ({"axes": {"speed": [0.0]}}, "speed"),
        ({"gains": {"k_tsk": [0.3]}}, "k_tsk"),
        ({"gains": {"k_task": [1.5]}}, "k_task"),
        ({"gains": {"k_task": {"min": 0.2, "max": 0.4}}}, "random"),
        ({"sweep": {"mode": "random"}}, "samples"),
    ],
)
def test_bad_specs_are_rejected_with_the_key_named(data, needle):
    with pytest.raises(ConfigError) as exc:
        parse_spec(data)
    assert needle in str(exc.value)


def _strip(rows):
    return [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]


def test_a_small_sweep_gives_the_same_rows_on_a_local_pool_and_on_local_ray():
    import os

    tasks = parse_spec(TINY).tasks()
    local = run_local(tasks, 2)
    ray = run_ray(tasks, "local", num_cpus=2)
    assert compare_rows(local.rows, ray.rows) == []
    assert _strip(ray.rows) == _strip(local.rows)
    assert local.engine == "local:2" and ray.engine == "ray:local" and ray.workers == 2
    # the rows are the tasks, in order, with the simulated result of each
    assert [r["loop"] for r in local.rows] == ["closed", "open"]
    for r in local.rows:
        assert r["nodes"] == 33 and r["duration_s"] == pytest.approx(1.6)
        assert 0.0 < r["true_rmse_norm_mm"] < 50.0 and r["true_rmse_theta_deg"] >= 0.0
    # both engines really ran them in other processes
    assert os.getpid() not in {r["worker_pid"] for r in local.rows + ray.rows}
    # any difference in a result shows in the comparison (the check can fail); timing columns don't count
    changed = dict(local.rows[0], true_rmse_norm_mm=local.rows[0]["true_rmse_norm_mm"] + 1e-12)
    assert compare_rows(local.rows[:1], [changed]) and not compare_rows(
        local.rows[:1], [dict(local.rows[0], task_wall_s=-1)]
    )


def test_sweep_command_writes_the_results_table_and_a_report(tmp_path, capsys):
    spec = tmp_path / "tiny.toml"
    spec.write_text(
        textwrap.dedent("""
        [sweep]
        name = "tiny"
        preroll_s = 0.25
        [axes]
        trajectory = ["square"]
        speed = [10.0]
        loop = ["closed", "open"]
        seed = [3]
    """)
    )
    assert (
        main(["sweep", str(spec), "--out", str(tmp_path / "out"), "--workers", "2", "--serial-baseline", "--json"]) == 0
    )
    timing = json.loads(capsys.readouterr().out)
    assert timing["tasks"] == 2 and timing["engine"] == "local:2" and timing["results_agree_with_serial"] is True
    assert timing["speedup_over_serial"] > 0
    import pandas as pd

    df = pd.read_parquet(timing["outputs"]["parquet"])
    csv = pd.read_csv(timing["outputs"]["csv"])
    assert len(df) == len(csv) == 2 and list(df["loop"]) == ["closed", "open"]
    assert df["true_rmse_norm_mm"].to_numpy() == pytest.approx(csv["true_rmse_norm_mm"].to_numpy())
    page = (tmp_path / "out" / "tiny.html").read_text()
    assert 'data-figure="sweep"' in page and "true_rmse_norm_mm_mean" in page
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
