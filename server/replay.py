"""Play a recording back into the telemetry stream and the viser scene (pause, seek, speed)."""
from __future__ import annotations

import asyncio
import itertools
import time
from typing import Any, Callable

from vertip.server.loop import telemetry_from_record
from vertip.server.recording import Recording, dumps

_ids = itertools.count(1)


class Replayer:
    def __init__(self, rec: Recording, recording_id: str, *, speed: float = 1.0,
                 publish: Callable[[str], None] | None = None, scene: Any = None):
        self.rec, self.recording_id = rec, recording_id
        self.id = f"p{next(_ids)}"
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
        return {"replay_id": self.id, "recording_id": self.recording_id, "t_s": round(self.t_s, 4),
                "duration_s": self.duration_s, "speed": self.speed, "paused": self.paused, "done": self.done,
                "truncated": self.rec.truncated, "n_ticks": len(self.ticks)}

    def control(self, action: str, t_s: float | None = None, speed: float | None = None) -> None:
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
        self.t_s = min(max(0.0, float(t_s)), self.duration_s)
        self._i = 0
        while self._i < len(self.ticks) and self.ticks[self._i]["t_s"] - self.t_start < self.t_s:
            self._i += 1
        self.done = False

    def _emit(self, tick: dict[str, Any]) -> None:
        msg = telemetry_from_record(tick, self.n_segments, self.n_cables, replay=True)
        msg["replay_id"] = self.id
        if self.publish is not None:
            self.publish(dumps(msg))
        if self.scene is not None:
            self.scene.update_from_tick(msg)
        self.emitted += 1

    def step_to(self, t_s: float) -> int:
        """Emit every tick up to replay time ``t_s``; returns how many (used by tests and the CLI)."""
        n = 0
        while self._i < len(self.ticks) and self.ticks[self._i]["t_s"] - self.t_start <= t_s + 1e-9:
            self._emit(self.ticks[self._i])
            self._i += 1
            n += 1
        self.t_s = min(t_s, self.duration_s)
        if self._i >= len(self.ticks):
            self.done = True
        return n

    async def run(self, tick_s: float = 0.02) -> None:
        last = time.monotonic()
        while not self._stop:
            await asyncio.sleep(tick_s)
            now = time.monotonic()
            if not self.paused and not self.done:
                self.step_to(self.t_s + (now - last) * self.speed)
            last = now

    def start(self) -> "Replayer":
        self.task = asyncio.create_task(self.run(), name=f"replay-{self.id}")
        return self
