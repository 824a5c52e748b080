"""Algorithm 2 steps on hand-made masks: pixelisation, zig-zag order, gaps, pieces, spline, coverage."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.errors import InvalidInputError
from vertip.core.suction.planning import boustrophedon, coverage_fraction, pixelise, plan_coverage, row_runs


def _order(grid):
    return boustrophedon(grid, lambda rc: np.array([rc[1] + 0.5, rc[0] + 0.5]), lambda a, b: True)


def test_pixelise_marks_any_touched_cell():
    m = np.zeros((40, 40), bool)
    m[0:10, 0:10] = True
    m[25, 25] = True
    g = pixelise(m, (10, 10))
    assert g.shape == (4, 4)
    assert g[0, 0] and g[2, 2] and g.sum() == 2


def test_zigzag_order_on_a_rectangle():
    g = np.zeros((5, 6), bool)
    g[1:4, 1:5] = True
    order, piece = _order(g)
    assert len(order) == g.sum() == len(set(order))
    assert order[:4] == [(1, 1), (1, 2), (1, 3), (1, 4)]  # first row left to right
    assert order[4:8] == [(2, 4), (2, 3), (2, 2), (2, 1)]  # second row right to left
    assert order[8:] == [(3, 1), (3, 2), (3, 3), (3, 4)]
    assert set(piece) == {0}


def _inside(g):
    def ok(a, b):
        t = np.linspace(0, 1, 50)[:, None]
        p = a + t * (b - a)
        return bool(g[np.floor(p[:, 1]).astype(int), np.floor(p[:, 0]).astype(int)].all())

    return ok


def _centre(rc):
    return np.array([rc[1] + 0.5, rc[0] + 0.5])


@pytest.mark.parametrize("bottom_rows", [slice(4, 6), slice(5, 6)])
def test_rows_with_gaps_are_split_into_runs_and_never_cross_the_gap(bottom_rows):
    # A U: two arms joined at the bottom. The paper's loop pushes both arms' cells of a row in
    # one sweep (crossing the gap); here rows are split into runs and every connection stays
    # inside (straight when it can, routed through occupied cells when it cannot).
    g = np.zeros((6, 7), bool)
    g[0:6, 0:2] = True
    g[0:6, 5:7] = True
    g[bottom_rows, 0:7] = True
    assert len([r for r in row_runs(g) if r[0] == 0]) == 2
    ok = _inside(g)
    order, piece = boustrophedon(g, _centre, ok)
    assert set(order) == set(map(tuple, np.argwhere(g)))
    assert set(piece) == {0}
    for a, b in zip(order[:-1], order[1:], strict=False):
        assert ok(_centre(a), _centre(b)), (a, b)


def test_separate_pieces_are_swept_one_after_the_other_with_transit_marks():
    g = np.zeros((4, 12), bool)
    g[0:4, 0:3] = True
    g[0:4, 8:12] = True
    order, piece = _order(g)
    assert piece.count(-1) == 1
    k = piece.index(-1)
    first = {c[1] < 5 for c in order[:k]}
    second = {c[1] < 5 for c in order[k:]}
    assert len(first) == 1 and len(second) == 1 and first != second


def _blob(seed, shape=(160, 200)):
    rng = np.random.default_rng(seed)
    m = np.zeros(shape, np.uint8)
    for _ in range(rng.integers(1, 4)):
        c = (int(rng.uniform(40, shape[1] - 40)), int(rng.uniform(40, shape[0] - 40)))
        ax = (int(rng.uniform(10, 35)), int(rng.uniform(10, 35)))
        cv2.ellipse(m, c, ax, rng.uniform(0, 180), 0, 360, 1, -1)
    return m.astype(bool)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), cell=st.sampled_from([6.0, 8.0, 11.0]))
def test_smoothed_path_stays_within_the_footprint_and_covers(seed, cell):
    m = _blob(seed)
    tol = cell / np.sqrt(2)  # footprint radius when rows are spaced footprint / sqrt(2)
    cp = plan_coverage(m, (cell, cell), tol)
    # Checked on raster samples: allow half a raster pixel of discretisation.
    assert cp.max_excursion <= tol + 0.5
    assert coverage_fraction(m, cp.points, tol, cp.piece >= 0) >= 0.98


def test_spline_falls_back_where_it_would_leave_a_thin_region():
    m = np.zeros((80, 200), bool)
    m[10:70, 10:30] = True  # a comb: thin teeth make the spline overshoot at every turn
    for x in range(30, 190, 24):
        m[10:70, x : x + 6] = True
    m[10:16, 10:190] = True
    cp = plan_coverage(m, (5.0, 5.0), 1.0)
    assert cp.max_excursion <= 1.0 + 0.5
    assert cp.spans_pchip + cp.spans_linear > 0


def test_row_spacing_is_the_cell_size():
    m = np.zeros((100, 100), bool)
    m[8:88, 8:88] = True  # whole cells: knots are cell centres
    cp = plan_coverage(m, (8.0, 8.0), 8 / np.sqrt(2), smooth=False)
    ys = np.unique(np.round(cp.knots[:, 1], 6))
    assert np.allclose(np.diff(ys), 8.0) and len(ys) == 10
    m[5:8, 8:88] = True  # a partly filled border row: its knots move onto the blood
    cp = plan_coverage(m, (8.0, 8.0), 8 / np.sqrt(2), smooth=False)
    top = cp.knots[:, 1].min()
    assert 5.0 < top < 8.0 and np.all(np.diff(np.unique(np.round(cp.knots[:, 1], 6))) <= 8.0)


def test_plan_coverage_rejects_empty_and_bad_cells():
    with pytest.raises(InvalidInputError):
        plan_coverage(np.zeros((10, 10), bool), (2, 2), 1)
    with pytest.raises(InvalidInputError):
        plan_coverage(np.ones((10, 10), bool), (0, 2), 1)


def test_coverage_fraction_counts_pixels_near_the_path():
    m = np.zeros((50, 50), bool)
    m[20:31, 0:50] = True
    line = np.array([[0.5, 25.5], [49.5, 25.5]])
    assert coverage_fraction(m, line, 5.0) == 1.0
    assert coverage_fraction(m, line, 2.0) < 0.6
