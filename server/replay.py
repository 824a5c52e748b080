"""Play a recording back into one viewer's telemetry stream, or (lease holder only) into the
shared view: every stream and the viser scene (pause, seek, speed).

Replay ids are random (``p`` + 8 URL-safe characters): a per-stream replay's id is known only
to the client that started it, so nobody else can steer it."""

from __future__ import annotations

import asyncio
import secrets
import time
from collections.abc import Callable
from typing import Any

from vertip.server.loop import telemetry_from_record
from vertip.server.recording import Recording, dumps


class Replayer:
    """One playback of a recording: its ticks re-sent as telemetry (``publish``) and to ``scene``, on
    the recording's own time axis (s from its first tick) times ``speed``."""

    def __init__(
        self,
        rec: Recording,
        recording_id: str,
        *,
        speed: float = 1.0,
        publish: Callable[[str], Any] | None = None,
        scene: Any = None,
        stream_id: str | None = None,
    ):
        self.rec, self.recording_id = rec, recording_id
        self.id = f"p{secrets.token_urlsafe(6)}"
        self.stream_id = stream_id  # None: the shared view
        self.speed = float(speed)
        self.publish, self.scene = publish, scene
        geo = rec.header.get("config", {}).get("geometry", {})
        self.n_segments = len(geo.get("segment_lengths_mm", [50, 50]))
        self.n_cables = len(geo.get("cables", [0] * 6))
        self.ticks = rec.ticks
        self.t_start = self.ticks[0]["t_s"] if self.ticks else 0.0
        self.duration_s = rec.duration_s
        self.t_s = 0.0  # replay time from the first tick
        self.paused = False
        self.done = False
        self._i = 0
        self._stop = False
        self.task: asyncio.Task | None = None
        self.emitted = 0

    def info(self) -> dict[str, Any]:
        """Replay id, recording id, position and duration (s), speed, paused/done flags."""
        return {
            "replay_id": self.id,
            "recording_id": self.recording_id,
            "t_s": round(self.t_s, 4),
            "duration_s": self.duration_s,
            "speed": self.speed,
            "paused": self.paused,
            "done": self.done,
            "truncated": self.rec.truncated,
            "n_ticks": len(self.ticks),
            "target": "shared" if self.stream_id is None else "stream",
        }

    def control(self, action: str, t_s: float | None = None, speed: float | None = None) -> None:
        """``pause``, ``play`` (from the start when done), ``seek`` to ``t_s`` (s), ``speed`` (x real time),
        ``stop``; other actions are ignored."""
        if action == "pause":
            self.paused = True
        elif action == "play":
            self.paused = False
            if self.done:
                self.seek(0.0)
        elif action == "seek":
            self.seek(t_s or 0.0)
        elif action == "speed" and speed:
            self.speed = float(speed)
        elif action == "stop":
            self._stop = True

    def seek(self, t_s: float) -> None:
        """Jump to replay time ``t_s`` (s, clamped to the recording); the next step emits from there."""
        self.t_s = min(max(0.0, float(t_s)), self.duration_s)
        self._i = 0
        while self._i < len(self.ticks) and self.ticks[self._i]["t_s"] - self.t_start < self.t_s:
            self._i += 1
        self.done = False

    def _emit(self, tick: dict[str, Any]) -> None:
        msg = telemetry_from_record(tick, self.n_segments, self.n_cables, replay=True)
        msg["replay_id"] = self.id
        if self.publish is not None and self.publish(dumps(msg)) is False:
            self._stop = True  # its viewer's stream is gone
        if self.scene is not None:
            self.scene.update_from_tick(msg)
        self.emitted += 1

    def step_to(self, t_s: float) -> int:
        """Emit every tick up to replay time ``t_s``; returns how many (used by tests and the CLI)."""
        n = 0
        while not self._stop and self._i < len(self.ticks) and self.ticks[self._i]["t_s"] - self.t_start <= t_s + 1e-9:
            self._emit(self.ticks[self._i])
            self._i += 1
            n += 1
        self.t_s = min(t_s, self.duration_s)
        if self._i >= len(self.ticks):
            self.done = True
        return n

    async def run(self, tick_s: float = 0.02) -> None:
        """Emit ticks as replay time advances (every ``tick_s`` s of wall time) until stopped."""
        last = time.monotonic()
        while not self._stop:
            await asyncio.sleep(tick_s)
            now = time.monotonic()
            if not self.paused and not self.done:
                self.step_to(self.t_s + (now - last) * self.speed)
            last = now

    def start(self) -> Replayer:
        """Start run() as a task on the running event loop; returns self."""
        self.task = asyncio.create_task(self.run(), name=f"replay-{self.id}")
        return self
