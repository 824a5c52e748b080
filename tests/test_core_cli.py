"""The `vertip` console script and the single import namespace."""

import json
import subprocess
import sys

import numpy as np
import pytest

from vertip.core.config import RobotGeometry
from vertip.core.kinematics import forward


def _vertip(*args, cwd="/"):
    return subprocess.run(
        [sys.executable, "-m", "vertip.server.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def test_no_bare_packages_installed():
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import importlib.util as u; print([m for m in ('core','server','drivers','web') if u.find_spec(m)])",
        ],
        capture_output=True,
        text=True,
        cwd="/",
        timeout=60,
    )
    assert out.stdout.strip() == "[]"


def test_kin_fk_json_matches_library():
    r = _vertip(
        "kin",
        "fk",
        "--theta1",
        "0.5",
        "--phi1",
        "0.3",
        "--theta2",
        "0.5",
        "--phi2",
        "-2.8415926535897931",
        "--h",
        "10",
        "--json",
    )
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    pose = forward(RobotGeometry(), [0.5, 0.3, 0.5, 0.3 - np.pi], 10.0)
    assert np.allclose(data["tip_mm"], pose.tip_mm, atol=1e-8)
    assert data["tip_angle_deg"] == pytest.approx(0.0, abs=1e-6)
    assert len(data["cables_mm"]) == 6


def test_kin_ik_json_round_trip_and_unreachable():
    r = _vertip("kin", "ik", "--x", "10", "--y", "20", "--z", "170", "--json")
    data = json.loads(r.stdout)
    assert data["reachable"] is True and data["error_mm"] < 1e-9
    assert data["theta1"] == pytest.approx(data["theta2"])
    r = _vertip("kin", "ik", "--x", "90", "--y", "0", "--z", "170", "--json")
    data = json.loads(r.stdout)
    assert data["reachable"] is False and data["projected_tip_mm"][0] == pytest.approx(63.662, abs=1e-3)


def test_kin_bad_model_is_a_usage_error():
    r = _vertip("kin", "fk", "--theta1", "0", "--phi1", "0", "--theta2", "0", "--phi2", "0", "--model", "nope")
    assert r.returncode == 2 and "invalid choice" in r.stderr
