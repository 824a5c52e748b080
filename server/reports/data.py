"""A recording as arrays for figures and tables: the flat tick columns, the run's reference, its
Table I/II result and the paper's hardware row it is compared with (always marked as hardware)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.metrics import PAPER_TABLE_I, PAPER_TABLE_II
from vertip.core.trajectories import PAPER_DURATIONS_S
from vertip.server.recording import Recording, read_recording, rmse_from_ticks


@dataclass(frozen=True)
class HardwareRow:
    """A row of the paper's tables: measured on the authors' hardware, not by this software."""

    source: str  # e.g. "hardware (paper Table I)"
    values: dict[str, float]


@dataclass(frozen=True)
class RunData:
    """One recording, column-wise. Arrays are float (NaN where a tick had no value)."""

    id: str
    label: str  # short name for legends: "<name> (<loop>) <id stem>"
    kind: str | None  # "trajectory" | "suction" | None
    name: str | None
    loop: str | None
    duration_s: float | None  # the run's planned duration per trial
    mode: str | None  # "sim" | "hardware" ...
    header: dict[str, Any]
    columns: dict[str, np.ndarray]
    events: list[dict[str, Any]]
    end: dict[str, Any] | None
    truncated: bool
    complete: bool
    result: dict[str, Any] | None  # rmse_from_ticks (recomputed from the ticks)
    reference_mm: np.ndarray | None  # (m, 3) the run's reference path from the header
    hardware: HardwareRow | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_ticks(self) -> int:
        """Number of ticks (rows) in the recording."""
        return int(len(self.columns.get("t_s", ())))

    def col(self, name: str) -> np.ndarray:
        """A column (NaN-filled if the recording lacks it)."""
        c = self.columns.get(name)
        return c if c is not None else np.full(self.n_ticks, np.nan)

    def has(self, name: str) -> bool:
        """Whether column ``name`` exists with at least one finite value."""
        c = self.columns.get(name)
        return c is not None and bool(np.any(np.isfinite(c)))

    def samples(self) -> np.ndarray:
        """Boolean mask of the ticks the Table I result uses (``sample`` or phase == track)."""
        s = self.columns.get("sample")
        if s is not None:
            return s > 0.5
        return self.columns.get("_track", np.zeros(self.n_ticks)) > 0.5

    def trials(self) -> list[int]:
        """Trial numbers that have sampled ticks, ascending."""
        tr = self.col("trial")
        return sorted({int(t) for t in tr[self.samples() & np.isfinite(tr)]})


def _to_float(v: Any) -> float:
    if v is None:
        return np.nan
    if isinstance(v, bool):
        return float(v)
    try:
        return float(v)
    except (TypeError, ValueError):
        return np.nan


def _columns(ticks: list[dict[str, Any]]) -> tuple[dict[str, np.ndarray], dict[str, list]]:
    names: dict[str, None] = {}
    for t in ticks:
        for k in t:
            names.setdefault(k, None)
    num, text = {}, {}
    for k in names:
        if k == "type":
            continue
        vals = [t.get(k) for t in ticks]
        if any(isinstance(v, str) for v in vals):
            text[k] = vals
        else:
            num[k] = np.array([_to_float(v) for v in vals], float)
    if "phase" in text:
        num["_track"] = np.array([p == "track" for p in text["phase"]], float)
    return num, text


def hardware_row(kind: str | None, name: str | None, duration_s: float | None) -> HardwareRow | None:
    """The paper's hardware row for this run (Table II for the star at its three durations)."""
    if kind not in (None, "trajectory") or name is None:
        return None
    if name == "star" and duration_s is not None:
        for d, row in PAPER_TABLE_II.items():
            if abs(float(duration_s) - d) < 0.01:
                vals = dict(row)
                vals.setdefault("norm_mm", float(np.sqrt(vals["x_mm"] ** 2 + vals["y_mm"] ** 2 + vals["z_mm"] ** 2)))
                return HardwareRow(f"hardware (paper Table II, {d:g} s)", vals)
        return None
    if name in PAPER_TABLE_I:
        paper_s = PAPER_DURATIONS_S.get(name)
        note = (
            ""
            if duration_s is None or paper_s is None or abs(float(duration_s) - paper_s) < 0.01
            else f", {paper_s:g} s; this run {float(duration_s):g} s"
        )
        return HardwareRow(f"hardware (paper Table I{note})", dict(PAPER_TABLE_I[name]))
    return None


def run_data(rec: Recording, rec_id: str) -> RunData:
    """A read recording as report data: numeric columns, the run's reference path (mm, RCM), the
    Table I result recomputed from the ticks and the paper's hardware row to compare with."""
    run = rec.header.get("run") or {}
    num, text = _columns(rec.ticks)
    ref = run.get("points_mm")
    ref_mm = np.asarray(ref, float) if ref else None
    kind, name, loop = run.get("kind"), run.get("name"), run.get("loop")
    stem = rec_id.rsplit(".", 1)[0]
    label = f"{name or 'run'} ({loop or '?'}) {stem[:22]}"
    return RunData(
        id=rec_id,
        label=label,
        kind=kind,
        name=name,
        loop=loop,
        duration_s=run.get("duration_s"),
        mode=rec.header.get("mode")
        or ("sim" if (rec.header.get("config") or {}).get("hardware") is None else "hardware"),
        header=rec.header,
        columns=num,
        events=list(rec.events),
        end=rec.end,
        truncated=rec.truncated,
        complete=rec.complete,
        result=rmse_from_ticks(rec.ticks),
        reference_mm=ref_mm,
        hardware=hardware_row(kind, name, run.get("duration_s")),
        extra={"text": text},
    )


def load_run(path: Path) -> RunData:
    """Read the recording at ``path`` (a .jsonl, possibly truncated) into RunData."""
    return run_data(read_recording(Path(path)), Path(path).name)
