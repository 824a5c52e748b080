"""Session recordings: one JSON-lines file per run, written off the event loop, crash-safe.

Line 1 is a header {"type": "header", schema, software, config, calibration, run}; then one
line per tick {"type": "tick", ...flat scalars...} and per event {"type": "event", ...}; a
final {"type": "end"} when the run closes cleanly. Each tick's lines go out in ONE
``os.write`` from the writer thread, so ``kill -9`` leaves whole lines up to the last tick
(a torn last line is detected by the reader and reported as truncated). Flat scalar columns
make ``pandas.read_json(path, lines=True)`` give a usable table.
"""
from __future__ import annotations

import json
import os
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from vertip.core.errors import InvalidInputError

SCHEMA_VERSION = 1
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,120}\.jsonl$")


def software_version() -> str:
    try:
        from importlib.metadata import version
        return version("vertip")
    except Exception:  # not installed as a distribution
        return "0+unknown"


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    return str(o)


def dumps(obj: Any) -> str:
    # NaN is not JSON: it becomes null so every line stays parseable by strict readers.
    return json.dumps(_finite(obj), default=_json_default, separators=(",", ":"), allow_nan=False)


def _finite(obj: Any):
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _finite(obj.tolist())
    if isinstance(obj, np.floating):
        return _finite(float(obj))
    return obj


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", name)[:40] or "run"


def recording_path(root: Path, rec_id: str) -> Path:
    """Resolve a recording id inside ``root``; ids cannot escape it (no separators, no '..')."""
    if not isinstance(rec_id, str) or not _ID_RE.match(rec_id) or ".." in rec_id:
        raise InvalidInputError(
            f"recording id {rec_id!r} is not valid: use a file name like '20261215T024400Z-oval.jsonl' from GET /api/recordings")
    root = Path(root).resolve()
    p = (root / rec_id).resolve()
    if p.parent != root:
        raise InvalidInputError(f"recording id {rec_id!r} escapes the recordings folder")
    return p


