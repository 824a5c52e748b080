"""A sweep's outputs: the results table (Parquet and CSV) and a one-page HTML summary."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

GROUP = ["trajectory", "speed", "loop", "law", "scenario"]
METRICS = ["true_rmse_norm_mm", "true_rmse_theta_deg", "camera_rmse_norm_mm", "finish_s"]


def results_frame(rows: list[dict[str, Any]]):
    """Sweep result rows as a DataFrame in task order."""
    import pandas as pd

    return pd.DataFrame(rows).sort_values("index").reset_index(drop=True)


def summary_frame(df):
    """Mean and standard deviation over the seeds (and any gain values) per group."""
    keys = [k for k in GROUP if k in df.columns] + [c for c in df.columns if c.startswith("gain_")]
    agg = df.groupby(keys, dropna=False)[METRICS].agg(["mean", "std", "count"])
    agg.columns = [f"{m}_{s}" for m, s in agg.columns]
    return agg.reset_index()


def _figure(df) -> bytes:
    fig = Figure(figsize=(8.0, 3.6))
    ax_p, ax_t = fig.subplots(1, 2)
    groups = sorted({(r.loop, r.law) for r in df.itertuples()})
    cases = sorted({(r.trajectory, r.speed) for r in df.itertuples()})
    x = np.arange(len(cases))
    w = 0.8 / max(1, len(groups))
    for j, (loop, law) in enumerate(groups):
        sub = df[(df["loop"] == loop) & (df["law"] == law)]
        for ax, col in ((ax_p, "true_rmse_norm_mm"), (ax_t, "true_rmse_theta_deg")):
            for i, (tr, sp) in enumerate(cases):
                v = sub[(sub["trajectory"] == tr) & (sub["speed"] == sp)][col].to_numpy()
                if v.size:
                    xs = np.full(v.size, x[i] - 0.4 + w * (j + 0.5))
                    ax.scatter(xs, v, s=12, color=f"C{j}", label=f"{loop} / {law}" if i == 0 else None)
    for ax, lab in ((ax_p, "RMSE |p| (mm), true tip"), (ax_t, "RMSE Θ (°), true tip")):
        ax.set_xticks(x, [f"{t}\n×{s:g}" for t, s in cases], fontsize=7)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, axis="y")
    ax_p.legend(fontsize=7)
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="svg", bbox_inches="tight", metadata={"Date": None})
    return buf.getvalue()


def write_outputs(rows: list[dict[str, Any]], out_dir: Path, *, name: str, timing: dict[str, Any]) -> dict[str, str]:
    """Write the results as Parquet, CSV and an HTML summary, and the timing JSON, into ``out_dir``; returns the paths
    by kind."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    df = results_frame(rows)
    paths = {
        "parquet": out_dir / f"{name}.parquet",
        "csv": out_dir / f"{name}.csv",
        "html": out_dir / f"{name}.html",
        "timing": out_dir / f"{name}.timing.json",
    }
    df.to_parquet(paths["parquet"], index=False)
    df.to_csv(paths["csv"], index=False)
    paths["timing"].write_text(json.dumps(timing, indent=2))
    summ = summary_frame(df)
    table = summ.to_html(index=False, float_format=lambda v: f"{v:.3f}", na_rep="–", classes="summary")
    svg = base64.b64encode(_figure(df)).decode()
    paths["html"].write_text(
        f"""<!doctype html><html lang="en"><head><meta charset="utf-8">
<title>sweep {html.escape(name)}</title><style>body{{font-family:system-ui,sans-serif;margin:24px}}
table{{border-collapse:collapse;font-size:12px}}td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}</style>
</head><body><h1>Sweep {html.escape(name)}</h1>
<p>{len(df)} simulated trials on {html.escape(str(timing.get("engine")))}: {timing.get("wall_s", 0):.1f} s wall.
RMSE as under the paper's Table I, against the plant's true tip ("true") and as the camera pipeline saw it
("camera"); mean / std / count over seeds per group. Full table: {html.escape(paths["csv"].name)}.</p>
<figure data-figure="sweep"><img alt="sweep results" src="data:image/svg+xml;base64,{svg}"></figure>
{table}</body></html>""",
        encoding="utf-8",
    )
    return {k: str(v) for k, v in paths.items()}
