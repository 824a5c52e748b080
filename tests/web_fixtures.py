"""Fixtures for the browser tests: a real `vertip serve` subprocess and Debian's chromium.

The server runs on a free port with a fixed token and a temporary recordings folder; its
printed URL is read from stdout. Screenshots go to test-artifacts/ (gitignored).
"""

from __future__ import annotations

import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pytest

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts" / "web"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
TOKEN = "web-test-token-0123456789"
VIEWPORT = {"width": 1600, "height": 1000}


@dataclass
class Console:
    url: str  # page URL with ?token=
    base: str  # http://127.0.0.1:port
    token: str
    viser_url: str | None
    recordings: Path
    proc: subprocess.Popen
    output: list[str] = field(default_factory=list)

    def api(self, method: str, path: str, **kw) -> httpx.Response:
        headers = {"Authorization": f"Bearer {self.token}", **kw.pop("headers", {})}
        return httpx.request(method, self.base + path, headers=headers, timeout=10.0, **kw)


def _reader(stream, q: queue.Queue[str], sink: list[str]) -> None:
    for line in iter(stream.readline, ""):
        sink.append(line)
        q.put(line)
    q.put("")


def start_console(tmp: Path, *extra: str, timeout_s: float = 60.0) -> Console:
    rec = tmp / "recordings"
    rec.mkdir(parents=True, exist_ok=True)
    for demo in sorted((ROOT / "recordings").glob("*.jsonl")):  # the shipped demo recording(s)
        shutil.copy(demo, rec / demo.name)
    cmd = [
        sys.executable,
        "-u",
        "-m",
        "vertip.server.cli",
        "serve",
        "--port",
        "0",
        "--token",
        TOKEN,
        "--recordings",
        str(rec),
        *extra,
    ]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=str(tmp), env=env)
    q: queue.Queue[str] = queue.Queue()
    out: list[str] = []
    threading.Thread(target=_reader, args=(proc.stdout, q, out), daemon=True).start()
    url = viser = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and (url is None or viser is None):
        try:
            line = q.get(timeout=0.5)
        except queue.Empty:
            continue
        if line == "":
            break
        if "open: " in line:
            url = line.split("open: ", 1)[1].strip()
        if "3-D scene (viser): " in line:
            v = line.split("3-D scene (viser): ", 1)[1].split()[0]
            viser = None if v == "off" else v
            if url is not None:
                break
    if url is None:
        stop_console(proc)
        raise RuntimeError("vertip serve did not print its URL:\n" + "".join(out))
    base = url.split("/?", 1)[0]
    return Console(url=url, base=base, token=TOKEN, viser_url=viser, recordings=rec, proc=proc, output=out)


def stop_console(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)


@pytest.fixture(scope="module")
def console(tmp_path_factory) -> Console:
    c = start_console(tmp_path_factory.mktemp("web-console"))
    yield c
    stop_console(c.proc)


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    shutil.rmtree(ARTIFACTS, ignore_errors=True)  # only this run's screenshots

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


class Shots:
    """Numbered screenshots of each step, named after the test."""

    def __init__(self, name: str):
        self.dir = ARTIFACTS
        self.dir.mkdir(parents=True, exist_ok=True)
        self.name = name
        self.n = 0

    def __call__(self, page, step: str) -> Path:
        self.n += 1
        path = self.dir / f"{self.name}-{self.n:02d}-{step}.png"
        page.screenshot(path=str(path))
        return path


@pytest.fixture
def shots(request) -> Shots:
    return Shots(request.node.name.replace("test_", ""))
