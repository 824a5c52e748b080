"""Algorithm 2 done right: boustrophedon coverage of a mask, connected and smoothed.

Works on any boolean raster (image pixels, or the rectified work-plane raster plan.py builds).
Raster coordinates are continuous (x, y) = (column, row); pixel j spans [j, j + 1).
1. pixelise the mask into cells of ``cell`` raster px (Algorithm 2, line 4);
2. order occupied cells row by row in alternating direction (lines 5-13). The paper pushes
   [j, i] for every occupied cell of a row and so jumps across gaps; here every row is split
   into runs, each run is entered at the end nearest the previous one, and a connection that
   would leave the region by more than the tolerance is routed through occupied cells (BFS).
   Each 8-connected piece is swept completely before the next; hops between pieces are
   marked as transit (piece index -1);
3. connect the cell centres (line 14) and smooth them with a cubic spline through the knots
   (line 15, interp1 'spline'); every knot span whose spline leaves the allowed set (region
   dilated by ``tol`` and inside ``hard``) falls back to PCHIP, then to the straight line, and
   where even that leaves it, to the shortest 4-connected route through allowed raster pixels.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.interpolate import CubicSpline, PchipInterpolator
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra

from vertip.core.errors import InvalidInputError


@dataclass(frozen=True)
class CoveragePath:
    """A planned path in raster coordinates."""

    points: np.ndarray  # (N, 2) smoothed path (x, y) raster units
    piece: np.ndarray  # (N,) int: piece index along the path, -1 on transit hops
    knots: np.ndarray  # (M, 2) connected cell centres (the unsmoothed polyline)
    knot_piece: np.ndarray  # (M,) int
    grid: np.ndarray  # (U, V) bool occupied cells
    cell: tuple[float, float]  # (cell height, cell width) raster units
    spans_total: int
    spans_pchip: int
    spans_linear: int
    max_excursion: float  # largest distance outside the region along sucking parts, raster units


def _cell_means(img: np.ndarray, cell: tuple[float, float]) -> np.ndarray:
    h, w = img.shape
    ch, cw = cell
    u, v = max(1, int(np.ceil(h / ch - 1e-9))), max(1, int(np.ceil(w / cw - 1e-9)))
    ph, pw = int(round(u * ch)), int(round(v * cw))
    padded = np.zeros((max(ph, h), max(pw, w)), np.float32)
    padded[:h, :w] = img
    return np.asarray(cv2.resize(padded[:ph, :pw], (v, u), interpolation=cv2.INTER_AREA))


def pixelise(mask: np.ndarray, cell: tuple[float, float], min_fill: float = 1e-6) -> np.ndarray:
    """(U, V) occupancy (Algorithm 2, line 4): a cell is occupied when more than ``min_fill``
    of its area is region."""
    return _cell_means(np.asarray(mask, np.float32), cell) > min_fill


def cell_centroids(mask: np.ndarray, cell: tuple[float, float]) -> np.ndarray:
    """(U, V, 2) centroid (x, y) of the region part of every cell (cell centre where empty)."""
    m = np.asarray(mask, np.float32)
    h, w = m.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float32) + 0.5
    frac = _cell_means(m, cell)
    mx, my = _cell_means(m * xs, cell), _cell_means(m * ys, cell)
    u, v = frac.shape
    cx = (np.arange(v) + 0.5) * cell[1]
    cy = (np.arange(u) + 0.5) * cell[0]
    safe = np.maximum(frac, 1e-9)
    out = np.empty((u, v, 2))
    out[:, :, 0] = np.where(frac > 1e-6, mx / safe, cx[None, :])
    out[:, :, 1] = np.where(frac > 1e-6, my / safe, cy[:, None])
    return out


def row_runs(grid: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal horizontal runs of occupied cells: (row, first col, last col)."""
    runs = []
    for r in range(grid.shape[0]):
        row = np.concatenate([[0], grid[r].astype(np.int8), [0]])
        d = np.diff(row)
        for c0, c1 in zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1) - 1, strict=False):
            runs.append((r, int(c0), int(c1)))
    return runs


