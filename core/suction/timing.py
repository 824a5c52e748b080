"""Timing and level-following z along a planned path, with lift-travel-dip hops between pools."""

from __future__ import annotations

import numpy as np

from . import level


def time_path(
    xy_mm: np.ndarray,
    piece: np.ndarray,
    piece_area_mm2: dict[int, float],
    *,
    speed_mm_s: float,
    work_plane_z_mm: float,
    initial_height_mm: float,
    flow_ml_min: float,
    depth_mm: float,
    floor_margin_mm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(xy, piece, t_s, tip_z) with transit hops expanded.

    Inside a pool the tip moves at ``speed_mm_s`` horizontally and its z follows
    ``level.tip_depth_setpoint`` with the clock of that pool (started when the tip dips in) and
    that pool's area. Before a hop (piece == -1 at the landing point) two points are inserted:
    lift above the next pool's assumed surface by ``depth_mm`` over the old point, travel there
    over the landing point, dip in, then the landing point again (zero duration) where the pump
    starts. ``piece`` -1 marks the segment arriving at a point as transit: pump off.
    """
    xy = np.asarray(xy_mm, float)
    n = len(xy)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1) if n > 1 else np.zeros(0)
    t_xy = np.concatenate([[0.0], np.cumsum(seg) / speed_mm_s])
    owner = piece.copy()
    landing = np.flatnonzero(piece < 0)
    owner[landing] = piece[np.minimum(landing + 1, n - 1)]
    tip_z = np.empty(n)
    for p in np.unique(owner):
        idx = np.flatnonzero(owner == p)
        rate = level.surface_fall_rate_mm_s(piece_area_mm2.get(int(p), 1.0), flow_ml_min)
        elapsed = t_xy[idx] - t_xy[idx[0]]
        h = np.maximum(0.0, initial_height_mm - rate * elapsed)
        tip_z[idx] = np.minimum(work_plane_z_mm - h + depth_mm, work_plane_z_mm - floor_margin_mm)
    z_lift = work_plane_z_mm - initial_height_mm - depth_mm
    hops = set(landing.tolist())
    out_xy, out_piece, out_z, out_dt = [], [], [], []
    for i in range(n):
        if i in hops:
            # lift, travel, dip with the pump off; the pump starts at the duplicated landing point
            out_xy += [xy[i - 1], xy[i], xy[i], xy[i]]
            out_piece += [-1, -1, -1, owner[i]]
            out_z += [z_lift, z_lift, tip_z[i], tip_z[i]]
            out_dt += [
                abs(tip_z[i - 1] - z_lift) / speed_mm_s,
                seg[i - 1] / speed_mm_s,
                abs(tip_z[i] - z_lift) / speed_mm_s,
                0.0,
            ]
        else:
            out_xy.append(xy[i])
            out_piece.append(piece[i])
            out_z.append(tip_z[i])
            out_dt.append(seg[i - 1] / speed_mm_s if i > 0 else 0.0)
    return (np.array(out_xy), np.array(out_piece, int), np.cumsum(out_dt), np.array(out_z))
