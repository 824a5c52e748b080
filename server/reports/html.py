"""One self-contained HTML page (figures embedded as data: URIs, no scripts, no network)."""

from __future__ import annotations

import base64
import html
from collections.abc import Sequence
from datetime import UTC, datetime

import numpy as np

from vertip.core.rigid import RigidTool, rigid_tool_summary

from .data import RunData

COLS = (("x_mm", "X (mm)"), ("y_mm", "Y (mm)"), ("z_mm", "Z (mm)"), ("norm_mm", "|p| (mm)"), ("theta_deg", "Θ (°)"))

CSS = """
body{font-family:system-ui,sans-serif;margin:24px;color:#222;max-width:1500px}
h1{font-size:22px}h2{font-size:18px;border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:32px}
h3{font-size:15px}
table{border-collapse:collapse;font-size:13px;margin:8px 0}
th,td{border:1px solid #ccc;padding:3px 8px;text-align:right}th{background:#f2f2f2}
td.l,th.l{text-align:left}
tr.hardware td{background:#fff8e6;font-style:italic;color:#6b4e00}
.tag{font-size:11px;border:1px solid #c9a227;border-radius:3px;padding:0 4px;background:#fff3cd}
.grid{display:grid;grid-template-columns:repeat(auto-fill,minmax(420px,1fr));gap:12px}
figure{margin:0}figure img{max-width:100%;border:1px solid #eee}figcaption{font-size:12px;color:#555}
.warn{color:#a00}.meta{font-size:12px;color:#555}
"""


def _esc(v) -> str:
    return html.escape(str(v))


def _num(v, digits: int = 4) -> str:
    if v is None:
        return "<td>–</td>"
    return f'<td data-value="{float(v)!r}">{float(v):.{digits}f}</td>'


def figure_tag(name: str, rec_id: str | None, svg: bytes, caption: str) -> str:
    """A <figure> with the SVG inlined (base64) and its caption, tagged with figure name and recording."""
    b64 = base64.b64encode(svg).decode()
    rec = f' data-recording="{_esc(rec_id)}"' if rec_id else ""
    return (
        f'<figure data-figure="{_esc(name)}"{rec}><img alt="{_esc(caption)}" '
        f'src="data:image/svg+xml;base64,{b64}"><figcaption>{_esc(caption)}</figcaption></figure>'
    )


def rmse_table_html(runs: Sequence[RunData], tool: RigidTool) -> str:
    """The Table I style RMSE table (mm, deg) of every run, with the rigid tool and paper hardware rows."""
    head = (
        "<tr><th>#</th><th class='l'>recording</th><th class='l'>source</th><th class='l'>run</th>"
        "<th>trials</th><th>nodes</th>"
        + "".join(f"<th>{h}</th>" for _, h in COLS)
        + "<th>rigid tool Θ rms (°)</th><th>rigid tool reach</th></tr>"
    )
    body = []
    for i, r in enumerate(runs, 1):
        res = r.result
        rigid = rigid_tool_summary(tool, r.reference_mm) if r.reference_mm is not None and len(r.reference_mm) else None
        desc = f"{_esc(r.name)} · {_esc(r.kind)} · {_esc(r.loop)} loop"
        src = f"{_esc(r.mode or 'sim')} (this software)"
        if res:
            tab = res["table"]
            cells = "".join(_num(tab.get(k)) for k, _ in COLS)
            body.append(
                f'<tr class="measured" data-recording="{_esc(r.id)}"><td>{i}</td><td class="l">{_esc(r.id)}</td>'
                f'<td class="l">{src}</td><td class="l">{desc}</td><td>{res["n_trials"]}</td>'
                f"<td>{res['n_samples']}</td>{cells}"
                + (
                    _num(rigid["theta_rms_deg"], 2) + _num(rigid["reachable_fraction"], 3)
                    if rigid
                    else "<td>–</td>" * 2
                )
                + "</tr>"
            )
        else:
            body.append(
                f'<tr class="measured" data-recording="{_esc(r.id)}"><td>{i}</td><td class="l">{_esc(r.id)}</td>'
                f'<td class="l">{src}</td><td class="l">{desc}</td><td colspan="{4 + len(COLS)}" class="l">'
                "no tracking samples</td></tr>"
            )
        if r.hardware:
            hw = r.hardware
            cells = "".join(_num(hw.values.get(k)) for k, _ in COLS)
            body.append(
                f'<tr class="hardware" data-recording="{_esc(r.id)}"><td></td><td class="l"></td>'
                f'<td class="l"><span class="tag">{_esc(hw.source)}</span></td><td class="l">{_esc(r.name)}'
                f"</td><td>4</td><td>–</td>{cells}<td>–</td><td>–</td></tr>"
            )
    return f'<table id="rmse">{head}{"".join(body)}</table>'


