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
from collections.abc import Iterable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.errors import InvalidInputError
from vertip.core.metrics import rmse_table as core_rmse_table

SCHEMA_VERSION = 1
_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,120}\.jsonl$")


def software_version() -> str:
    """The installed ``vertip`` distribution version, ``0+unknown`` when run from a bare checkout."""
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
    """Compact JSON for one recording line; NaN/inf become null so strict readers can parse every line."""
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
    """``name`` reduced to ``[A-Za-z0-9_-]`` (others become ``_``), at most 40 chars; ``run`` if empty."""
    return re.sub(r"[^A-Za-z0-9_\-]+", "_", name)[:40] or "run"


def recording_path(root: Path, rec_id: str) -> Path:
    """Resolve a recording id inside ``root``; ids cannot escape it (no separators, no '..')."""
    if not isinstance(rec_id, str) or not _ID_RE.match(rec_id) or ".." in rec_id:
        raise InvalidInputError(
            f"recording id {rec_id!r} is not valid: use a file name like '20261215T024400Z-oval.jsonl' from GET /api/recordings"  # noqa: E501
        )
    root = Path(root).resolve()
    p = (root / rec_id).resolve()
    if p.parent != root:
        raise InvalidInputError(f"recording id {rec_id!r} escapes the recordings folder")
    return p


DEFAULT_FSYNC_INTERVAL_S = 0.5
"""At most this much recorded time is only in the page cache (lost on power failure)."""


class RecordingWriter:
    """One long-lived thread that opens, appends to, syncs and closes recording files, in the
    order it was asked to. Starting a run then costs the control tick no thread start, file
    creation or JSON of the header: only a queue put.

    Data is fsynced at most ``fsync_interval_s`` after it was written (and at close), so a
    power failure loses at most that much of a run; the fsync runs on this thread, never in a tick.
    """

    def __init__(self, fsync_interval_s: float = DEFAULT_FSYNC_INTERVAL_S, clock: Any = time.monotonic) -> None:
        if not (0.0 < float(fsync_interval_s) <= 60.0):
            raise InvalidInputError(f"fsync_interval_s must be in (0, 60] s, got {fsync_interval_s!r}")
        self.fsync_interval_s = float(fsync_interval_s)
        self.clock = clock
        self.fsyncs = 0
        self._dirty: dict[int, tuple[float, Recorder]] = {}  # id(rec) -> (first unsynced write, rec)
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="recording-writer", daemon=True)
        self._thread.start()

    def put(self, rec: Recorder, kind: str, data: Any = None) -> None:
        """Queue an operation (``kind``: data, rows, close...) on ``rec`` for the writer thread; never blocks."""
        self._q.put((rec, kind, data))

    def _run(self) -> None:
        while True:
            try:
                item = self._q.get(timeout=self._wait_s())
            except queue.Empty:
                item = ()
            if item is None:
                self.sync_due(force=True)
                return
            if item:
                rec, kind, data = item
                try:
                    rec._handle(kind, data)
                except OSError as exc:  # disk full, permissions...: keep the loop running, report it
                    rec.errors.append(f"{kind}: {exc}")
                if kind in ("data", "rows") and rec._fd is not None:
                    self._dirty.setdefault(id(rec), (self.clock(), rec))
                elif kind == "close":
                    self._dirty.pop(id(rec), None)  # close fsyncs
                    rec._done.set()
            self.sync_due()

    def _wait_s(self) -> float | None:
        if not self._dirty:
            return None
        oldest = min(t for t, _ in self._dirty.values())
        return max(0.0, oldest + self.fsync_interval_s - self.clock())

    def sync_due(self, force: bool = False) -> int:
        """fsync every file whose oldest unsynced write is ``fsync_interval_s`` old (writer thread)."""
        now, n = self.clock(), 0
        for key, (t, rec) in list(self._dirty.items()):
            if force or now - t >= self.fsync_interval_s:
                del self._dirty[key]
                if rec._fd is not None:
                    try:
                        os.fsync(rec._fd)
                        self.fsyncs += 1
                        n += 1
                    except OSError as exc:
                        rec.errors.append(f"fsync: {exc}")
        return n

    def stop(self, timeout_s: float = 5.0) -> None:
        """Flush and fsync what is pending, then stop the thread (join waits at most ``timeout_s`` s)."""
        self._q.put(None)
        self._thread.join(timeout_s)


