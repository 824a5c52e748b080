"""The scalar two-segment FK (core/fastkin.py; controller and sim plant) equals kinematics.forward."""

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import DEFAULT_GEOMETRY as G
from vertip.core.control import u_to_psi
from vertip.core.errors import InvalidInputError
from vertip.core.fastkin import TwoSegmentFK
from vertip.core.kinematics import forward

FK = TwoSegmentFK(G)
U = st.floats(-2.0, 2.0, allow_nan=False, allow_infinity=False)


def _check(u, h):
    tip1, tip2, tangent = FK.tips_and_tangent(u, h)
    pose = forward(G, u_to_psi(np.asarray(u, float)), h)
    assert np.allclose(tip1, pose.seg_tips_mm[0], rtol=0, atol=1e-9)
    assert np.allclose(tip2, pose.seg_tips_mm[1], rtol=0, atol=1e-9)
    assert np.allclose(tangent, pose.tip_rotation[:, 2], rtol=0, atol=1e-12)
    tips, rot = FK.pose(u, h)
    assert np.allclose(tips, pose.seg_tips_mm, rtol=0, atol=1e-9)
    assert np.allclose(rot, pose.tip_rotation, rtol=0, atol=1e-12)


@settings(max_examples=300, deadline=None)
@given(st.tuples(U, U, U, U), st.floats(-20.0, 80.0))
def test_matches_forward(u, h):
    _check(u, h)


@pytest.mark.parametrize(
    "u",
    [
        (0.0, 0.0, 0.0, 0.0),
        (1e-12, 0.0, 0.0, -1e-12),
        (-0.0, 0.0, 0.3, 0.0),
        (0.0, 1e-9, 2.0, -1.0),
        (0.5, -0.5, 0.0, 0.0),
    ],
)
def test_straight_and_nearly_straight_segments(u):
    _check(u, 5.0)


def test_non_finite_input_is_rejected_like_forward():
    with pytest.raises(InvalidInputError):
        FK.tips_and_tangent((np.nan, 0.0, 0.0, 0.0), 0.0)
    with pytest.raises(InvalidInputError):
        FK.tips_and_tangent((0.0, 0.0, 0.0, 0.0), float("inf"))
    with pytest.raises(InvalidInputError):
        TwoSegmentFK(SimpleNamespace(n_segments=3, segment_lengths_mm=(30.0,) * 3, rcm_to_base_mm=0.0))
