"""The simulated surgical field (pure): a tissue surface of uneven height with liquid on it.

Plane grid: cell (i, j) covers x in origin_x + [j, j+1) * cell_mm, y in origin_y + [i, i+1) *
cell_mm (RCM frame, mm). ``floor_mm`` is the tissue's elevation above the work plane toward
the robot (RCM z of the tissue = work_plane_z_mm - floor_mm; 0 = the deepest point), the
liquid height ``depth_mm`` sits on it, the surface at RCM z = work_plane_z_mm - floor - depth.

Each step:
- bleeding sources add their inflow (steady, or pulsatile q(t) = q (1 + a sin 2 pi f t)) in a
  small Gaussian around their point;
- liquid flows downhill: the flux between neighbouring cells is D0 * min(h_up, h_cap) times the
  surface-elevation difference over the cell size (a thin-film law), nothing flows out of a
  film thinner than ``film_mm`` (surface tension strands it); no flux leaves the grid;
- the nozzle draws the pump's flow when its opening is under the local surface (or within the
  meniscus above it), from the liquid around weighted by depth: within ``draw_mm`` immersed,
  within the opening's diameter of its centre when only touching (skimming). An opening at or
  below the highest tissue under it is sealed and draws nothing (scraping does not clear).
Volumes are conserved exactly: initial + inflow = held + removed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from vertip.core.errors import InvalidInputError

from .level import flow_mm3_s


@dataclass(frozen=True)
class Source:
    """A bleeding point: ``rate_ml_min`` mean inflow from ``start_s``; pulsatile if pulse_hz > 0."""

    x_mm: float
    y_mm: float
    rate_ml_min: float
    pulse_hz: float = 0.0
    pulse_amplitude: float = 0.0  # 0..1
    start_s: float = 0.0
    sigma_mm: float = 2.5

    def rate_mm3_s(self, t_s: float) -> float:
        """Inflow (mm^3/s) at time ``t_s`` (s): 0 before ``start_s``, the pulsatile rate never below 0."""
        if t_s < self.start_s or self.rate_ml_min <= 0:
            return 0.0
        q = flow_mm3_s(self.rate_ml_min)
        if self.pulse_hz > 0:
            q *= max(0.0, 1.0 + self.pulse_amplitude * math.sin(2 * math.pi * self.pulse_hz * (t_s - self.start_s)))
        return q


@dataclass(frozen=True)
class FieldParams:
    """Thin-film flow and nozzle-draw constants of the field model (mm, s; ``d0_mm_s`` in mm/s per mm of depth)."""

    d0_mm_s: float = 12.0  # spreading: D = d0 * min(h, h_cap) (mm^2/s)
    h_cap_mm: float = 3.0
    film_mm: float = 0.12  # liquid thinner than this does not flow
    meniscus_mm: float = 0.5  # the nozzle draws a film this far under its opening
    draw_mm: float = 8.0  # sigma of the nozzle's draw neighbourhood (a pool levels fast; films do not flow)
    max_substep_s: float = 0.006


@dataclass(frozen=True)
class FieldState:
    """The field at ``t_s`` (s): tissue floor and liquid depth grids (mm) on the RCM-frame (x, y) plane
    grid, with the volume ledger (mm^3) and the last tip immersion/clearance (mm)."""

    origin_mm: tuple[float, float]
    cell_mm: float
    floor_mm: np.ndarray  # (R, C)
    depth_mm: np.ndarray  # (R, C)
    sources: tuple[Source, ...] = ()
    params: FieldParams = FieldParams()
    t_s: float = 0.0
    initial_mm3: float = 0.0
    inflow_mm3: float = 0.0
    removed_mm3: float = 0.0
    last_immersion_mm: float = float("nan")  # tip depth under the local surface (-inf: no liquid)
    last_clearance_mm: float = float("nan")  # tip height above the tissue under it (< 0: contact)

    @property
    def volume_mm3(self) -> float:
        """Liquid held on the grid (mm^3)."""
        return float(self.depth_mm.sum() * self.cell_mm**2)

    @property
    def removed_fraction(self) -> float:
        """Removed over everything that was there or flowed in (ground truth, for grading)."""
        total = self.initial_mm3 + self.inflow_mm3
        return self.removed_mm3 / total if total > 0 else 1.0

    def cell_centres_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """(x of the C columns, y of the R rows) of the cell centres, RCM frame mm."""
        r, c = self.depth_mm.shape
        return (
            self.origin_mm[0] + (np.arange(c) + 0.5) * self.cell_mm,
            self.origin_mm[1] + (np.arange(r) + 0.5) * self.cell_mm,
        )

    def sample(self, grid: np.ndarray, xy_mm: Any) -> float:
        """Bilinear value of a cell grid at plane point (x, y)."""
        fx = (float(xy_mm[0]) - self.origin_mm[0]) / self.cell_mm - 0.5
        fy = (float(xy_mm[1]) - self.origin_mm[1]) / self.cell_mm - 0.5
        r, c = grid.shape
        j0, i0 = int(np.clip(math.floor(fx), 0, c - 2)), int(np.clip(math.floor(fy), 0, r - 2))
        ax, ay = float(np.clip(fx - j0, 0, 1)), float(np.clip(fy - i0, 0, 1))
        g = grid[i0 : i0 + 2, j0 : j0 + 2]
        return float((1 - ay) * ((1 - ax) * g[0, 0] + ax * g[0, 1]) + ay * ((1 - ax) * g[1, 0] + ax * g[1, 1]))


def make_field(
    floor_mm: np.ndarray,
    depth_mm: np.ndarray,
    *,
    origin_mm: tuple[float, float],
    cell_mm: float,
    sources: tuple[Source, ...] = (),
    params: FieldParams = FieldParams(),
) -> FieldState:
    """A FieldState at t = 0 with ``initial_mm3`` from the depth grid (mm; origin and cell in RCM mm).

    Raises InvalidInputError on mismatched or < 3x3 grids, non-finite values, negative depth or cell_mm <= 0."""
    floor = np.asarray(floor_mm, float)
    depth = np.asarray(depth_mm, float)
    if floor.ndim != 2 or floor.shape != depth.shape or min(floor.shape) < 3:
        raise InvalidInputError(f"floor and depth must be the same 2-D grid (>= 3x3), got {floor.shape}, {depth.shape}")
    if not (np.all(np.isfinite(floor)) and np.all(np.isfinite(depth)) and depth.min() >= 0):
        raise InvalidInputError("floor must be finite and depth finite and >= 0")
    if not (cell_mm > 0 and math.isfinite(cell_mm)):
        raise InvalidInputError(f"cell_mm must be > 0, got {cell_mm}")
    return FieldState(
        origin_mm=(float(origin_mm[0]), float(origin_mm[1])),
        cell_mm=float(cell_mm),
        floor_mm=floor,
        depth_mm=depth.copy(),
        sources=tuple(sources),
        params=params,
        initial_mm3=float(depth.sum() * cell_mm**2),
    )


def fill_basin(floor_mm: np.ndarray, seed_ij: tuple[int, int], volume_mm3: float, cell_mm: float) -> np.ndarray:
    """Depths of a level pool of ``volume_mm3`` in the basin around ``seed_ij`` (bisection on
    the level; the pool is the connected part under the level that holds the seed)."""
    import cv2

    floor = np.asarray(floor_mm, float)
    a = cell_mm**2

    def pool(level: float) -> np.ndarray:
        under = (floor < level).astype(np.uint8)
        _, lab = cv2.connectedComponents(under, connectivity=4)
        k = lab[seed_ij]
        return np.where(lab == k, np.maximum(0.0, level - floor), 0.0) if k > 0 else np.zeros_like(floor)

    lo, hi = float(floor[seed_ij]), float(floor.max()) + 50.0
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        if pool(mid).sum() * a > volume_mm3:
            hi = mid
        else:
            lo = mid
    return pool(0.5 * (lo + hi))


def _spread(depth: np.ndarray, floor: np.ndarray, dt: float, cell: float, p: FieldParams) -> np.ndarray:
    e = floor + depth
    mob = np.where(depth >= p.film_mm, p.d0_mm_s * np.minimum(depth, p.h_cap_mm), 0.0)
    # x faces: flux > 0 from column j to j + 1 (volume per unit width per second / cell -> depth rate)
    dex = e[:, :-1] - e[:, 1:]
    fx = np.where(dex > 0, mob[:, :-1], mob[:, 1:]) * dex / cell
    dey = e[:-1, :] - e[1:, :]
    fy = np.where(dey > 0, mob[:-1, :], mob[1:, :]) * dey / cell
    out = np.zeros_like(depth)
    out[:, :-1] += np.maximum(fx, 0)
    out[:, 1:] += np.maximum(-fx, 0)
    out[:-1, :] += np.maximum(fy, 0)
    out[1:, :] += np.maximum(-fy, 0)
    # never let a cell give more than it holds
    lim = np.where(out * dt / cell > depth, depth * cell / np.maximum(out * dt, 1e-30), 1.0)
    fx = np.where(fx > 0, fx * lim[:, :-1], fx * lim[:, 1:])
    fy = np.where(fy > 0, fy * lim[:-1, :], fy * lim[1:, :])
    d = depth.copy()
    k = dt / cell
    d[:, :-1] -= fx * k
    d[:, 1:] += fx * k
    d[:-1, :] -= fy * k
    d[1:, :] += fy * k
    return np.asarray(np.maximum(d, 0.0))


def step_field(
    field: FieldState,
    *,
    dt_s: float,
    tip_mm: np.ndarray | None = None,
    pump_on: bool = False,
    flow_ml_min: float = 80.0,
    footprint_mm: float = 3.6,
    work_plane_z_mm: float = 0.0,
) -> FieldState:
    """Advance the field by ``dt_s`` with the tip at ``tip_mm`` (RCM x, y, z) and the pump as given."""
    if not (dt_s > 0 and math.isfinite(dt_s)):
        raise InvalidInputError(f"dt_s must be > 0, got {dt_s}")
    p, cell = field.params, field.cell_mm
    a = cell * cell
    depth = field.depth_mm
    stable_s = 0.2 * cell * cell / (p.d0_mm_s * p.h_cap_mm)  # explicit 2-D diffusion: D dt / dx^2 <= 1/4
    n_sub = max(1, int(math.ceil(dt_s / min(p.max_substep_s, stable_s))))
    h = dt_s / n_sub
    xs, ys = field.cell_centres_mm()
    inflow = 0.0
    kernels = []
    for src in field.sources:
        g = np.exp(-0.5 * (((xs[None, :] - src.x_mm) ** 2 + (ys[:, None] - src.y_mm) ** 2) / src.sigma_mm**2))
        kernels.append(g / (a * g.sum()))
    # Only the wet part (and the sources' spots) needs work: crop to it with a margin of dry cells.
    active = depth > 0
    for g in kernels:
        active |= g > 1e-3 * g.max()
    rows, cols = np.flatnonzero(active.any(axis=1)), np.flatnonzero(active.any(axis=0))
    depth = depth.copy()
    if len(rows):
        pad = 3
        i0, i1 = max(0, rows[0] - pad), min(depth.shape[0], rows[-1] + pad + 1)
        j0, j1 = max(0, cols[0] - pad), min(depth.shape[1], cols[-1] + pad + 1)
        sub, floor = depth[i0:i1, j0:j1], field.floor_mm[i0:i1, j0:j1]
        ks = [g[i0:i1, j0:j1] for g in kernels]
        for s in range(n_sub):
            t = field.t_s + s * h
            for src, g in zip(field.sources, ks, strict=False):
                q = src.rate_mm3_s(t) * h
                if q > 0:
                    sub = sub + g * q
                    inflow += q
            sub = _spread(sub, floor, h, cell, p)
        depth[i0:i1, j0:j1] = sub
    immersion, clearance, removed = -math.inf, math.nan, 0.0
    if tip_mm is not None:
        tip = np.asarray(tip_mm, float).reshape(3)
        if not np.all(np.isfinite(tip)):
            raise InvalidInputError("tip position must be finite")
        d2 = (xs[None, :] - tip[0]) ** 2 + (ys[:, None] - tip[1]) ** 2
        foot = d2 <= (0.5 * footprint_mm) ** 2
        if not foot.any():
            foot = d2 <= d2.min() + 1e-9
        tissue_z = work_plane_z_mm - float(field.floor_mm[foot].max())  # the highest tissue under the opening
        clearance = tissue_z - float(tip[2])
        wet = foot & (depth > 1e-4)
        touch = -math.inf  # the liquid nearest the opening decides whether it draws
        if wet.any():
            surf = field.floor_mm[wet] + depth[wet]
            immersion = float(tip[2] - (work_plane_z_mm - float(surf.mean())))
            touch = float(tip[2] - (work_plane_z_mm - float(surf.max())))
        # an opening at or under the tissue is sealed by it: it draws tissue, not blood
        if pump_on and touch > -p.meniscus_mm and clearance > 0.0:
            # immersed, the pool around flows to the opening; only its meniscus touching (the opening
            # above the surface), it skims the liquid within its own diameter (with air), no further
            near = np.exp(-0.5 * d2 / p.draw_mm**2) if immersion > 0 else (d2 <= footprint_mm**2).astype(float)
            w = near * depth
            total = float(w.sum())
            take = min(flow_mm3_s(flow_ml_min) * dt_s, float(depth[w > 1e-12 * max(total, 1e-30)].sum()) * a)
            if total > 0 and take > 0:
                share = np.minimum(depth, w * (take / a) / total)
                depth = depth - share
                removed = float(share.sum() * a)
    return replace(
        field,
        depth_mm=depth,
        t_s=field.t_s + dt_s,
        inflow_mm3=field.inflow_mm3 + inflow,
        removed_mm3=field.removed_mm3 + removed,
        last_immersion_mm=immersion,
        last_clearance_mm=clearance,
    )


def highest_tissue_mm(
    floor_mm: np.ndarray, origin_mm: tuple[float, float], cell_mm: float, xy_mm: np.ndarray, footprint_mm: float
) -> np.ndarray:
    """The highest tissue elevation (mm above the work plane) under an opening of ``footprint_mm``
    centred at each plane point of ``xy_mm`` (N, 2), the cells as ``step_field`` counts them (the
    nearest cell when none is within the footprint; points off the grid see its edge)."""
    floor = np.asarray(floor_mm, float)
    xy = np.asarray(xy_mm, float).reshape(-1, 2)
    r, c = floor.shape
    half = 0.5 * footprint_mm
    n = int(math.ceil(half / cell_mm)) + 1
    out = np.empty(len(xy))
    for k, (x, y) in enumerate(xy):
        jc = int(np.clip(math.floor((x - origin_mm[0]) / cell_mm), 0, c - 1))
        ic = int(np.clip(math.floor((y - origin_mm[1]) / cell_mm), 0, r - 1))
        i0, i1, j0, j1 = max(0, ic - n), min(r, ic + n + 1), max(0, jc - n), min(c, jc + n + 1)
        xs = origin_mm[0] + (np.arange(j0, j1) + 0.5) * cell_mm
        ys = origin_mm[1] + (np.arange(i0, i1) + 0.5) * cell_mm
        d2 = (xs[None, :] - x) ** 2 + (ys[:, None] - y) ** 2
        m = d2 <= half * half
        win = floor[i0:i1, j0:j1]
        out[k] = float(win[m].max()) if m.any() else float(win.flat[int(np.argmin(d2))])
    return out