class Recorder:
    """One recording file, written by a ``RecordingWriter`` thread (its own when none is given).

    ``append`` never blocks on disk: it queues a complete chunk of lines. ``close_soon`` queues
    the end line and the close; ``close`` also waits for them (idempotent).
    """

    def __init__(
        self,
        root: Path,
        name: str,
        header: dict[str, Any],
        *,
        utc: datetime | None = None,
        writer: RecordingWriter | None = None,
    ):
        self.root = Path(root)
        stamp = (utc or datetime.now(UTC)).strftime("%Y%m%dT%H%M%S%fZ")
        self.id = f"{stamp}-{safe_name(name)}.jsonl"
        self.path = self.root / self.id
        self._fd: int | None = None
        self._closed = False
        self._done = threading.Event()
        self.lines_written = 0
        self.errors: list[str] = []
        self._own = writer is None
        self._writer = writer if writer is not None else RecordingWriter()
        self._writer.put(
            self,
            "open",
            {
                "type": "header",
                "schema": SCHEMA_VERSION,
                "software": software_version(),
                "created_utc": stamp,
                **header,
            },
        )

    def _handle(self, kind: str, data: Any) -> None:
        """Writer thread only."""
        if kind == "open":
            self.root.mkdir(parents=True, exist_ok=True)
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_APPEND, 0o644)
            self._write((dumps(data) + "\n").encode())
        elif kind in ("data", "rows"):
            if kind == "rows":  # serialised here, not on the control thread that queued the rows
                data = "".join(dumps(r) + "\n" for r in data).encode()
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
        fd = self._fd
        if fd is None:
            raise OSError("recording file is not open")
        view = memoryview(data)
        while view:
            n = os.write(fd, view)
            view = view[n:]

    def append(self, records: Iterable[dict[str, Any]]) -> None:
        """Queue rows; the writer thread serialises them (the caller must not change them after)."""
        if self._closed:
            return
        rows = list(records)
        if rows:
            self._writer.put(self, "rows", rows)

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
    """A parsed recording (``read_recording``): header, ticks, events, endoscope frames and how it ended."""

    header: dict[str, Any]
    ticks: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)
    # endoscope frames at a reduced rate (server/endoscope_record.py): t_s, width, height, jpeg_b64
    endoscope: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    truncated: bool = False  # the last line was torn (crash mid-write) or a line was damaged
    complete: bool = False  # an end line was written
    damaged_line: int | None = None  # first unreadable interior line (1-based), if any

    @property
    def duration_s(self) -> float:
        """Time from the first to the last tick, s (0 with fewer than two ticks)."""
        return float(self.ticks[-1]["t_s"] - self.ticks[0]["t_s"]) if len(self.ticks) > 1 else 0.0


MAX_RECORDING_BYTES = 1_000_000_000  # a run of hours at 100 Hz stays far below; beyond: not ours


