"""The viser scene in its own process, behind the same small interface as ``Scene``.

Why: viser's server threads share the GIL with whatever process hosts them; in the API
process they delayed the telemetry fan-out (p99 25 -> 47 ms in `vertip bench loop`). Here the
API keeps only a proxy: ticks are coalesced to the newest and sent at most at the scene's rate
by one sender thread (callers never block), path/suction/camera updates are sent in order.
The scene process runs at background priority and exits when its pipe closes.
"""

from __future__ import annotations

import multiprocessing
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np

from vertip.core.config import RobotGeometry

_NICE = 5  # below the API and far below the control process


def _scene_main(geometry: RobotGeometry, host: str, port: int, conn) -> None:
    import os

    try:
        os.setpriority(os.PRIO_PROCESS, 0, _NICE)
    except OSError:
        pass
    from vertip.server.scene import Scene

    try:
        scene = Scene(geometry, host=host, port=port)
    except Exception as exc:
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", scene.url, scene.port))
    calls: dict[str, Callable[..., None]] = {
        "tick": scene.push_tick,
        "planned": scene.set_planned_path,
        "suction": scene.set_suction,
        "camera": scene.set_camera,
    }
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg[0] == "stop":
            break
        if msg[0] == "stats":
            conn.send(
                (
                    "stats",
                    {
                        "updates": scene.updates,
                        "viewers": scene.viewer_count(),
                        "trace_points": len(scene.trace),
                        "planned": scene.planned_h is not None,
                        "suction": scene.suction_h is not None,
                    },
                )
            )
            continue
        try:
            calls[msg[0]](*msg[1], **msg[2])
        except Exception:  # a bad update must never kill the view
            pass
    scene.close()


class SceneProcess:
    """``Scene``'s inputs (push_tick, set_planned_path, set_suction, set_camera), url, close."""

    def __init__(
        self,
        geometry: RobotGeometry,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        max_hz: float = 20.0,
        start_timeout_s: float = 60.0,
    ):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe(duplex=True)
        self._proc = ctx.Process(
            target=_scene_main, args=(geometry, host, port, child), name="vertip-scene", daemon=True
        )
        self._proc.start()
        child.close()
        if not self._conn.poll(start_timeout_s):
            self._proc.kill()
            raise RuntimeError(f"the scene process did not start within {start_timeout_s:.0f} s")
        msg = self._conn.recv()
        if msg[0] != "ready":
            self._proc.join(5.0)
            raise RuntimeError(f"viser scene failed: {msg[1]}")
        self.url, self.port = msg[1], msg[2]
        self.period_s = 1.0 / max_hz
        self._tick: dict[str, Any] | None = None
        self._cmds: deque = deque()
        self._lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = False
        self.sent_ticks = 0
        self._thread = threading.Thread(target=self._run, name="vertip-scene-tx", daemon=True)
        self._thread.start()

    # ---- inputs (any thread, non-blocking) -------------------------------------------------
    def push_tick(self, tick: dict[str, Any]) -> None:
        """Any thread: the newest telemetry tick for the view (older unsent ones are dropped)."""
        with self._lock:
            self._tick = tick
        self._wake.set()

    update_from_tick = push_tick

    def _call(self, name: str, *args: Any, **kw: Any) -> None:
        with self._lock:
            self._cmds.append((name, args, kw))
        self._wake.set()

    def set_planned_path(self, points_mm: np.ndarray) -> None:
        """Show a planned path ((n, 3) mm, RCM)."""
        self._call("planned", np.asarray(points_mm, float))

    def set_suction(self, path_mm: np.ndarray, region_mm: np.ndarray | None = None) -> None:
        """Show a suction path ((n, 3) mm, RCM) and optionally its blood region as points ((m, 3) mm, RCM)."""
        self._call("suction", np.asarray(path_mm, float), None if region_mm is None else np.asarray(region_mm, float))

    def set_camera(self, camera_to_rcm: np.ndarray, **kw: Any) -> None:
        """Show the camera at ``camera_to_rcm`` (4x4, p_rcm = H p_cam)."""
        self._call("camera", np.asarray(camera_to_rcm, float), **kw)

    # ---- sender ----------------------------------------------------------------------------
    def _run(self) -> None:
        last = 0.0
        while not self._stop:
            self._wake.wait(0.5)
            self._wake.clear()
            with self._lock:
                cmds, self._cmds = list(self._cmds), deque()
                tick = self._tick if time.monotonic() - last >= self.period_s else None
                if tick is not None:
                    self._tick = None
            try:
                for name, args, kw in cmds:
                    self._conn.send((name, args, kw))
                if tick is not None:
                    self._conn.send(("tick", (tick,), {}))
                    self.sent_ticks += 1
                    last = time.monotonic()
            except (OSError, EOFError, BrokenPipeError):
                return
            if self._tick is not None:  # a newer tick came in before its slot: wake up for it
                time.sleep(max(0.0, self.period_s - (time.monotonic() - last)))
                self._wake.set()

    def stats(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """What the scene process has drawn (sent after every update queued before this call)."""
        with self._rx_lock:
            self._call("stats")
            if not self._conn.poll(timeout_s):
                raise TimeoutError("the scene process did not answer")
            return self._conn.recv()[1]

    def alive(self) -> bool:
        """Whether the scene's child process still runs."""
        return self._proc.is_alive()

    def close(self) -> None:
        """Stop the sender thread and the child process (asked, then killed after 5 s)."""
        self._stop = True
        self._wake.set()
        self._thread.join(1.0)
        try:
            self._conn.send(("stop",))
        except (OSError, EOFError, BrokenPipeError):
            pass
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._conn.close()
