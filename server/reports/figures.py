"""The paper's kinds of figures from recordings, with matplotlib's object API (no pyplot, no GUI
backend: ``Figure.savefig`` renders headless with Agg for PNG and the SVG backend for SVG).

Every function returns a ``matplotlib.figure.Figure`` or None when the recording has nothing to
draw for it. Positions are in the RCM frame (mm, +z toward the work surface, so plots of z
are inverted to read "down is down")."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from vertip.core.rigid import RigidTool, rigid_ik

from .data import RunData

TRIAL_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
REF_STYLE = {"color": "0.35", "lw": 1.2, "ls": "--"}


def to_bytes(fig: Figure, fmt: str) -> bytes:
    """The figure rendered headless as ``fmt`` (``png`` or ``svg``) bytes."""
    buf = io.BytesIO()
    fig.savefig(
        buf,
        format=fmt,
        dpi=110 if fmt == "png" else None,
        bbox_inches="tight",
        metadata={"Date": None} if fmt == "svg" else None,
    )
    return buf.getvalue()


def _xyz(run: RunData, prefix: str) -> np.ndarray:
    return np.column_stack([run.col(f"{prefix}_{a}_mm") for a in "xyz"])


def _by_trial(run: RunData):
    """(trial, mask) over the Table I samples, in trial order."""
    s = run.samples()
    tr = run.col("trial")
    for k in run.trials():
        yield k, s & (tr == k)


def _ref(run: RunData) -> np.ndarray | None:
    if run.reference_mm is not None and len(run.reference_mm) > 1:
        return run.reference_mm
    des = _xyz(run, "des")
    ok = np.all(np.isfinite(des), axis=1)
    return des[ok] if ok.sum() > 1 else None


def top_view(run: RunData, ax: Any = None) -> Figure | None:
    """Measured tip path over the reference, seen from the RCM (x-y), trials overlaid."""
    ref, tip = _ref(run), _xyz(run, "tip")
    if ref is None or not run.trials():
        return None
    fig = None
    if ax is None:
        fig = Figure(figsize=(4.6, 4.4))
        ax = fig.add_subplot()
    ax.plot(ref[:, 0], ref[:, 1], label="reference", **REF_STYLE)
    for i, (k, m) in enumerate(_by_trial(run)):
        ax.plot(tip[m, 0], tip[m, 1], color=TRIAL_COLOURS[i % len(TRIAL_COLOURS)], lw=1.0, label=f"trial {k}")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_title(f"{run.name}: top view", fontsize=10)
    ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    return fig


def projection_3d(run: RunData) -> Figure | None:
    """3-D projection of the reference and the measured tip (RCM frame, z down)."""
    ref, tip = _ref(run), _xyz(run, "tip")
    if ref is None or not run.trials():
        return None
    fig = Figure(figsize=(5.0, 4.4))
    ax = fig.add_subplot(projection="3d")
    ax.plot(ref[:, 0], ref[:, 1], ref[:, 2], label="reference", **REF_STYLE)
    for i, (k, m) in enumerate(_by_trial(run)):
        ax.plot(
            tip[m, 0], tip[m, 1], tip[m, 2], color=TRIAL_COLOURS[i % len(TRIAL_COLOURS)], lw=1.0, label=f"trial {k}"
        )
    zs = np.concatenate([ref[:, 2], tip[run.samples(), 2]])
    zs = zs[np.isfinite(zs)]
    ax.set_zlim(zs.max() + 5.0, zs.min() - 5.0)  # +z points at the surface: draw it downward
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("y (mm)")
    ax.set_zlabel("z (mm)")
    ax.set_title(f"{run.name}: 3-D (RCM frame)", fontsize=10)
    ax.legend(fontsize=7)
    return fig


def rigid_theta_deg(run: RunData, tool: RigidTool) -> np.ndarray:
    """Tip angle from vertical a rigid tool through the same RCM would have on each tick's reference."""
    des = _xyz(run, "des")
    out = np.full(len(des), np.nan)
    ok = np.all(np.isfinite(des), axis=1)
    if ok.any():
        out[ok] = rigid_ik(tool, des[ok]).tip_angle_deg
    return out