def read_recording(path: Path) -> Recording:
    """Parse a recording. A torn last line (crash mid-write) or a damaged interior line sets
    ``truncated`` and keeps every good line before it; a file without a readable header raises
    InvalidInputError saying what is wrong (never IndexError/UnicodeDecodeError)."""
    name = Path(path).name
    try:
        size = Path(path).stat().st_size
        if size > MAX_RECORDING_BYTES:
            raise InvalidInputError(
                f"{name} is {size / 1e6:.0f} MB: over the {MAX_RECORDING_BYTES / 1e6:.0f} MB "
                "a recording can be; not read"
            )
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise InvalidInputError(f"{name} cannot be read: {exc.strerror or exc}") from None
    lines = raw.split(b"\n")
    torn = bool(lines) and lines[-1].strip() != b""  # the file did not end on a newline
    body = [ln for ln in lines if ln.strip()]
    if not body:
        raise InvalidInputError(f"{name} is empty: not a recording")
    if torn and len(body) == 1:
        raise InvalidInputError(
            f"{name}: its header line is cut short ({len(body[0])} bytes, no newline): "
            "the recording was interrupted while it was being created"
        )
    if torn:
        body = body[:-1]
    header = _json_line(body[0])
    if not isinstance(header, dict) or header.get("type") != "header" or "schema" not in header:
        raise InvalidInputError(f"{name}: line 1 is not a recording header (damaged or not a Vertip recording)")
    rec = Recording(header=header, truncated=torn)
    for k, ln in enumerate(body[1:], start=2):
        obj = _json_line(ln)
        if not isinstance(obj, dict):
            rec.truncated = True  # damaged interior line: stop at the last good one
            rec.damaged_line = k  # counted among non-empty lines
            break
        kind = obj.get("type")
        if kind == "tick":
            if _finite_number(obj.get("t_s")):
                rec.ticks.append(obj)
        elif kind == "event":
            rec.events.append(obj)
        elif kind == "endoscope":
            if _finite_number(obj.get("t_s")) and isinstance(obj.get("jpeg_b64"), str):
                rec.endoscope.append(obj)
        elif kind == "end":
            rec.end, rec.complete = obj, True
    return rec


def _json_line(line: bytes) -> Any:
    try:
        return json.loads(line.decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError):
        return None


def _finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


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
    per_trial = [rmse_table(des[i : i + 1], mea[i : i + 1], th[i : i + 1]) for i in range(len(trials))]
    return {"table": table, "per_trial": per_trial, "n_trials": len(trials), "n_samples": m}


def rmse_table(desired_mm: np.ndarray, measured_mm: np.ndarray, theta_deg: np.ndarray) -> dict[str, float]:
    """Table I's RMSE row (:func:`vertip.core.metrics.rmse_table`), scalars only."""
    out = core_rmse_table(desired_mm, measured_mm, theta_deg)
    return {k: float(v) for k, v in out.items()}


def report(path: Path) -> dict[str, Any]:
    """Summary of one recording file: tick/event counts, duration (s), run fields, Table I RMSE and problems found;
    raises InvalidInputError when the header is unreadable."""
    rec = read_recording(path)
    run = rec.header.get("run")
    run = run if isinstance(run, dict) else {}
    problems: list[str] = []
    if rec.damaged_line is not None:
        problems.append(f"line {rec.damaged_line} is damaged: read up to the line before it")
    try:
        result = rmse_from_ticks(rec.ticks)
    except (KeyError, TypeError, ValueError) as exc:  # ticks without the tracking columns, or not numbers
        result = None
        problems.append(f"no RMSE: the tracking columns are missing or not numbers ({type(exc).__name__}: {exc})")
    return {
        "id": Path(path).name,
        "truncated": rec.truncated,
        "complete": rec.complete,
        "n_ticks": len(rec.ticks),
        "n_events": len(rec.events),
        "duration_s": rec.duration_s,
        "run": {k: run.get(k) for k in ("name", "kind", "trials", "loop")},
        "result": result,
        "problems": problems,
    }


def list_recordings(root: Path) -> list[dict[str, Any]]:
    """Recording files in ``root``, newest first: id, size (bytes), UTC modification time, run name. Unreadable or
    misnamed entries are skipped; a missing folder gives []."""
    root = Path(root)
    if not root.is_dir():
        return []
    out: list[dict[str, Any]] = []
    for p in root.glob("*.jsonl"):
        try:  # a dangling symlink, a folder named *.jsonl, a file gone meanwhile: skipped, never a 500
            st = p.stat()
            if not p.is_file() or not _ID_RE.match(p.name):
                continue
        except OSError:
            continue
        out.append(
            {
                "id": p.name,
                "size_bytes": st.st_size,
                "mtime": st.st_mtime,
                "modified_utc": datetime.fromtimestamp(st.st_mtime, UTC).isoformat(),
                "name": p.stem.split("-", 1)[-1],
            }
        )
    out.sort(key=lambda d: d.pop("mtime"), reverse=True)
    return out
