"""The level of the pool live suction drains (live.py), from the measured blood and a tissue map."""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy import ndimage


class PoolLevel:
    """The liquid level of the pool being drained (tissue-map elevation, mm), from its volume.

    A frame gives the level as the highest one whose basin (the connected part of the tissue map
    under it, around the pool's lowest cell) the measured blood covers (``cover``): a stream
    running into the pool or blood elsewhere does not raise it. The tissue map turns a level
    into the basin's volume and back. While the pump runs the volume falls by Q dt (the edge of
    a draining pool lags: films linger on the slopes, so a frame taken while pumping only lowers
    it); a frame after the pump was off resets it (inflow is not known)."""

    def __init__(self, tissue_mm: np.ndarray, cell_mm: float, cell_of_px: np.ndarray, cover: float = 0.85):
        self.tissue, self.a_mm2, self.cover, self.rim_depth_mm = tissue_mm, cell_mm * cell_mm, cover, 0.25
        self.rim_percentile = 20.0
        self.cell_of_px = cell_of_px  # (h, w) flat field-cell index of each monitor pixel (-1: off the grid)
        self.px_per_cell = np.bincount(cell_of_px[cell_of_px >= 0], minlength=tissue_mm.size)
        self.seed: tuple[int, int] | None = None
        self.levels = self.volumes = np.zeros(0)
        self.basins: list[np.ndarray] = []
        self.volume_mm3: float | None = None
        self.inflow_mm3_s = 0.0  # a bleed into the pool (estimated by the caller), added between frames
        self.off_s, self.settle_s = math.inf, 0.25  # a frame this long after the pump stopped resets the volume

    def _curve(self, seed: tuple[int, int]) -> None:
        self.seed = seed
        lv = float(self.tissue[seed]) + np.arange(0.05, 15.0, 0.05)
        vol, self.basins = [], []
        for level in lv:
            _, lab = cv2.connectedComponents((self.tissue < level).astype(np.uint8), connectivity=4)
            b = lab == lab[seed]
            self.basins.append(np.flatnonzero(b))
            vol.append(float(np.sum((level - self.tissue)[b])) * self.a_mm2)
        self.levels, self.volumes = lv, np.maximum.accumulate(np.asarray(vol))

    def measure(
        self,
        mask: np.ndarray | None,
        seed_cell: tuple[int, int] | None,
        hidden: np.ndarray | None,
        tissue_px: np.ndarray | None = None,
    ) -> None:
        """A frame: ``mask`` the measured blood (monitor px), ``seed_cell`` the pool's lowest cell,
        ``hidden`` the monitor px the tube hides (counted as blood: unknown)."""
        settled = self.off_s >= self.settle_s
        if seed_cell is None or mask is None or not mask.any():
            self.volume_mm3, self.seed = None, None
            return
        if seed_cell != self.seed:
            self._curve(seed_cell)
            self.volume_mm3, settled = None, True
        seen = mask if hidden is None else mask | hidden
        c = self.cell_of_px[seen & (self.cell_of_px >= 0)]
        wet = np.bincount(c, minlength=self.tissue.size) > 0.5 * np.maximum(self.px_per_cell, 1)
        v_frame = 0.0
        for level_k, cells in enumerate(self.basins):
            if wet[cells].mean() < self.cover:
                break
            v_frame = float(self.volumes[level_k])
        if tissue_px is not None:  # and no higher than the blood's edge (its lowest fifth) says
            # the pool's outer edge: holes (glare, the tube's disk) filled
            full = ndimage.binary_fill_holes(seen)
            rim = full & ~cv2.erode(full.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            if hidden is not None:
                rim &= ~cv2.dilate(hidden.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
            if rim.sum() >= 8:
                edge = float(np.percentile(tissue_px[rim], self.rim_percentile)) + self.rim_depth_mm
                v_frame = min(v_frame, float(np.interp(edge, self.levels, self.volumes)))
        self.volume_mm3 = v_frame if (self.volume_mm3 is None or settled) else min(self.volume_mm3, v_frame)

    def tick(self, dt_s: float, pump_on: bool, q_mm3_s: float) -> None:
        """Advance ``dt_s`` s: add the estimated inflow and, with the pump on, remove ``q_mm3_s`` (mm^3/s)."""
        self.off_s = 0.0 if pump_on else self.off_s + dt_s
        if self.volume_mm3 is not None:
            self.volume_mm3 += self.inflow_mm3_s * dt_s
        if pump_on and self.volume_mm3 is not None:
            self.volume_mm3 = max(0.0, self.volume_mm3 - q_mm3_s * dt_s)

    def now(self) -> float | None:
        """The pool's liquid level (tissue-map elevation, mm) from its volume; None if none or empty."""
        if self.volume_mm3 is None or self.volume_mm3 <= 0.0:
            return None
        return float(np.interp(self.volume_mm3, self.volumes, self.levels))
