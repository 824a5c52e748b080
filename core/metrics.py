"""Tracking metrics in the layout of the paper's Tables I and II."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from numpy.typing import ArrayLike

from .errors import InvalidInputError

# Hardware results reported by the paper (RCM frame, N = 4 trials). Marked as hardware wherever shown.
PAPER_TABLE_I = {
    "oval": {"x_mm": 2.1100, "y_mm": 4.1322, "z_mm": 1.0510, "norm_mm": 4.7573, "theta_deg": 4.7722},
    "square": {"x_mm": 2.0456, "y_mm": 3.0892, "z_mm": 0.7800, "norm_mm": 3.7863, "theta_deg": 6.0377},
    "eight": {"x_mm": 1.5961, "y_mm": 2.3500, "z_mm": 1.2732, "norm_mm": 3.1130, "theta_deg": 3.7295},
    "heart": {"x_mm": 2.9796, "y_mm": 2.4125, "z_mm": 1.0374, "norm_mm": 3.9717, "theta_deg": 3.6361},
    "polytechnic": {"x_mm": 4.4080, "y_mm": 4.7208, "z_mm": 1.2079, "norm_mm": 6.5708, "theta_deg": 3.2493},
}
# Seven-point star at three total durations; finish_s is the paper's mean actual finishing time.
PAPER_TABLE_II = {
    22.45: {"x_mm": 2.9793, "y_mm": 2.3642, "z_mm": 1.0480, "theta_deg": 3.0382, "finish_s": 20.85},
    14.95: {"x_mm": 4.0386, "y_mm": 3.3302, "z_mm": 1.0107, "theta_deg": 3.6672, "finish_s": 13.71},
    11.25: {"x_mm": 4.6668, "y_mm": 4.0376, "z_mm": 1.0091, "theta_deg": 3.4044, "finish_s": 10.20},
}


def percentile(values: Iterable[float] | np.ndarray, q: float, ndigits: int | None = None) -> float | None:
    """The q-th percentile of ``values`` (an array, or any iterable of numbers: a deque another
    thread appends to is copied with list() first, which is atomic), or None when empty."""
    a = np.asarray(values if isinstance(values, np.ndarray) else list(values), float)
    if a.size == 0:
        return None
    v = float(np.percentile(a, q))
    return v if ndigits is None else round(v, ndigits)


def _rmse_over_trials(sq: np.ndarray) -> float:
    """sqrt( 1/N sum_trials ( sum_nodes sq / m ) ), the formula under Table I."""
    return float(np.sqrt(np.mean(np.mean(sq, axis=-1))))


def rmse_table(
    desired_mm: ArrayLike, measured_mm: ArrayLike, theta_deg: ArrayLike, theta_desired_deg: ArrayLike = 0.0
) -> dict[str, float]:
    """RMSE per axis, of the position error norm, and of Θ over N trials of m nodes.

    desired_mm, measured_mm: (N, m, 3) or (m, 3); theta_deg: (N, m) or (m,).
    ``norm_mm`` is the RMSE of ||p_d - p_c||_2, equal to sqrt(x^2 + y^2 + z^2) of the axis RMSEs.
    """
    d = np.asarray(desired_mm, dtype=float)
    c = np.asarray(measured_mm, dtype=float)
    th = np.asarray(theta_deg, dtype=float)
    if d.ndim == 2:
        d, c, th = d[None], c[None], th[None]
    if d.shape != c.shape or d.ndim != 3 or d.shape[-1] != 3:
        raise InvalidInputError(f"desired and measured must both be (N, m, 3), got {d.shape} and {c.shape}")
    if th.shape != d.shape[:2]:
        raise InvalidInputError(f"theta_deg must be (N, m) = {d.shape[:2]}, got {th.shape}")
    if not (np.all(np.isfinite(d)) and np.all(np.isfinite(c)) and np.all(np.isfinite(th))):
        raise InvalidInputError("metrics input contains NaN or infinity")
    e = d - c
    out = {axis: _rmse_over_trials(e[..., i] ** 2) for i, axis in enumerate(("x_mm", "y_mm", "z_mm"))}
    out["norm_mm"] = _rmse_over_trials(np.sum(e**2, axis=-1))
    out["theta_deg"] = _rmse_over_trials((th - theta_desired_deg) ** 2)
    out["trials"] = int(d.shape[0])
    out["nodes"] = int(d.shape[1])
    return out


def format_table(rows: dict[str, dict[str, float]], *, title: str = "RMSE") -> str:
    """Plain-text table in the layout of Table I (one row per trajectory)."""
    head = f"{title:<16}{'X (mm)':>10}{'Y (mm)':>10}{'Z (mm)':>10}{'|p| (mm)':>10}{'Θ (°)':>10}"
    lines = [head]
    for name, r in rows.items():
        lines.append(
            f"{name:<16}"
            + "".join(f"{r.get(k, float('nan')):>10.4f}" for k in ("x_mm", "y_mm", "z_mm", "norm_mm", "theta_deg"))
        )
    return "\n".join(lines)
