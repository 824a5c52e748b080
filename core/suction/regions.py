"""Region picking on a blood mask: by seed pixel, by polygon, by mask; several combine.

Pixel coordinates are (x, y) = (column, row) of the image the mask belongs to.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy import ndimage

from vertip.core.errors import InvalidInputError


@dataclass(frozen=True)
class Seed:
    """Pick the connected blood region containing pixel (x, y)."""

    x: float
    y: float


@dataclass(frozen=True)
class Polygon:
    """Blood inside a simple (non-self-intersecting) polygon, vertices (x, y) in pixels."""

    points: tuple[tuple[float, float], ...]


RegionSpec = Seed | Polygon | np.ndarray


def label_regions(mask: np.ndarray) -> tuple[np.ndarray, int]:
    """8-connected labels of ``mask`` (image px, 0 = background) and the number of regions."""
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    return lab, n - 1


def pick_seed(mask: np.ndarray, seed: Seed) -> np.ndarray:
    """The 8-connected component of ``mask`` containing the seed, or InvalidInputError."""
    h, w = mask.shape
    x, y = float(seed.x), float(seed.y)
    if not (np.isfinite(x) and np.isfinite(y)):
        raise InvalidInputError(f"seed ({seed.x}, {seed.y}) is not finite")
    xi, yi = int(round(x)), int(round(y))
    if not (0 <= xi < w and 0 <= yi < h):
        raise InvalidInputError(f"seed ({xi}, {yi}) is outside the {w}x{h} image")
    lab, n = label_regions(mask)
    if n == 0:
        raise InvalidInputError(f"seed ({xi}, {yi}): no blood found in the image (0 regions)")
    k = lab[yi, xi]
    if k == 0:
        _, (iy, ix) = ndimage.distance_transform_edt(~mask, return_indices=True)
        ny, nx = int(iy[yi, xi]), int(ix[yi, xi])
        raise InvalidInputError(
            f"seed ({xi}, {yi}) is on background; nearest blood region at ({nx}, {ny}), "
            f"{n} region{'s' if n != 1 else ''} found"
        )
    return np.asarray(lab == k)


def polygon_self_intersects(points: np.ndarray) -> tuple[int, int] | None:
    """First pair of non-adjacent edges (i, j) that intersect, or None for a simple polygon."""
    p = np.asarray(points, float)
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)
    for i in range(n):
        j = np.arange(i + 2, n)
        if i == 0:
            j = j[j != n - 1]  # edge n-1 shares vertex 0 with edge 0
        if len(j) == 0:
            continue
        c, d = a[j], b[j]

        def orient(p1: Any, p2: Any, p3: Any) -> Any:
            return np.sign(
                (p2[..., 0] - p1[..., 0]) * (p3[..., 1] - p1[..., 1])
                - (p2[..., 1] - p1[..., 1]) * (p3[..., 0] - p1[..., 0])
            )

        o1, o2 = orient(a[i], b[i], c), orient(a[i], b[i], d)
        o3, o4 = orient(c, d, a[i]), orient(c, d, b[i])
        proper = (o1 * o2 < 0) & (o3 * o4 < 0)
        touching = (
            ((o1 == 0) & _on_seg(a[i], b[i], c))
            | ((o2 == 0) & _on_seg(a[i], b[i], d))
            | ((o3 == 0) & _on_seg(c, d, a[i]))
            | ((o4 == 0) & _on_seg(c, d, b[i]))
        )
        hit = np.nonzero(proper | touching)[0]
        if len(hit):
            return i, int(j[hit[0]])
    return None


def _on_seg(p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """r (collinear with p-q) lies within the bounding box of segment p-q."""
    return np.asarray(
        (np.minimum(p[..., 0], q[..., 0]) <= r[..., 0])
        & (r[..., 0] <= np.maximum(p[..., 0], q[..., 0]))
        & (np.minimum(p[..., 1], q[..., 1]) <= r[..., 1])
        & (r[..., 1] <= np.maximum(p[..., 1], q[..., 1]))
    )


def polygon_mask(shape: tuple[int, int], polygon: Polygon) -> np.ndarray:
    """Bool mask of ``shape`` (h, w) px inside ``polygon`` (x, y px). Raises InvalidInputError on fewer
    than 3 distinct or non-finite vertices, a self-intersecting polygon or one under 1 px^2."""
    pts = np.asarray(polygon.points, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3:
        raise InvalidInputError(f"polygon needs >= 3 (x, y) vertices, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InvalidInputError("polygon vertices must be finite")
    pts = pts[np.any(np.diff(pts, axis=0, append=pts[:1]) != 0, axis=1)]  # drop repeated vertices
    if len(pts) < 3:
        raise InvalidInputError("polygon has fewer than 3 distinct vertices")
    hit = polygon_self_intersects(pts)
    if hit is not None:
        i, j = hit
        raise InvalidInputError(
            f"polygon is self-intersecting: edge {i} ({pts[i].tolist()} -> {pts[(i + 1) % len(pts)].tolist()}) "
            f"crosses edge {j} ({pts[j].tolist()} -> {pts[(j + 1) % len(pts)].tolist()})"
        )
    area = 0.5 * abs(np.dot(pts[:, 0], np.roll(pts[:, 1], -1)) - np.dot(pts[:, 1], np.roll(pts[:, 0], -1)))
    if area < 1.0:
        raise InvalidInputError(f"polygon encloses {area:.2f} px^2; it is degenerate")
    m = np.zeros(shape, np.uint8)
    cv2.fillPoly(m, [np.round(pts * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
    return m.astype(bool)


def select_region(blood: np.ndarray, region: RegionSpec | Sequence[RegionSpec] | None) -> np.ndarray:
    """Union of the picked regions (None = all blood). Raises InvalidInputError when empty."""
    h, w = blood.shape
    if region is None:
        if not blood.any():
            raise InvalidInputError("no blood found in the image (0 regions)")
        return blood.copy()
    specs = list(region) if isinstance(region, (list, tuple)) else [region]
    if not specs:
        raise InvalidInputError("region list is empty")
    out = np.zeros_like(blood)
    for i, spec in enumerate(specs):
        if isinstance(spec, Seed):
            part = pick_seed(blood, spec)
        elif isinstance(spec, Polygon):
            inside = polygon_mask((h, w), spec)
            part = blood & inside
            if not part.any():
                _, n = label_regions(blood)
                raise InvalidInputError(
                    f"polygon {i} ({int(inside.sum())} px) contains no blood; {n} region(s) found elsewhere"
                )
        elif isinstance(spec, np.ndarray):
            if spec.shape != (h, w):
                raise InvalidInputError(f"region mask {i} has shape {spec.shape}, image is {(h, w)}")
            part = spec.astype(bool)
            if not part.any():
                raise InvalidInputError(f"region mask {i} is empty")
        else:
            raise InvalidInputError(f"region {i} must be Seed, Polygon or a bool mask, got {type(spec).__name__}")
        out |= part
    return out
