"""The catchments of a tissue map (pure): which low point each cell's liquid runs to.

Pools joined only by a film (thin liquid that hardly flows) drain separately, each from the low
point of its own catchment; live.py moves to another catchment's pool, never to another spot of
the pool it is draining.
"""

from __future__ import annotations

import numpy as np


def catchments(tissue_mm: np.ndarray) -> np.ndarray:
    """(R, C) int labels 0..n-1: the local minimum (8 neighbours) each cell's steepest descent ends
    at, numbered in order of the minima's flat index."""
    t = np.asarray(tissue_mm, float)
    r, c = t.shape
    pad = np.pad(t, 1, constant_values=np.inf)
    best = np.arange(r * c).reshape(r, c)
    low = t.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di == 0 and dj == 0:
                continue
            nb = pad[1 + di : 1 + di + r, 1 + dj : 1 + dj + c]
            idx = (np.arange(r)[:, None] + di) * c + (np.arange(c)[None, :] + dj)
            lower = nb < low
            low = np.where(lower, nb, low)
            best = np.where(lower, idx, best)
    to = best.ravel()
    for _ in range(int(np.ceil(np.log2(r * c))) + 1):  # pointer jumping to the end of each descent
        to = to[to]
    _, lab = np.unique(to, return_inverse=True)
    return np.asarray(lab.reshape(r, c), int)
