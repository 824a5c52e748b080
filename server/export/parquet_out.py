"""Recording -> Parquet for analysis: one row per tick (the recording's flat columns unchanged),
events in ``<out stem>.events.parquet``, the header as JSON in the file's key-value metadata."""

from __future__ import annotations

import json
from pathlib import Path

from vertip.core.errors import InvalidInputError
from vertip.server.recording import Recording


def export_parquet(rec: Recording, out: Path) -> list[Path]:
    """Write the ticks to ``out`` and the events beside it (``<stem>.events.parquet``), header and end in the file
    metadata; returns the paths written. Raises InvalidInputError without pandas/pyarrow."""
    try:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError as exc:  # pragma: no cover - both are dependencies
        raise InvalidInputError(f"--parquet needs pandas and pyarrow ({exc})") from None
    out = Path(out)
    meta = {
        b"vertip.header": json.dumps(rec.header, default=str).encode(),
        b"vertip.end": json.dumps(rec.end, default=str).encode(),
    }
    ticks = pd.DataFrame([{k: v for k, v in t.items() if k != "type"} for t in rec.ticks])
    table = pa.Table.from_pandas(ticks, preserve_index=False)
    pq.write_table(table.replace_schema_metadata({**(table.schema.metadata or {}), **meta}), out)
    ev_path = out.with_name(out.stem + ".events.parquet")
    rows = [{k: v for k, v in e.items() if k != "type"} for e in rec.events]
    cols = list(dict.fromkeys(["t_s", "level", "kind", "message", *(k for r in rows for k in r)]))
    events = pd.DataFrame(rows, columns=cols)
    pq.write_table(pa.Table.from_pandas(events, preserve_index=False), ev_path)
    return [out, ev_path]
