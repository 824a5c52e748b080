"""Reports people can read and share: `vertip report FILE... --html OUT [--png DIR] [--svg DIR]`.

Plotting library: matplotlib (object API, headless; PNG through Agg, SVG through its SVG
backend). The HTML page embeds every figure as an SVG data: URI, so the one file is the report.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from matplotlib.figure import Figure

from vertip.core.rigid import DEFAULT_MAX_TILT_DEG, RigidTool

from . import figures as F
from .data import RunData, load_run
from .html import figure_tag, page

__all__ = ["Report", "RunData", "build_report", "load_run"]


@dataclass
class Report:
    """A built report: the runs read, the self-contained HTML page, its figures and the files written."""

    runs: list[RunData]
    html: str
    figures: dict[str, Figure] = field(default_factory=dict)  # file stem -> figure
    written: list[Path] = field(default_factory=list)


def _run_figures(i: int, r: RunData, tool: RigidTool) -> list[tuple[str, Figure, str]]:
    out = []
    for name, fig, cap in (
        ("top_view", F.top_view(r), "measured tip over the reference, top view (trials overlaid)"),
        ("projection_3d", F.projection_3d(r), "3-D projection, RCM frame"),
        ("errors", F.errors_over_time(r, tool), "per-axis error and Θ over time; dashed: rigid tool"),
        ("suction", F.suction(r), "suction: field, removed fraction and immersion"),
    ):
        if fig is not None:
            out.append((name, fig, cap))
    return out


def build_report(
    paths: Sequence[Path],
    *,
    title: str = "Vertip report",
    max_tilt_deg: float = DEFAULT_MAX_TILT_DEG,
    html_out: Path | None = None,
    png_dir: Path | None = None,
    svg_dir: Path | None = None,
) -> Report:
    """Read the recordings at ``paths`` and build one HTML report (Table I RMSE per run beside a rigid
    tool limited to ``max_tilt_deg``, figures per run, comparisons when there are several); write
    it to ``html_out`` and the figures to ``png_dir``/``svg_dir`` when given."""
    from vertip.server.recording import software_version

    runs = [load_run(Path(p)) for p in paths]
    tool = RigidTool.like(max_tilt_deg=max_tilt_deg)
    figs: dict[str, Figure] = {}
    run_tags: list[list[str]] = []
    for i, r in enumerate(runs, 1):
        tags = []
        for name, run_fig, cap in _run_figures(i, r, tool):
            stem = f"{i:02d}-{Path(r.id).stem[:60]}-{name}"
            figs[stem] = run_fig
            tags.append(figure_tag(name, r.id, F.to_bytes(run_fig, "svg"), cap))
        run_tags.append(tags)
    compare_tags = []
    if len(runs) > 1:
        for name, fig, cap in (
            ("compare_rmse", F.compare_bars(runs), "RMSE per recording; hatched: paper hardware"),
            ("compare_error", F.compare_error_norm(runs), "|error| over run time, first trial each"),
        ):
            if fig is not None:
                figs[f"00-{name}"] = fig
                compare_tags.append(figure_tag(name, None, F.to_bytes(fig, "svg"), cap))
        for i, r in enumerate(runs, 1):  # the top views side by side
            fig = F.top_view(r)
            if fig is not None:
                compare_tags.append(figure_tag("compare_top_view", r.id, F.to_bytes(fig, "svg"), f"#{i} {r.label}"))
    rep = Report(runs=runs, html=page(title, runs, tool, compare_tags, run_tags, software_version()), figures=figs)
    if html_out is not None:
        Path(html_out).parent.mkdir(parents=True, exist_ok=True)
        Path(html_out).write_text(rep.html, encoding="utf-8")
        rep.written.append(Path(html_out))
    for d, fmt in ((png_dir, "png"), (svg_dir, "svg")):
        if d is None:
            continue
        Path(d).mkdir(parents=True, exist_ok=True)
        for stem, fig in figs.items():
            p = Path(d) / f"{stem}.{fmt}"
            p.write_bytes(F.to_bytes(fig, fmt))
            rep.written.append(p)
    return rep