def errors_over_time(run: RunData, tool: RigidTool | None = None) -> Figure | None:
    """Per-axis error and Θ over the run time, trials overlaid (the rigid tool's Θ dashed)."""
    if not run.trials():
        return None
    e = _xyz(run, "tip") - _xyz(run, "des")
    th, t = run.col("theta_deg"), run.col("run_t_s")
    th_rigid = rigid_theta_deg(run, tool) if tool is not None else None
    fig = Figure(figsize=(7.2, 6.2))
    axes = fig.subplots(4, 1, sharex=True)
    for i, (k, m) in enumerate(_by_trial(run)):
        c = TRIAL_COLOURS[i % len(TRIAL_COLOURS)]
        for a in range(3):
            axes[a].plot(t[m], e[m, a], color=c, lw=0.9, label=f"trial {k}" if a == 0 else None)
        axes[3].plot(t[m], th[m], color=c, lw=0.9)
        if th_rigid is not None and i == 0:
            axes[3].plot(t[m], th_rigid[m], color="k", lw=1.0, ls="--", label="rigid tool (same path)")
    for a, name in enumerate(("x", "y", "z")):
        axes[a].set_ylabel(f"e{name} (mm)")
        axes[a].axhline(0.0, color="0.6", lw=0.6)
        axes[a].grid(alpha=0.3)
    axes[3].set_ylabel("Θ (°)")
    axes[3].set_xlabel("run time (s)")
    axes[3].grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=4, loc="upper right")
    if th_rigid is not None:
        axes[3].legend(fontsize=7, loc="upper right")
    axes[0].set_title(f"{run.name}: tracking error and tip angle", fontsize=10)
    return fig


def suction(run: RunData) -> Figure | None:
    """Suction run: the field (planned path, tip path, where the pump ran), removed fraction and
    immersion over time."""
    if run.kind != "suction" and not run.has("suction_fraction_removed"):
        return None
    t = run.col("t_s") - np.nanmin(run.col("t_s"))
    fig = Figure(figsize=(9.6, 3.6))
    ax_f, ax_r, ax_i = fig.subplots(1, 3)
    ref, tip = _ref(run), _xyz(run, "tip")
    if ref is not None:
        ax_f.plot(ref[:, 0], ref[:, 1], label="planned path", **REF_STYLE)
    pump = run.col("pump_on") > 0.5
    ax_f.plot(tip[:, 0], tip[:, 1], color="0.7", lw=0.8, label="tip")
    ax_f.scatter(tip[pump, 0], tip[pump, 1], s=4, color="#b00020", label="tip, pump on")
    ax_f.set_aspect("equal", adjustable="datalim")
    ax_f.set_title("field: path and suction", fontsize=10)
    ax_f.set_xlabel("x (mm)")
    ax_f.set_ylabel("y (mm)")
    ax_f.legend(fontsize=7)
    for ax, col, lab, scale in (
        (ax_r, "suction_fraction_removed", "removed (%)", 100.0),
        (ax_i, "suction_immersion_mm", "immersion (mm)", 1.0),
    ):
        v = run.col(col) * scale
        ax.plot(t, v, color="#b00020", lw=1.0)
        if col == "suction_fraction_removed" and run.has("suction_fraction_in_band"):
            ax.plot(t, run.col("suction_fraction_in_band") * 100.0, color="#1f77b4", lw=0.9, label="in depth band (%)")
            ax.legend(fontsize=7)
        ax.set_xlabel("time (s)")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    ax_r.set_title("removed fraction", fontsize=10)
    ax_i.set_title("tip immersion", fontsize=10)
    fig.tight_layout()
    return fig


def compare_bars(runs: Sequence[RunData]) -> Figure | None:
    """RMSE |p| and Θ per recording, with the paper's hardware value (hatched) where there is one."""
    rows = [r for r in runs if r.result]
    if not rows:
        return None
    fig = Figure(figsize=(max(5.0, 1.4 * len(rows) + 2.5), 3.6))
    ax_p, ax_t = fig.subplots(1, 2)
    x = np.arange(len(rows))
    for ax, key, lab in ((ax_p, "norm_mm", "RMSE |p| (mm)"), (ax_t, "theta_deg", "RMSE Θ (°)")):
        ax.bar(x - 0.2, [r.result["table"][key] for r in rows if r.result], 0.4, color="#1f77b4", label="this software")
        hw = [r.hardware.values.get(key, np.nan) if r.hardware else np.nan for r in rows]
        ax.bar(x + 0.2, hw, 0.4, color="white", edgecolor="0.3", hatch="//", label="paper (hardware)")
        ax.set_xticks(x, [f"{i + 1}" for i in range(len(rows))])
        ax.set_xlabel("recording #")
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3, axis="y")
    ax_p.legend(fontsize=7)
    fig.tight_layout()
    return fig


def compare_error_norm(runs: Sequence[RunData]) -> Figure | None:
    """|p_d - p| over run time, every recording on one axis (first trial of each)."""
    rows = [r for r in runs if r.trials()]
    if len(rows) < 2:
        return None
    fig = Figure(figsize=(7.2, 3.0))
    ax = fig.add_subplot()
    for i, r in enumerate(rows):
        k, m = next(iter(_by_trial(r)))
        e = np.linalg.norm(_xyz(r, "tip") - _xyz(r, "des"), axis=1)
        ax.plot(
            r.col("run_t_s")[m], e[m], lw=1.0, color=TRIAL_COLOURS[i % len(TRIAL_COLOURS)], label=f"#{i + 1} {r.label}"
        )
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("|error| (mm)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig
