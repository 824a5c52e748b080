"""Image <-> work-plane homography: fit, pose, round trips, errors."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.errors import InvalidInputError
from vertip.core.suction import PlaneHomography, fit_homography, homography_from_pose, top_view_pose
from vertip.core.types import D435_640x480


def _random_h(rng):
    h = np.eye(3)
    h[:2, :2] = np.array([[0.2, 0.0], [0.0, 0.2]]) + rng.normal(0, 0.03, (2, 2))
    h[:2, 2] = rng.uniform(-60, 60, 2)
    h[2, :2] = rng.normal(0, 2e-4, 2)
    return h


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(4, 12))
def test_fit_recovers_a_homography_and_round_trips(seed, n):
    rng = np.random.default_rng(seed)
    true = PlaneHomography(_random_h(rng))
    px = rng.uniform([0, 0], [640, 480], (n, 2))
    mm = true.to_plane(px)
    fit = fit_homography(px, mm)
    test = rng.uniform([0, 0], [640, 480], (50, 2))
    assert np.allclose(fit.to_plane(test), true.to_plane(test), atol=1e-6)
    assert np.allclose(fit.to_image(fit.to_plane(test)), test, atol=1e-6)
    assert fit.rms_px < 1e-6 and fit.rms_mm < 1e-6 and fit.n_points == n


def test_reprojection_error_reports_noise():
    rng = np.random.default_rng(1)
    true = PlaneHomography(_random_h(rng))
    px = rng.uniform([0, 0], [640, 480], (30, 2))
    mm = true.to_plane(px)
    fit = fit_homography(px + rng.normal(0, 1.0, px.shape), mm)
    assert 0.3 < fit.rms_px < 2.0 and fit.max_px >= fit.rms_px
    assert 0.0 < fit.rms_mm < 1.0


def test_pose_homography_of_a_top_view_camera():
    r, t = top_view_pose(120.0, 170.0, centre_mm=(5.0, -3.0))
    h = homography_from_pose(D435_640x480, r, t, 170.0)
    centre = h.to_plane(np.array([[320.0, 240.0]]))[0]
    assert np.allclose(centre, (5.0, -3.0), atol=1e-9)
    assert np.isclose(h.mm_per_px(np.array([[100.0, 100.0]]))[0], 120.0 / 615.0)
    # projecting a plane point with the pinhole model agrees with the inverse homography
    p = np.array([20.0, 10.0, 170.0])
    cam = r @ p + t
    uv = D435_640x480.fx * cam[:2] / cam[2] + [D435_640x480.cx, D435_640x480.cy]
    assert np.allclose(h.to_image(p[None, :2])[0], uv)
    # a fit on four of its points reproduces it
    corners = np.array([[0, 0], [639, 0], [639, 479], [0, 479]], float)
    fit = fit_homography(corners, h.to_plane(corners))
    assert np.allclose(fit.H, h.H, atol=1e-9)


def test_scaled_image_homography_maps_the_same_points():
    r, t = top_view_pose(120.0, 170.0)
    h = homography_from_pose(D435_640x480, r, t, 170.0)
    s = (0.5, 0.5)
    hs = h.scaled_image(s)
    px = np.array([[100.0, 50.0], [600.0, 400.0]])
    small = (px + 0.5) * 0.5 - 0.5
    assert np.allclose(hs.to_plane(small), h.to_plane(px))


@pytest.mark.parametrize(
    "px, mm, needle",
    [
        (np.zeros((3, 2)), np.zeros((3, 2)), ">= 4"),
        (
            np.array([[0, 0], [1, 1], [2, 2], [3, 3]], float),
            np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float),
            "collinear",
        ),
        (np.zeros((4, 2)), np.zeros((5, 2)), "matching"),
        (np.full((4, 2), np.nan), np.zeros((4, 2)), "finite"),
    ],
)
def test_bad_correspondences_raise(px, mm, needle):
    with pytest.raises(InvalidInputError, match=needle):
        fit_homography(px, mm)


def test_singular_and_malformed_homographies_are_refused():
    with pytest.raises(InvalidInputError, match="singular"):
        PlaneHomography(np.zeros((3, 3)))
    with pytest.raises(InvalidInputError, match="3x3"):
        PlaneHomography(np.eye(2))
    with pytest.raises(InvalidInputError, match=r"\(N, 2\)"):
        PlaneHomography(np.eye(3)).to_plane(np.zeros(3))
    with pytest.raises(InvalidInputError, match="rotation"):
        homography_from_pose(D435_640x480, np.eye(3) * 2, np.zeros(3), 170.0)
