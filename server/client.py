"""A small synchronous client of the console's REST API (used by `vertip run` and examples).

While a script holds the control lease it keeps it alive the way the page does: a background
thread POSTs ``/api/control/heartbeat`` at ``HEARTBEAT_HZ`` (a server-side dead-man pauses any
motion whose holder falls silent). A lease held by someone else is a :class:`ControlHeld`
error that says who holds it and what to do; ``take_control=True`` waits for the holder to let go.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from typing import Any

from vertip.core.errors import DeviceError, VertipError

HEARTBEAT_HZ = 5.0  # >= 4 Hz: well inside the server's silence limits (browser 1 s, lease 3 s)


class ConsoleError(VertipError):
    """A console request failed: HTTP status >= 400 or no server; the message names the method, path, status and
    detail."""


class ControlHeld(ConsoleError):
    """Someone else holds the control lease (HTTP 409 on acquire)."""

    def __init__(self, message: str, holder: dict[str, Any] | None):
        super().__init__(message)
        self.holder = holder


def _detail(r) -> Any:
    try:
        body = r.json()
        return body.get("detail", r.text) if isinstance(body, dict) else body
    except Exception:
        return r.text


def _check(r) -> dict[str, Any]:
    if r.status_code >= 400:
        raise ConsoleError(f"{r.request.method} {r.request.url.path} -> {r.status_code}: {_detail(r)}")
    return r.json()


def holder_text(holder: dict[str, Any] | None) -> str:
    """Human-readable name of a lease holder (``{name, client_id}`` from a 409), for error messages."""
    if not holder:
        return "another client"
    name, cid = holder.get("name"), holder.get("client_id")
    return f"'{name}' ({cid})" if name and name != cid else f"client {cid}"


class Heartbeat:
    """Keep a control lease alive from a background thread (POST /api/control/heartbeat at ``rate_hz``).

    Uses its own connection (``make_client()``), so a slow request on the main thread never
    delays a beat. ``lost`` is set when the server says the lease is no longer ours."""

    def __init__(
        self,
        make_client: Callable[[], Any],
        lease: str | None,
        *,
        rate_hz: float = HEARTBEAT_HZ,
        clock: Callable[[], float] = time.monotonic,
    ):
        if rate_hz < 4.0:
            raise ValueError(f"heartbeat rate {rate_hz} Hz is below 4 Hz; the dead-man would pause the run")
        self.make_client, self.lease, self.period_s, self.clock = make_client, lease, 1.0 / rate_hz, clock
        self.beats = 0
        self.failures = 0
        self.lost = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Heartbeat:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        """Start beating on a daemon thread (``period_s`` apart); ``lost`` is set if the lease goes."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="vertip-heartbeat", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop beating and join the thread (waits at most 2 s)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _run(self) -> None:
        with self.make_client() as http:
            next_at = self.clock()
            while not self._stop.is_set():
                try:
                    r = http.post(
                        "/api/control/heartbeat", headers={} if self.lease is None else {"X-Lease": self.lease}
                    )
                    if r.status_code == 200 and r.json().get("renewed") is False or r.status_code in (401, 409):
                        self.lost.set()
                    self.beats += 1
                except Exception:  # server busy or briefly gone: the next beat retries
                    self.failures += 1
                next_at += self.period_s
                self._stop.wait(max(0.0, next_at - self.clock()))


def acquire(
    http,
    client_id: str,
    name: str,
    *,
    take_control: bool = False,
    wait_s: float = 60.0,
    sleep: Callable[[float], Any] = time.sleep,
    clock: Callable[[], float] = time.monotonic,
) -> dict:
    """Take the control lease. Held by someone else: :class:`ControlHeld` with what to do, or with
    ``take_control`` wait up to ``wait_s`` for the holder to release it (or for its lease to lapse)."""
    t0 = clock()
    while True:
        r = http.post("/api/control/acquire", json={"client_id": client_id, "name": name})
        if r.status_code != 409:
            return _check(r)
        body = r.json() if r.headers.get("content-type", "").startswith("application/json") else {}
        holder = body.get("holder")
        if not take_control:
            raise ControlHeld(
                f"control of the robot is held by {holder_text(holder)}. Press 'Release control' in that "
                "browser (or close its tab), then run this again; or pass --take-control to wait for it to be "
                "released.",
                holder,
            )
        if clock() - t0 > wait_s:
            raise ControlHeld(
                f"control is still held by {holder_text(holder)} after waiting {wait_s:.0f} s; "
                "release it there and try again",
                holder,
            )
        sleep(0.5)


def scripted_run(
    http,
    name: str,
    *,
    duration_s: float | None,
    trials: int = 1,
    loop: str = "closed",
    points_mm: list | None = None,
    timeout_s: float | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    sleep: Callable[[float], Any] = time.sleep,
    take_control: bool = False,
    make_client: Callable[[], Any] | None = None,
) -> dict[str, Any]:
    """Enable, home, run a trajectory and wait for its Table I result. ``http`` is an httpx.Client
    with the Authorization header set. Returns the final run info (``result.table``); a run that
    ended in fault or abort carries ``fault`` (the console's fault record) and ``reason``.

    The lease is kept alive by a :class:`Heartbeat` thread on a second client (``make_client``,
    default: a copy of ``http``'s base URL and headers) from acquire to release."""
    import httpx

    if make_client is None:
        make_client = lambda: httpx.Client(base_url=http.base_url, headers=dict(http.headers), timeout=2.0)  # noqa: E731
    got = acquire(http, "cli", f"vertip run (pid {os.getpid()})", take_control=take_control, sleep=sleep)
    hdr = {"X-Lease": got["lease"]}  # the lease secret: every moving request carries it
    beat = Heartbeat(make_client, got["lease"])
    beat.start()
    try:
        st = _check(http.get("/api/status", headers=hdr))
        if st["state"] == "FAULT":
            raise DeviceError(
                f"console is in FAULT ({st['fault']}); clear the cause and press Reset (or POST /api/reset) first"
            )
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
                break
            if time.monotonic() - t0 > limit:
                http.post("/api/abort", json={"reason": "vertip run timeout"})
                raise DeviceError(f"run {rid} did not finish within {limit:.0f} s; aborted")
            sleep(0.25)
        if info["state"] != "done":
            st = _check(http.get("/api/status", headers=hdr))
            info = {**info, "fault": st.get("fault"), "console_state": st.get("state"), "reason": _end_reason(info, st)}
        info["heartbeats"] = beat.beats
        return info
    finally:
        beat.stop()
        try:
            http.post("/api/control/release", headers=hdr)
        except Exception:
            pass


def _end_reason(info: dict[str, Any], status: dict[str, Any]) -> str:
    f = status.get("fault")
    if info["state"] == "fault" and f:
        kind, detail = f.get("kind") or "fault", str(f.get("detail") or "")
        return detail if detail.startswith(f"{kind}:") else f"{kind}: {detail}".strip()
    for ev in reversed(status.get("events") or []):
        if ev.get("kind") in ("run", "abort", "fault", "deadman", "lease") and info["run_id"] in ev.get("message", ""):
            return ev["message"]
    return f"run {info['state']}"