class RecordingWriter:
    """One long-lived thread that opens, appends to, syncs and closes recording files, in the
    order it was asked to. Starting a run then costs the control tick no thread start, file
    creation or JSON of the header: only a queue put."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
        self._thread.start()

    def put(self, rec: "Recorder", kind: str, data: Any = None) -> None:
        self._q.put((rec, kind, data))

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            rec, kind, data = item
            try:
                rec._handle(kind, data)
            except OSError as exc:  # disk full, permissions...: keep the loop running, report it
                rec.errors.append(f"{kind}: {exc}")
            if kind == "close":
                rec._done.set()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._q.put(None)
        self._thread.join(timeout_s)


class Recorder:
    """One recording file, written by a ``RecordingWriter`` thread (its own when none is given).

    ``append`` never blocks on disk: it queues a complete chunk of lines. ``close_soon`` queues
    the end line and the close; ``close`` also waits for them (idempotent).
    """

    def __init__(self, root: Path, name: str, header: dict[str, Any], *, utc: datetime | None = None,
                 writer: RecordingWriter | None = None):
        self.root = Path(root)
        stamp = (utc or datetime.now(timezone.utc)).strftime("%Y%m%dT%H%M%S%fZ")
        self.id = f"{stamp}-{safe_name(name)}.jsonl"
        self.path = self.root / self.id
        self._fd: int | None = None
        self._closed = False
        self._done = threading.Event()
        self.lines_written = 0
        self.errors: list[str] = []
        self._own = writer is None
        self._writer = writer if writer is not None else RecordingWriter()
        self._writer.put(self, "open", {"type": "header", "schema": SCHEMA_VERSION, "software": software_version(),
                                        "created_utc": stamp, **header})

    def _handle(self, kind: str, data: Any) -> None:
        """Writer thread only."""
        if kind == "open":
            self.root.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            self._write((dumps(data) + "\n").encode())
        elif kind == "data":
            if self._fd is None:
                raise OSError("recording file is not open")
            self._write(data)
            self.lines_written += data.count(b"\n")
        elif kind == "close" and self._fd is not None:
            try:
                os.fsync(self._fd)
            finally:
                os.close(self._fd)
                self._fd = None

    def _write(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def append(self, records: Iterable[dict[str, Any]]) -> None:
        if self._closed:
            return
        data = "".join(dumps(r) + "\n" for r in records).encode()
        if data:
            self._writer.put(self, "data", data)

    def close_soon(self, end: dict[str, Any] | None = None) -> None:
        """Queue the end line and the close; returns at once (the control tick calls this)."""
        if self._closed:
            return
        self.append([{"type": "end", **(end or {})}])
        self._closed = True
        self._writer.put(self, "close")

    def close(self, end: dict[str, Any] | None = None, timeout_s: float = 5.0) -> None:
        """Close and wait until the file is written, synced and closed (idempotent)."""
        self.close_soon(end)
        self._done.wait(timeout_s)
        if self._own:
            self._writer.stop(timeout_s)


@dataclass
class Recording:
    header: dict[str, Any]
    ticks: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated: bool = False  # the last line was torn (crash mid-write)
    complete: bool = False  # an end line was written

    @property
    def duration_s(self) -> float:
        return float(self.ticks[-1]["t_s"] - self.ticks[0]["t_s"]) if len(self.ticks) > 1 else 0.0


def read_recording(path: Path) -> Recording:
    """Parse a recording; a torn last line sets ``truncated`` instead of failing."""
    raw = Path(path).read_bytes()
    lines = raw.split(b"\n")
    truncated = bool(lines and lines[-1].strip())  # file did not end on a newline
    body = [ln for ln in lines[:-1] if ln.strip()] if raw.endswith(b"\n") else [ln for ln in lines if ln.strip()]
    if not body:
        raise InvalidInputError(f"{Path(path).name} is empty: not a recording")
    if truncated:
        body = body[:-1]
    try:
        header = json.loads(body[0])
    except json.JSONDecodeError as exc:
        raise InvalidInputError(f"{Path(path).name}: first line is not JSON ({exc})") from None
    if header.get("type") != "header" or "schema" not in header:
        raise InvalidInputError(f"{Path(path).name}: no recording header on line 1")
    rec = Recording(header=header, truncated=truncated)
    for i, ln in enumerate(body[1:], start=2):
        try:
            obj = json.loads(ln)
        except json.JSONDecodeError:
            rec.truncated = True  # corrupt interior line: stop at the last good one
            break
        kind = obj.get("type")
        if kind == "tick":
            rec.ticks.append(obj)
        elif kind == "event":
            rec.events.append(obj)
        elif kind == "end":
            rec.end, rec.complete = obj, True
    return rec


def rmse_from_ticks(ticks: list[dict[str, Any]]) -> dict[str, Any] | None:
    """Table I from recorded tracking ticks (phase == "track"), grouped by trial."""
    by_trial: dict[int, list[dict[str, Any]]] = {}
    for t in ticks:
        sampled = t.get("sample", t.get("phase") == "track")  # "sample" marks the ticks the live table used
        if sampled and t.get("des_x_mm") is not None and t.get("tip_x_mm") is not None:
            by_trial.setdefault(int(t.get("trial", 1)), []).append(t)
    if not by_trial:
        return None
    m = min(len(v) for v in by_trial.values())
    if m < 1:
        return None
    trials = [by_trial[k][:m] for k in sorted(by_trial)]
    des = np.array([[[r["des_x_mm"], r["des_y_mm"], r["des_z_mm"]] for r in tr] for tr in trials], float)
    mea = np.array([[[r["tip_x_mm"], r["tip_y_mm"], r["tip_z_mm"]] for r in tr] for tr in trials], float)
    th = np.array([[r.get("theta_deg") or 0.0 for r in tr] for tr in trials], float)
    table = rmse_table(des, mea, th)
    per_trial = [rmse_table(des[i:i + 1], mea[i:i + 1], th[i:i + 1]) for i in range(len(trials))]
    return {"table": table, "per_trial": per_trial, "n_trials": len(trials), "n_samples": m}


def rmse_table(desired_mm: np.ndarray, measured_mm: np.ndarray, theta_deg: np.ndarray) -> dict[str, float]:
    """The lead's core.metrics.rmse_table when present; same formula otherwise (eq. under Table I)."""
    try:
        from vertip.core.metrics import rmse_table as core_rmse
    except ImportError:
        core_rmse = None
    if core_rmse is not None:
        out = core_rmse(desired_mm, measured_mm, theta_deg)
        return {k: float(v) for k, v in dict(out).items() if np.isscalar(v)}
    d = np.asarray(measured_mm) - np.asarray(desired_mm)
    per_axis = np.sqrt(np.mean(np.mean(d ** 2, axis=1), axis=0))
    norm = float(np.sqrt(np.mean(np.mean(np.sum(d ** 2, axis=-1), axis=1))))
    theta = float(np.sqrt(np.mean(np.mean(np.asarray(theta_deg) ** 2, axis=1))))
    return {"x_mm": float(per_axis[0]), "y_mm": float(per_axis[1]), "z_mm": float(per_axis[2]),
            "norm_mm": norm, "theta_deg": theta}


def report(path: Path) -> dict[str, Any]:
    rec = read_recording(path)
    run = rec.header.get("run") or {}
    return {"id": Path(path).name, "truncated": rec.truncated, "complete": rec.complete,
            "n_ticks": len(rec.ticks), "n_events": len(rec.events), "duration_s": rec.duration_s,
            "run": {"name": run.get("name"), "kind": run.get("kind"), "trials": run.get("trials"),
                    "loop": run.get("loop")},
            "result": rmse_from_ticks(rec.ticks)}


def list_recordings(root: Path) -> list[dict[str, Any]]:
    root = Path(root)
    if not root.is_dir():
        return []
    out = []
    for p in sorted(root.glob("*.jsonl"), key=lambda p: p.stat().st_mtime, reverse=True):
        st = p.stat()
        out.append({"id": p.name, "size_bytes": st.st_size,
                    "modified_utc": datetime.fromtimestamp(st.st_mtime, timezone.utc).isoformat(),
                    "name": p.stem.split("-", 1)[-1]})
    return out


def now_wall() -> float:
    return time.time()