def _bfs(grid: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]]:
    """Shortest 8-connected route over occupied cells (both ends included)."""
    u, v = grid.shape
    prev: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    q = deque([start])
    cur: tuple[int, int] | None
    while q:
        cur = q.popleft()
        if cur == goal:
            break
        r, c = cur
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                n = (r + dr, c + dc)
                if (dr or dc) and 0 <= n[0] < u and 0 <= n[1] < v and grid[n] and n not in prev:
                    prev[n] = cur
                    q.append(n)
    if goal not in prev:
        return [start, goal]
    path: list[tuple[int, int]] = []
    cur = goal
    while cur is not None:
        path.append(cur)
        cur = prev[cur]
    return path[::-1]


def _grid_route(allowed: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
    """Shortest 4-connected pixel route over ``allowed`` (Dijkstra), or None."""
    h, w = allowed.shape
    if not (0 <= start[0] < h and 0 <= start[1] < w and 0 <= goal[0] < h and 0 <= goal[1] < w):
        return None
    ok = allowed.copy()
    ok[start] = ok[goal] = True
    idx = np.arange(h * w).reshape(h, w)
    rows, cols, wts = [], [], []
    # 4-connected: an 8-connected diagonal step crosses a pixel corner that may not be allowed.
    for di, dj, c in ((0, 1, 1.0), (1, 0, 1.0)):
        rs, rd = slice(0, h - di), slice(di, h)
        cs, cd = (slice(0, w - dj), slice(dj, w)) if dj >= 0 else (slice(-dj, w), slice(0, w + dj))
        m = ok[rs, cs] & ok[rd, cd]
        rows.append(idx[rs, cs][m])
        cols.append(idx[rd, cd][m])
        wts.append(np.full(int(m.sum()), c))
    g = csr_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(h * w, h * w))
    s, t = idx[start], idx[goal]
    dist, pred = dijkstra(g, directed=False, indices=s, return_predecessors=True)
    if not np.isfinite(dist[t]):
        return None
    path, cur = [], t
    while cur != s and cur >= 0:
        path.append(divmod(int(cur), w))
        cur = pred[cur]
    path.append(divmod(int(s), w))
    return path[::-1]


class _Checker:
    """Distance-outside-region lookups for segments in raster coordinates."""

    def __init__(self, region: np.ndarray, hard: np.ndarray | None, tol: float):
        self.dist = cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, 5)
        self.hard = hard
        self.tol = tol
        self.h, self.w = region.shape

    def excursion(self, pts: np.ndarray) -> np.ndarray:
        """Distance outside the region at points; inf where outside the hard limit or raster."""
        j = np.floor(pts[:, 0]).astype(int)
        i = np.floor(pts[:, 1]).astype(int)
        inside = (i >= 0) & (i < self.h) & (j >= 0) & (j < self.w)
        out = np.full(len(pts), np.inf)
        ii, jj = i[inside], j[inside]
        d = self.dist[ii, jj].astype(float)
        if self.hard is not None:
            d[~self.hard[ii, jj]] = np.inf
        out[inside] = d
        return out

    def safe_polyline(self, a: np.ndarray, b: np.ndarray, margin: float = 12.0) -> list[np.ndarray]:
        """Points after a from a to b: the straight line if it stays allowed, else the shortest
        4-connected route through allowed raster pixels (a crop around a and b, then all)."""
        if self.segment_ok(a, b):
            return [b]
        for m in (margin, max(self.h, self.w)):
            lo = np.floor(np.minimum(a, b) - m).astype(int)
            hi = np.ceil(np.maximum(a, b) + m).astype(int)
            j0, i0 = max(0, lo[0]), max(0, lo[1])
            j1, i1 = min(self.w, hi[0] + 1), min(self.h, hi[1] + 1)
            allowed = self.dist[i0:i1, j0:j1] <= self.tol
            if self.hard is not None:
                allowed &= self.hard[i0:i1, j0:j1]
            route = _grid_route(allowed, (int(a[1]) - i0, int(a[0]) - j0), (int(b[1]) - i0, int(b[0]) - j0))
            if route is not None:
                pts = [np.array([j + j0 + 0.5, i + i0 + 0.5]) for i, j in route[1:-1]]
                return pts + [b]
        return [b]

    def segment_ok(self, a: np.ndarray, b: np.ndarray) -> bool:
        n = max(2, int(np.ceil(np.linalg.norm(b - a) * 4)) + 1)
        t = np.linspace(0, 1, n)[:, None]
        return bool(self.excursion(a + t * (b - a)).max() <= self.tol)


def boustrophedon(
    grid: np.ndarray,
    centre: Callable[[tuple[int, int]], np.ndarray],
    ok: Callable[[np.ndarray, np.ndarray], bool],
) -> tuple[list[tuple[int, int]], list[int]]:
    """Cell order and piece index (-1 = transit into the cell) over all occupied cells.

    ``centre(cell) -> (x, y)`` and ``ok(p, q) -> bool`` (segment stays inside) come from the caller.
    """
    n_pieces, lab = cv2.connectedComponents(grid.astype(np.uint8), connectivity=8)
    runs = row_runs(grid)
    run_piece = [int(lab[r, c0]) for r, c0, _ in runs]
    by_row: dict[int, list[int]] = {}
    for k, (r, _, _) in enumerate(runs):
        by_row.setdefault(r, []).append(k)
    unvisited = set(range(len(runs)))
    order: list[tuple[int, int]] = []
    piece_of: list[int] = []
    piece_no = -1
    cur: tuple[int, int] | None = None
    cur_run = -1  # the run `cur` ends (set with it)
    vdir = 1
    current_label = -1

    def ends(k: int) -> tuple[tuple[int, int], tuple[int, int]]:
        r, c0, c1 = runs[k]
        return (r, c0), (r, c1)

    def dist2(a: tuple[int, int], b: tuple[int, int]) -> int:
        return (a[0] - b[0]) ** 2 + (a[1] - b[1]) ** 2

    def nearest(ks: list[int], p: tuple[int, int]) -> int:
        """The first run of ``ks`` with an end nearest cell ``p``."""
        return min(ks, key=lambda k: min(dist2(p, e) for e in ends(k)))

    while unvisited:
        nxt = None
        if cur is not None:
            for dv in (vdir, -vdir):  # a run in the next row touching the current run
                r, c0, c1 = runs[cur_run]
                cands = [
                    k
                    for k in by_row.get(r + dv, ())
                    if k in unvisited and runs[k][1] <= c1 + 1 and runs[k][2] >= c0 - 1
                ]
                if cands:
                    nxt = nearest(cands, cur)
                    vdir = dv
                    break
            if nxt is None:  # same piece, nearest unvisited run
                same = [k for k in unvisited if run_piece[k] == current_label]
                if same:
                    nxt = nearest(same, cur)
        new_piece = nxt is None
        if nxt is None:  # new_piece (spelled so that nxt is an int after it)
            # Enter a new piece at its top or bottom row, whichever end is nearest.
            top = {run_piece[k]: runs[k][0] for k in sorted(unvisited, key=lambda k: -runs[k][0])}
            bot = {run_piece[k]: runs[k][0] for k in sorted(unvisited, key=lambda k: runs[k][0])}
            pool = [k for k in unvisited if runs[k][0] in (top[run_piece[k]], bot[run_piece[k]])]
            if cur is None:
                nxt = min(pool, key=lambda k: (runs[k][0], runs[k][1]))
            else:
                nxt = nearest(pool, cur)
            current_label = run_piece[nxt]
            piece_no += 1
            vdir = 1 if runs[nxt][0] == top[current_label] else -1
        e0, e1 = ends(nxt)
        entry, exit_ = (e0, e1) if cur is None or dist2(cur, e0) <= dist2(cur, e1) else (e1, e0)
        if cur is not None and not new_piece and not ok(centre(cur), centre(entry)):
            route = _bfs(grid, cur, entry)[1:-1]
            order.extend(route)
            piece_of.extend([piece_no] * len(route))
        step = 1 if exit_[1] >= entry[1] else -1
        cells = [(entry[0], c) for c in range(entry[1], exit_[1] + step, step)]
        order.extend(cells)
        piece_of.extend([-1 if (new_piece and cur is not None) else piece_no] + [piece_no] * (len(cells) - 1))
        cur, cur_run = exit_, nxt
        unvisited.discard(nxt)
    return order, piece_of


def _smooth(knots: np.ndarray, checker: _Checker, step: float) -> tuple[np.ndarray, int, int, int]:
    """Spline through knots; failing spans fall back to PCHIP, then linear."""
    if len(knots) < 2:
        return knots.copy(), 0, 0, 0
    seg = np.linalg.norm(np.diff(knots, axis=0), axis=1)
    t = np.concatenate([[0.0], np.cumsum(seg)])
    if len(knots) == 2:
        spans = [np.linspace(knots[0], knots[1], max(2, int(seg[0] / step) + 1))]
        return np.vstack(spans), 1, 0, 1
    cs = CubicSpline(t, knots, bc_type="natural")
    pc = PchipInterpolator(t, knots)
    out = [knots[:1]]
    n_p = n_l = 0
    for i in range(len(knots) - 1):
        m = max(2, int(np.ceil(seg[i] / step)) + 1)
        ts = np.linspace(t[i], t[i + 1], m)[1:]
        pts = cs(ts)
        if checker.excursion(pts).max() > checker.tol:
            pts = pc(ts)
            n_p += 1
            if checker.excursion(pts).max() > checker.tol:
                # Straight line, bisected through the region where even that leaves it.
                corners = [knots[i]] + checker.safe_polyline(knots[i], knots[i + 1])
                pts = np.vstack(
                    [
                        np.linspace(p0, p1, max(2, int(np.ceil(np.linalg.norm(p1 - p0) / step)) + 1))[1:]
                        for p0, p1 in zip(corners[:-1], corners[1:], strict=False)
                    ]
                )
                n_l += 1
                n_p -= 1
        out.append(pts)
    return np.vstack(out), len(knots) - 1, n_p, n_l


