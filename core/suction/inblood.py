"""A coverage path that keeps the whole nozzle over the blood.

Works on a boolean raster (the rectified work-plane raster plan.py builds; (x, y) = (column,
row), pixel j spans [j, j + 1)). The nozzle's centre may only go where the disk of radius
``radius_px`` around it lies inside the region: the region eroded by that disk ("safe").
What the nozzle can then cover is the opening of the region (safe dilated by the disk); the
rest is reported, with the reason, instead of being reached by leaving the blood:

- ``narrow``: blood in necks, thin vessels, corners narrower than the nozzle;
- ``out_of_reach``: outside the ``hard`` set (the robot's reachable annulus).

Each connected safe piece is swept as: its outer contour and every island's contour (the band
the zig-zag's row ends would miss), then the boustrophedon of planning.py over the safe piece
with its U-turns routed inside the piece. Pieces are joined by transit hops (piece -1).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .planning import _Checker, coverage_fraction, plan_coverage


@dataclass(frozen=True)
class InBloodPath:
    """Path in raster coordinates; ``piece[k] == -1``: the segment arriving at k is a hop."""

    points: np.ndarray  # (N, 2)
    piece: np.ndarray  # (N,) int
    safe: np.ndarray  # (H, W) bool where the nozzle centre may go
    reachable: np.ndarray  # (H, W) bool region pixels the nozzle can cover without leaving
    narrow: np.ndarray  # (H, W) bool region pixels narrower than the nozzle
    out_of_reach: np.ndarray  # (H, W) bool region pixels outside ``hard``
    coverage: float  # fraction of ``reachable`` within radius of the sucking path
    over_region: float  # fraction of sucking path length whose centre is inside the region
    max_excursion: float  # largest distance of a sucking point outside ``safe``, raster px
    spans_total: int
    spans_linear: int


def _disk(r: float) -> np.ndarray:
    k = max(1, int(np.floor(r)))
    yy, xx = np.mgrid[-k : k + 1, -k : k + 1]
    return np.asarray((xx**2 + yy**2 <= r * r + 1e-9).astype(np.uint8))


def safe_set(region: np.ndarray, radius_px: float, hard: np.ndarray | None = None) -> np.ndarray:
    """Pixels whose nozzle disk lies inside ``region`` (and whose centre is inside ``hard``)."""
    dist = cv2.distanceTransform(np.pad(region, 1).astype(np.uint8), cv2.DIST_L2, 5)[1:-1, 1:-1]
    safe = dist > radius_px
    return np.asarray(safe & hard if hard is not None else safe)


def _loops(piece_mask: np.ndarray, step: float) -> list[np.ndarray]:
    """Outer and hole contours of one safe piece, resampled every ``step`` px (pixel centres)."""
    cs, _ = cv2.findContours(piece_mask.astype(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in cs:
        p = c[:, 0, :].astype(float) + 0.5
        if len(p) < 8:
            continue
        p = np.vstack([p, p[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        n = max(4, int(s[-1] / step))
        t = np.linspace(0.0, s[-1], n + 1)
        out.append(np.column_stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])]))
    return out


def _rotate_to(loop: np.ndarray, p: np.ndarray) -> np.ndarray:
    k = int(np.argmin(np.linalg.norm(loop[:-1] - p, axis=1)))
    return np.vstack([loop[k:-1], loop[: k + 1]])


def _polyline(chk: _Checker, a: np.ndarray, b: np.ndarray, step: float) -> list[np.ndarray]:
    corners = [a] + chk.safe_polyline(a, b)
    pts: list[np.ndarray] = []
    for p0, p1 in zip(corners[:-1], corners[1:], strict=False):
        n = max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1)
        pts.extend(np.linspace(p0, p1, n)[1:])
    return pts


def plan_in_blood(
    region: np.ndarray,
    radius_px: float,
    cell_px: float,
    *,
    hard: np.ndarray | None = None,
    tol_px: float = 1.0,
    contours: bool = True,
) -> InBloodPath:
    """Coverage of ``region`` by a nozzle of ``radius_px`` whose centre stays in the safe set.

    ``cell_px``: row spacing (the zig-zag's cell size). ``tol_px``: how far the centre may stray
    outside the safe set (raster rounding), never outside the region.
    """
    region = np.asarray(region, bool)
    if region.ndim != 2 or not region.any():
        raise InvalidInputError("coverage needs a non-empty 2-D region mask")
    if not (radius_px > 0 and cell_px > 0):
        raise InvalidInputError(f"radius_px and cell_px must be > 0, got {radius_px}, {cell_px}")
    inside = region if hard is None else region & hard
    safe = safe_set(region, radius_px, hard)
    out_of_reach = region & ~inside
    reachable = (cv2.dilate(safe.astype(np.uint8), _disk(radius_px)) > 0) & region
    narrow = inside & ~reachable
    empty = np.zeros((0, 2))
    if not safe.any():
        return InBloodPath(empty, np.zeros(0, int), safe, reachable, narrow, out_of_reach, 0.0, 0.0, 0.0, 0, 0)
    zz = plan_coverage(safe, (cell_px, cell_px), tol_px)
    chk = _Checker(safe, None, tol_px)
    step = 0.25 * cell_px
    n_lab, lab = cv2.connectedComponents(safe.astype(np.uint8), connectivity=8)
    # Split the zig-zag into its pieces; prepend each piece's contour loops.
    bounds = [0] + [k for k in range(1, len(zz.points)) if zz.piece[k] == -1] + [len(zz.points)]
    chunks: list[np.ndarray] = []
    done_labels: set[int] = set()
    for a, b in zip(bounds[:-1], bounds[1:], strict=False):
        pts = zz.points[a:b]
        i, j = int(np.clip(pts[0, 1], 0, safe.shape[0] - 1)), int(np.clip(pts[0, 0], 0, safe.shape[1] - 1))
        lb = int(lab[i, j])
        seq: list[np.ndarray] = []
        if contours and lb > 0 and lb not in done_labels:
            done_labels.add(lb)
            cur = pts[0]
            for loop in _loops(lab == lb, step):
                loop = _rotate_to(loop, cur)
                if seq:
                    seq.extend(_polyline(chk, seq[-1], loop[0], step))
                seq.extend(loop)
                cur = loop[-1]
            if seq:
                seq.extend(_polyline(chk, seq[-1], pts[0], step))
        seq.extend(pts)
        chunks.append(np.asarray(seq))
    points = np.vstack(chunks)
    piece = np.concatenate([np.where(np.arange(len(c)) == 0, -1 if k else k, k) for k, c in enumerate(chunks)])
    suck = piece >= 0
    cov = coverage_fraction(reachable, points, radius_px, suck)
    exc = chk.excursion(points[suck])
    return InBloodPath(
        points=points,
        piece=piece,
        safe=safe,
        reachable=reachable,
        narrow=narrow,
        out_of_reach=out_of_reach,
        coverage=cov,
        over_region=path_over(region, points, piece),
        max_excursion=float(exc.max()) if len(exc) else 0.0,
        spans_total=zz.spans_total,
        spans_linear=zz.spans_linear,
    )


def path_over(region: np.ndarray, points: np.ndarray, piece: np.ndarray, samples_per_px: float = 2.0) -> float:
    """Fraction of the sucking path's length whose centre lies inside ``region`` (raster coords)."""
    if len(points) < 2:
        return 1.0 if len(points) and _inside(region, points).all() else 0.0
    a, b = points[:-1], points[1:]
    keep = piece[1:] >= 0
    a, b = a[keep], b[keep]
    seg = np.linalg.norm(b - a, axis=1)
    total = float(seg.sum())
    if total <= 0:
        return 1.0
    good = 0.0
    for p0, p1, L in zip(a, b, seg, strict=False):
        n = max(2, int(np.ceil(L * samples_per_px)) + 1)
        t = (np.arange(n - 1) + 0.5) / (n - 1)
        good += L * float(_inside(region, p0 + t[:, None] * (p1 - p0)).mean())
    return good / total


def _inside(region: np.ndarray, pts: np.ndarray) -> np.ndarray:
    j = np.floor(pts[:, 0]).astype(int)
    i = np.floor(pts[:, 1]).astype(int)
    h, w = region.shape
    ok = (i >= 0) & (i < h) & (j >= 0) & (j < w)
    out = np.zeros(len(pts), bool)
    out[ok] = region[i[ok], j[ok]]
    return out
