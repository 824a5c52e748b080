"""Every numbered example in examples/ runs to the end (as a user would run it) and prints what it says.

Each runs in a fresh interpreter; the REST example gets a real `vertip serve` on a random
loopback port. A new example must be added here (the first test checks the list is complete).
"""

from __future__ import annotations

import os
import random
import re
import secrets
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
EXPECTED = {
    "01_kinematics_ik.py": [
        r"max \|FK\(IK\(p\)\) - p\| = \d\.\d\de-1\d mm",
        r"refused: 1 target\(s\) outside",
        r"projected instead: tip \[63\.66, 0\.0, 170\.0\] mm, 5\.00 mm from the target",
    ],
    "02_scripted_run_rest.py": [r"run \S+: done, recording \S+", r"RMSE x_mm \d+\.\d{3} .* theta_deg \d+\.\d{3}"],
    "03_replay_and_report.py": [
        r"demo-oval-sim\.jsonl: 434 ticks",
        r"replayed 434 ticks",
        r"RMSE x_mm 0\.464  y_mm 0\.575  z_mm 0\.350  norm_mm 0\.818  theta_deg 1\.519",
    ],
    "04_plan_suction_from_image.py": [r"reachable 100 %, covered (9[89]|100) %", r"sweep: \d+ points"],
    "05_emulated_rig.py": [r"slide at 23\.4\d mm \(target 23\.42 mm\)", r"cables read \[-1\.28\d, 1\.19\d, 0\.09\d"],
}


def _run(name: str, *args: str, timeout_s: float = 60.0) -> str:
    proc = subprocess.run(
        [sys.executable, str(EXAMPLES / name), *args],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=EXAMPLES.parent,
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout}\n{proc.stderr}"
    for pattern in EXPECTED[name]:
        assert re.search(pattern, proc.stdout), f"{name}: no line matches {pattern!r} in:\n{proc.stdout}"
    return proc.stdout


def test_every_numbered_example_is_tested():
    assert sorted(p.name for p in EXAMPLES.glob("[0-9][0-9]_*.py")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", [n for n in EXPECTED if n != "02_scripted_run_rest.py"])
def test_example_runs(name):
    _run(name)


@pytest.fixture
def served(tmp_path):
    """`vertip serve` (simulated robot, no 3-D scene) on a random loopback port; yields (url, token)."""
    token = secrets.token_urlsafe(16)
    port = 18000 + random.randrange(20000)
    cmd = [
        sys.executable,
        "-m",
        "vertip.server.cli",
        "serve",
        "--port",
        str(port),
        "--token",
        token,
        "--no-viser",
        "--recordings",
        str(tmp_path),
    ]
    log = (tmp_path / "serve.log").open("w")  # a file, not a pipe nobody drains (a full pipe blocks the server)
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 120  # a loaded 2-core CI machine
        while True:
            assert proc.poll() is None, (tmp_path / "serve.log").read_text()
            try:
                if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            assert time.monotonic() < deadline, (
                "vertip serve did not come up in 120 s:\n" + (tmp_path / "serve.log").read_text()
            )
            time.sleep(0.2)
        yield url, token
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def test_scripted_run_example_over_rest(served):
    url, token = served
    _run("02_scripted_run_rest.py", "--url", url, "--token", token, "--duration", "2", timeout_s=120)


def test_scripted_run_example_says_who_holds_control(served):
    """A browser holding the lease: the example exits 4 naming it instead of taking over."""
    from vertip.server.client import Heartbeat, acquire

    url, token = served
    hdr = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=hdr, timeout=30) as http:
        got = acquire(http, "browser-tab", "browser Firefox")
        with Heartbeat(lambda: httpx.Client(base_url=url, headers=hdr, timeout=30), got["lease"]):
            proc = subprocess.run(
                [sys.executable, str(EXAMPLES / "02_scripted_run_rest.py"), "--url", url, "--token", token],
                capture_output=True,
                text=True,
                timeout=60,
                cwd=EXAMPLES.parent,
            )
        http.post("/api/control/release", headers={"X-Lease": got["lease"]})
    assert proc.returncode == 4, proc.stdout + proc.stderr
    assert "Firefox" in proc.stderr and "--take-control" in proc.stderr, proc.stderr