def plan_coverage(
    region: np.ndarray, cell: tuple[float, float], tol: float, *, hard: np.ndarray | None = None, smooth: bool = True
) -> CoveragePath:
    """Boustrophedon over ``region`` (bool raster) with cells of ``cell`` = (h, w) raster units.

    ``tol``: how far (raster units) the path may stray outside the region (the footprint radius).
    ``hard``: bool raster the path must never leave (the reachable disk), or None.
    """
    region = np.asarray(region, bool)
    if region.ndim != 2 or not region.any():
        raise InvalidInputError("coverage needs a non-empty 2-D region mask")
    ch, cw = float(cell[0]), float(cell[1])
    if not (ch > 0 and cw > 0):
        raise InvalidInputError(f"cell size must be > 0, got {cell}")
    grid = pixelise(region, (ch, cw))
    checker = _Checker(region, hard, tol)

    # Knots: a full cell's centre; a partly filled cell's region centroid, so border rows run
    # over the blood they are meant to suck rather than over the tissue beside it.
    cents = cell_centroids(region, (ch, cw))

    def centre(rc: tuple[int, int]) -> np.ndarray:
        return np.asarray(cents[rc[0], rc[1]])

    order, piece_of = boustrophedon(grid, centre, lambda p, q: checker.segment_ok(p, q))
    knots = np.array([centre(c) for c in order])
    # A partly filled cell's centre can lie beyond the tolerance: pull it onto the region.
    bad = checker.excursion(knots) > tol
    if bad.any():
        _, (iy, ix) = ndimage.distance_transform_edt(~region, return_indices=True)
        for k in np.flatnonzero(bad):
            i = int(np.clip(np.floor(knots[k, 1]), 0, region.shape[0] - 1))
            j = int(np.clip(np.floor(knots[k, 0]), 0, region.shape[1] - 1))
            knots[k] = (ix[i, j] + 0.5, iy[i, j] + 0.5)
    kp = np.array(piece_of)
    # Cells of one 8-connected grid piece can hold blood that is not connected even within the
    # tolerance (two pools touching only at a cell corner): such a step becomes a transit hop.
    allowed = (checker.dist <= tol) & (hard if hard is not None else True)
    _, comp = cv2.connectedComponents(allowed.astype(np.uint8), connectivity=4)
    ki = np.clip(np.floor(knots[:, 1]).astype(int), 0, region.shape[0] - 1)
    kj = np.clip(np.floor(knots[:, 0]).astype(int), 0, region.shape[1] - 1)
    kc = comp[ki, kj]
    split = np.flatnonzero((kc[1:] != kc[:-1]) & (kp[1:] >= 0)) + 1
    kp[split] = -1
    step = 0.25 * min(ch, cw)
    chunks = []
    n_tot = n_p = n_l = 0
    starts = [0] + [k for k in range(1, len(knots)) if kp[k] == -1] + [len(knots)]
    for a, b in zip(starts[:-1], starts[1:], strict=False):
        if smooth:
            pts, nt, npc, nl = _smooth(knots[a:b], checker, step)
        else:
            pts, nt, npc, nl = knots[a:b].copy(), b - a - 1, 0, b - a - 1
        n_tot, n_p, n_l = n_tot + nt, n_p + npc, n_l + nl
        chunks.append(pts)
    points = np.vstack(chunks)
    piece = _piece_labels(chunks)
    exc = checker.excursion(points[piece >= 0])
    return CoveragePath(
        points=points,
        piece=piece,
        knots=knots,
        knot_piece=kp,
        grid=grid,
        cell=(ch, cw),
        spans_total=n_tot,
        spans_pchip=n_p,
        spans_linear=n_l,
        max_excursion=float(exc.max()) if len(exc) else 0.0,
    )


def _piece_labels(chunks: list[np.ndarray]) -> np.ndarray:
    """Piece k's points get k; the first point of every later piece gets -1: the segment
    arriving at a point labelled -1 is a transit hop between pieces (not sucking)."""
    labels = []
    for k, c in enumerate(chunks):
        lab = np.full(len(c), k)
        if k > 0:
            lab[0] = -1
        labels.append(lab)
    return np.concatenate(labels)


def coverage_fraction(
    region: np.ndarray, points: np.ndarray, radius: float, sucking: np.ndarray | None = None
) -> float:
    """Fraction of region pixels (centres) within ``radius`` of the path polyline."""
    if not region.any():
        return 0.0
    canvas = np.full(region.shape, 255, np.uint8)
    pts = np.round((points - 0.5) * 16).astype(np.int32)  # pixel centres at integer + 0.5
    if sucking is None:
        sucking = np.ones(len(points), bool)
    seg_ok = sucking[1:]
    if len(pts) == 1:
        cv2.circle(canvas, tuple(int(v) for v in pts[0]), 0, 0, -1, shift=4)
    for a, b, ok in zip(pts[:-1], pts[1:], seg_ok, strict=False):
        if ok:
            cv2.line(canvas, tuple(int(v) for v in a), tuple(int(v) for v in b), 0, 1, cv2.LINE_8, shift=4)
    dist = cv2.distanceTransform(canvas, cv2.DIST_L2, 5)
    return float(np.mean(dist[region] <= radius + 0.5))