def run_section(i: int, r: RunData, figures: list[str]) -> str:
    """One run's section: status flags (truncated, incomplete), metadata and its figures."""
    status = []
    if r.truncated:
        status.append('<span class="warn">TRUNCATED (the writer stopped mid-line: crash?)</span>')
    if not r.complete:
        status.append('<span class="warn">no end line</span>')
    end = r.end or {}
    info = (
        f"<p class='meta'>{r.n_ticks} ticks, {len(r.events)} events, ended: {_esc(end.get('status', '?'))} "
        f"({_esc(end.get('reason', ''))}); software {_esc(r.header.get('software'))}, "
        f"schema {_esc(r.header.get('schema'))} {' '.join(status)}</p>"
    )
    per_trial = ""
    if r.result and len(r.result["per_trial"]) > 1:
        rows = "".join(
            f"<tr><td>{k + 1}</td>" + "".join(_num(t.get(c)) for c, _ in COLS) + "</tr>"
            for k, t in enumerate(r.result["per_trial"])
        )
        per_trial = (
            f'<table class="per-trial"><tr><th>trial</th>{"".join(f"<th>{h}</th>" for _, h in COLS)}</tr>{rows}</table>'
        )
    suction = ""
    if r.has("suction_fraction_removed"):
        fr = r.col("suction_fraction_removed")
        im = r.col("suction_immersion_mm")
        suction = (
            f'<table class="suction"><tr><th>removed at end (%)</th><th>immersion median (mm)</th>'
            f"<th>pump-on ticks</th></tr><tr>{_num(100 * np.nanmax(fr), 1)}"
            f"{_num(float(np.nanmedian(im)) if np.isfinite(im).any() else None, 2)}"
            f"<td>{int(np.nansum(r.col('pump_on') > 0.5))}</td></tr></table>"
        )
    ev = [e for e in r.events if e.get("level") != "info" or e.get("kind") in ("run", "run_end", "trial")][:30]
    events = ""
    if ev:
        events = (
            "<details><summary>events</summary><table class='events'><tr><th>t (s)</th><th class='l'>level</th>"
            "<th class='l'>kind</th><th class='l'>message</th></tr>"
            + "".join(
                f"<tr><td>{float(e.get('t_s', 0)):.2f}</td><td class='l'>{_esc(e.get('level'))}</td>"
                f"<td class='l'>{_esc(e.get('kind'))}</td><td class='l'>{_esc(e.get('message'))}</td></tr>"
                for e in ev
            )
            + "</table></details>"
        )
    return (
        f'<section class="run" data-recording="{_esc(r.id)}"><h3>#{i} {_esc(r.label)}</h3>{info}{per_trial}'
        f'{suction}<div class="grid">{"".join(figures)}</div>{events}</section>'
    )


def page(
    title: str,
    runs: Sequence[RunData],
    tool: RigidTool,
    compare_figs: list[str],
    run_figs: list[list[str]],
    software: str,
) -> str:
    """The whole self-contained HTML page (styles inline, no external requests)."""
    stamp = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    compare = ""
    if len(runs) > 1:
        compare = f'<h2>Side by side</h2><div class="grid" id="compare">{"".join(compare_figs)}</div>'
    sections = "".join(run_section(i, r, f) for i, (r, f) in enumerate(zip(runs, run_figs, strict=False), 1))
    return f"""<!doctype html><html lang="en"><head><meta charset="utf-8"><title>{_esc(title)}</title>
<style>{CSS}</style></head><body>
<h1>{_esc(title)}</h1>
<p class="meta">{len(runs)} recording(s); generated {stamp} by vertip {_esc(software)}. RMSE as defined under the
paper's Table I (per axis, of |p_d − p|, and of Θ from vertical, over N trials of m nodes), recomputed from the
recorded ticks. Rows marked <span class="tag">hardware</span> are the paper's measurements on the authors'
robot, shown for reference; they were not produced by this software. The rigid-tool columns give a straight tool
through the same RCM on the same slide following the same reference (pivot cone {tool.max_tilt_rad * 57.29578:.0f}°,
see <code>vertip bench rigid</code>).</p>
<h2>Table I / II</h2>{rmse_table_html(runs, tool)}
{compare}
<h2>Recordings</h2>{sections}
</body></html>"""
