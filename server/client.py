"""A small synchronous client of the console's REST API (used by `vertip run` and examples)."""
from __future__ import annotations

import os
import time
from typing import Any, Callable

from vertip.core.errors import DeviceError, VertipError


class ConsoleError(VertipError):
    pass


def _check(r) -> dict[str, Any]:
    if r.status_code >= 400:
        try:
            body = r.json()
            detail = body.get("detail", r.text)
        except Exception:
            detail = r.text
        raise ConsoleError(f"{r.request.method} {r.request.url.path} -> {r.status_code}: {detail}")
    return r.json()


def scripted_run(http, name: str, *, duration_s: float | None, trials: int = 1, loop: str = "closed",
                 points_mm: list | None = None, timeout_s: float | None = None,
                 progress: Callable[[dict[str, Any]], None] | None = None,
                 sleep: Callable[[float], Any] = time.sleep) -> dict[str, Any]:
    """Enable, home, run a trajectory and wait for its Table I result. ``http`` is an httpx.Client
    with the Authorization header set. Returns the final run info (``result.table``)."""
    cid = f"cli-{os.getpid()}"
    hdr = {"X-Client-Id": cid}
    _check(http.post("/api/control/acquire", json={"client_id": cid, "name": "vertip run"}))
    try:
        st = _check(http.get("/api/status", headers=hdr))
        if st["state"] == "FAULT":
            raise DeviceError(f"console is in FAULT ({st['fault']}); fix it and POST /api/reset first")
        if st["state"] == "DISABLED":
            st = _check(http.post("/api/enable", headers=hdr))
        if st["state"] == "ENABLED":
            st = _check(http.post("/api/home", headers=hdr))
        t0 = time.monotonic()
        while st["state"] != "READY":
            if st["state"] == "FAULT" or time.monotonic() - t0 > 60:
                raise DeviceError(f"console did not become READY (state {st['state']}, fault {st.get('fault')})")
            sleep(0.1)
            st = _check(http.get("/api/status", headers=hdr))
        body: dict[str, Any] = {"name": name, "trials": trials, "loop": loop}
        if duration_s is not None:
            body["duration_s"] = duration_s
        if points_mm is not None:
            body["points_mm"] = points_mm
        run = _check(http.post("/api/runs", json=body, headers=hdr))
        rid = run["run_id"]
        limit = timeout_s or (((duration_s or 60.0) + 10.0) * trials + 30.0)
        t0 = time.monotonic()
        while True:
            info = _check(http.get(f"/api/runs/{rid}", headers=hdr))
            if progress is not None:
                progress(info)
            if info["state"] not in ("running", "paused"):
                return info
            if time.monotonic() - t0 > limit:
                http.post("/api/abort", json={"reason": "vertip run timeout"})
                raise DeviceError(f"run {rid} did not finish within {limit:.0f} s; aborted")
            sleep(0.25)
    finally:
        try:
            http.post("/api/control/release", json={"client_id": cid})
        except Exception:
            pass
