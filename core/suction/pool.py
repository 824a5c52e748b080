"""A liquid pool the simulator can step (pure): a height field over the pool's outline on the
work plane, drained by the suction tip and levelled by relaxation; plus a top-view renderer.

Plane grid: cell (i, j) covers x in origin_x + [j, j+1) * cell_mm, y in origin_y + [i, i+1) * cell_mm
(RCM frame, mm). Tissue (the floor) is at ``work_plane_z_mm + 0`` minus ``floor_mm`` (a raised
floor has smaller z); liquid of height d sits on it, its surface at z = plane - floor - d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .homography import PlaneHomography, apply_h
from .level import flow_mm3_s


@dataclass(frozen=True)
class PoolState:
    """The pool grid at ``t_s`` (s): basin, labels, floor and depth (mm) on the RCM-frame (x, y) plane,
    with removed volume (mm^3) and immersion timers (s)."""

    origin_mm: tuple[float, float]
    cell_mm: float
    basin: np.ndarray  # (R, C) bool: where liquid may be
    labels: np.ndarray  # (R, C) int: connected pool index, 0 outside
    floor_mm: np.ndarray  # (R, C) floor elevation above the work plane (toward the robot)
    depth_mm: np.ndarray  # (R, C) liquid height above the floor
    initial_volume_mm3: float
    t_s: float = 0.0
    removed_mm3: float = 0.0
    time_immersed_s: float = 0.0
    time_in_band_s: float = 0.0
    time_band_possible_s: float = 0.0
    last_immersion_mm: float = float("nan")
    pieces: tuple[np.ndarray, ...] = ()  # flat cell indices of each connected pool
    unsettled: frozenset[int] = frozenset()  # pools not yet at their level surface (to relax)

    @property
    def volume_mm3(self) -> float:
        """Liquid left on the grid (mm^3)."""
        return float(self.depth_mm.sum() * self.cell_mm**2)

    @property
    def fraction_removed(self) -> float:
        """1 - volume over the initial volume (1.0 when there was none)."""
        return 1.0 - self.volume_mm3 / self.initial_volume_mm3 if self.initial_volume_mm3 > 0 else 1.0

    @property
    def fraction_in_band(self) -> float:
        """Time in the target depth band over the time the band was achievable (liquid deep enough)."""
        return self.time_in_band_s / self.time_band_possible_s if self.time_band_possible_s > 0 else float("nan")

    @property
    def fraction_immersed(self) -> float:
        """Time with the tip under the surface over the elapsed time (NaN at t = 0)."""
        return self.time_immersed_s / self.t_s if self.t_s > 0 else float("nan")

    def cell_of(self, xy_mm: np.ndarray) -> tuple[int, int] | None:
        """Grid (row, col) of the cell holding RCM-frame point ``xy_mm`` (mm), or None off the grid."""
        j = int(math.floor((xy_mm[0] - self.origin_mm[0]) / self.cell_mm))
        i = int(math.floor((xy_mm[1] - self.origin_mm[1]) / self.cell_mm))
        r, c = self.basin.shape
        return (i, j) if 0 <= i < r and 0 <= j < c else None


def make_pool(
    basin: np.ndarray,
    *,
    origin_mm: tuple[float, float],
    cell_mm: float,
    initial_height_mm: float,
    floor_mm: np.ndarray | None = None,
) -> PoolState:
    """Liquid filling ``basin`` up to ``initial_height_mm`` above its lowest floor point."""
    b = np.asarray(basin, bool)
    if b.ndim != 2 or not b.any():
        raise InvalidInputError("pool basin must be a non-empty 2-D bool grid")
    if not (cell_mm > 0 and initial_height_mm > 0):
        raise InvalidInputError(f"cell_mm and initial_height_mm must be > 0, got {cell_mm}, {initial_height_mm}")
    floor = np.zeros(b.shape) if floor_mm is None else np.asarray(floor_mm, float)
    if floor.shape != b.shape or not np.all(np.isfinite(floor)):
        raise InvalidInputError("floor_mm must be finite with the basin's shape")
    n, lab = cv2.connectedComponents(b.astype(np.uint8), connectivity=4)
    depth = np.zeros(b.shape)
    for k in range(1, n):
        m = lab == k
        level = floor[m].min() + initial_height_mm
        depth[m] = np.maximum(0.0, level - floor[m])
    pieces = tuple(np.flatnonzero(lab.ravel() == k) for k in range(1, n))
    return PoolState(
        origin_mm=(float(origin_mm[0]), float(origin_mm[1])),
        cell_mm=float(cell_mm),
        basin=b,
        labels=lab,
        floor_mm=floor,
        depth_mm=depth,
        initial_volume_mm3=float(depth.sum() * cell_mm**2),
        pieces=pieces,
    )


def pool_from_image_mask(
    mask: np.ndarray,
    homography: PlaneHomography,
    *,
    cell_mm: float = 0.5,
    initial_height_mm: float = 3.0,
    basin_mm: float = 0.0,
) -> PoolState:
    """Pool under an image-space mask. ``basin_mm`` > 0 raises the floor toward the rim (a bowl),
    so the pool visibly shrinks as it drains."""
    m = np.asarray(mask, bool)
    ys, xs = np.nonzero(m)
    if len(xs) == 0:
        raise InvalidInputError("pool mask is empty")
    corners = np.array(
        [
            [xs.min() - 1, ys.min() - 1],
            [xs.max() + 1, ys.min() - 1],
            [xs.max() + 1, ys.max() + 1],
            [xs.min() - 1, ys.max() + 1],
        ],
        float,
    )
    q = homography.to_plane(corners)
    lo, hi = q.min(axis=0) - 2 * cell_mm, q.max(axis=0) + 2 * cell_mm
    c, r = int(math.ceil((hi[0] - lo[0]) / cell_mm)), int(math.ceil((hi[1] - lo[1]) / cell_mm))
    to_grid = np.array([[1 / cell_mm, 0, -lo[0] / cell_mm - 0.5], [0, 1 / cell_mm, -lo[1] / cell_mm - 0.5], [0, 0, 1]])
    basin = cv2.warpPerspective(m.astype(np.uint8), to_grid @ homography.H, (c, r), flags=cv2.INTER_NEAREST) > 0
    floor = None
    if basin_mm > 0:
        d = cv2.distanceTransform(basin.astype(np.uint8), cv2.DIST_L2, 5) * cell_mm
        floor = basin_mm * (1.0 - np.clip(d / max(float(d.max()), 1e-9), 0, 1))
    return make_pool(
        basin, origin_mm=(lo[0], lo[1]), cell_mm=cell_mm, initial_height_mm=initial_height_mm, floor_mm=floor
    )


def _equilibrium(floor: np.ndarray, volume: float, area_cell: float) -> np.ndarray:
    """Depths of a level surface holding ``volume`` over ``floor`` (bisection on the level)."""
    if volume <= 0:
        return np.zeros_like(floor)
    lo, hi = floor.min(), floor.max() + volume / (area_cell * floor.size) + 1e-9
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if np.maximum(0.0, mid - floor).sum() * area_cell > volume:
            hi = mid
        else:
            lo = mid
    d = np.maximum(0.0, 0.5 * (lo + hi) - floor)
    s = d.sum() * area_cell
    return np.asarray(d * (volume / s) if s > 0 else d)


def step_pool(
    pool: PoolState,
    *,
    tip_mm: np.ndarray,
    dt_s: float,
    work_plane_z_mm: float,
    flow_ml_min: float = 80.0,
    footprint_mm: float = 3.6,
    suction_on: bool = True,
    band_mm: tuple[float, float] = (0.25, 2.0),
    floor_margin_mm: float = 0.5,
    meniscus_mm: float = 0.5,
    relax_tau_s: float = 0.05,
    draw_mm: float | None = None,
) -> PoolState:
    """Advance the pool by ``dt_s`` with the tip at ``tip_mm`` (RCM x, y, z) and return the new state.

    The tip draws Q when its opening is under the mean wet surface in its footprint (or within
    ``meniscus_mm`` above it: surface tension feeds a thin film); the liquid comes from a
    Gaussian neighbourhood of sigma ``draw_mm`` (default: twice the footprint diameter) weighted by depth,
    so thin films far from the tip stay until the tip sweeps over them. Each pool relaxes
    toward its level surface with time constant ``relax_tau_s``. Band statistics count time with
    immersion in ``band_mm`` over time when the local liquid was deep enough for that band
    (height >= floor_margin + band low).
    """
    tip = np.asarray(tip_mm, float).reshape(3)
    if not np.all(np.isfinite(tip)):
        raise InvalidInputError("tip position must be finite")
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise InvalidInputError(f"dt_s must be > 0, got {dt_s}")
    depth = pool.depth_mm.copy()
    a = pool.cell_mm**2
    r, c = depth.shape
    # Window around the tip: footprint (the opening) and the draw kernel (liquid flowing in).
    sigma = draw_mm if draw_mm is not None else 2.0 * footprint_mm
    reach = 3.0 * sigma + footprint_mm
    j0 = int(np.floor((tip[0] - reach - pool.origin_mm[0]) / pool.cell_mm))
    i0 = int(np.floor((tip[1] - reach - pool.origin_mm[1]) / pool.cell_mm))
    n = int(np.ceil(2 * reach / pool.cell_mm)) + 1
    ia, ib, ja, jb = max(0, i0), min(r, i0 + n), max(0, j0), min(c, j0 + n)
    immersion, local_h = -math.inf, 0.0
    removed = 0.0
    touched = set(pool.unsettled)
    if ia < ib and ja < jb:
        yy = pool.origin_mm[1] + (np.arange(ia, ib) + 0.5) * pool.cell_mm - tip[1]
        xx = pool.origin_mm[0] + (np.arange(ja, jb) + 0.5) * pool.cell_mm - tip[0]
        d2 = xx[None, :] ** 2 + yy[:, None] ** 2
        win = depth[ia:ib, ja:jb]
        wet_foot = (d2 <= (footprint_mm / 2) ** 2) & (win > 1e-6)
        if wet_foot.any():
            # The opening spans the footprint: compare it with the mean wet surface there.
            local_h = float(win[wet_foot].mean())
            surface_z = work_plane_z_mm - float((pool.floor_mm[ia:ib, ja:jb][wet_foot] + win[wet_foot]).mean())
            immersion = float(tip[2] - surface_z)
        if suction_on and immersion > -meniscus_mm:
            # Only the pool the opening is in feeds it (not a neighbouring puddle).
            labs = pool.labels[ia:ib, ja:jb]
            mine = np.bincount(labs[wet_foot], weights=win[wet_foot]).argmax()
            w = np.exp(-0.5 * d2 / sigma**2) * win * (labs == mine)
            total = float(w.sum())
            avail = float(win[w > 0].sum()) * a
            take = min(flow_mm3_s(flow_ml_min) * dt_s, avail)
            if total > 0 and take > 0:
                # Remove proportionally to kernel x depth, never more than a cell holds.
                share = np.minimum(win, w * (take / a) / total)
                win -= share
                removed = float(share.sum() * a)
                touched.add(int(mine) - 1)
    depth[ia:ib, ja:jb] = win if ia < ib and ja < jb else depth[ia:ib, ja:jb]
    alpha = 1.0 - math.exp(-dt_s / relax_tau_s) if relax_tau_s > 0 else 1.0
    flat, floor = depth.ravel(), pool.floor_mm.ravel()
    unsettled = set()
    for k in touched:  # only pools that were drained or are still levelling need work
        idx = pool.pieces[k]
        f = floor[idx]
        d = flat[idx]
        vol = float(d.sum() * a)
        if f.max() - f.min() < 1e-9:  # flat floor: the level surface is a uniform depth
            eq = np.full(len(idx), vol / (a * len(idx)))
        else:
            eq = _equilibrium(f, vol, a)
        new_d = np.maximum(d + alpha * (eq - d), 0.0)
        flat[idx] = new_d
        if np.abs(eq - new_d).max() > 1e-7:
            unsettled.add(k)
    depth = flat.reshape(depth.shape)
    possible = suction_on and local_h >= floor_margin_mm + band_mm[0]
    in_band = possible and band_mm[0] <= immersion <= band_mm[1]
    return replace(
        pool,
        depth_mm=depth,
        t_s=pool.t_s + dt_s,
        removed_mm3=pool.removed_mm3 + removed,
        time_immersed_s=pool.time_immersed_s + (dt_s if immersion > 0 else 0.0),
        time_in_band_s=pool.time_in_band_s + (dt_s if in_band else 0.0),
        time_band_possible_s=pool.time_band_possible_s + (dt_s if possible else 0.0),
        last_immersion_mm=immersion,
        unsettled=frozenset(unsettled),
    )


def render_top_view(
    pool: PoolState,
    homography: PlaneHomography,
    size: tuple[int, int] = (640, 480),
    *,
    background: np.ndarray | None = None,
    seed: int = 0,
    tip_mm: np.ndarray | None = None,
    tip_diameter_mm: float = 9.0,
) -> np.ndarray:
    """Monocular top view (H, W, 3) uint8 RGB of the work surface with the pool as it is now.

    ``background``: a tissue image of ``size`` to reuse (default: generated from ``seed``).
    ``tip_mm``: draw the instrument tip (a grey disk) at this RCM position.
    """
    w, h = int(size[0]), int(size[1])
    if background is None:
        from .scenes import tissue_background

        background = tissue_background(seed, (w, h))
    if background.shape != (h, w, 3):
        raise InvalidInputError(f"background must be {(h, w, 3)}, got {background.shape}")
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    xy = apply_h(homography.H, np.column_stack([uu.ravel(), vv.ravel()]))
    # Bilinear lookup of the height field (cell centres at +0.5) so pool edges are smooth.
    mx = ((xy[:, 0] - pool.origin_mm[0]) / pool.cell_mm - 0.5).reshape(h, w).astype(np.float32)
    my = ((xy[:, 1] - pool.origin_mm[1]) / pool.cell_mm - 0.5).reshape(h, w).astype(np.float32)
    d = cv2.remap(
        pool.depth_mm.astype(np.float32), mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0
    ).astype(float)
    alpha = (1.0 - np.exp(-d / 0.35))[:, :, None]
    blood = np.array([125.0, 14.0, 18.0]) * (1.0 - 0.3 * np.clip(d / 4.0, 0, 1))[:, :, None]
    img = background.astype(float) * (1 - alpha) + blood * alpha
    if tip_mm is not None:
        ((pu, pv),) = homography.to_image(np.asarray(tip_mm, float).reshape(1, 3)[:, :2])
        rad = tip_diameter_mm / 2 / float(homography.mm_per_px(np.array([[pu, pv]]))[0])
        if np.isfinite(pu) and np.isfinite(pv):
            out = np.clip(img, 0, 255).astype(np.uint8)
            cv2.circle(out, (int(round(pu)), int(round(pv))), max(1, int(round(rad))), (170, 170, 175), -1, cv2.LINE_AA)
            cv2.circle(
                out, (int(round(pu)), int(round(pv))), max(1, int(round(rad * 0.4))), (40, 30, 30), -1, cv2.LINE_AA
            )
            return np.asarray(out)
    return np.asarray(np.clip(img, 0, 255).astype(np.uint8))
