"""The rigid-tool comparison: its own IK, its reach and tip angle beside the soft robot's."""

from __future__ import annotations

import io
import json
import math
from contextlib import redirect_stdout

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import ConfigError, InvalidInputError
from vertip.core.rigid import RigidTool, rigid_ik, rigid_tool_summary, soft_tool_summary
from vertip.core.trajectories import make_trajectory

TOOL = RigidTool.like(DEFAULT_GEOMETRY, max_tilt_deg=15.0)
PAPER = ("oval", "square", "eight", "heart", "polytechnic", "star")

coord = st.floats(-120.0, 120.0, allow_nan=False)
depth = st.floats(100.0, 260.0, allow_nan=False)


@settings(max_examples=200, deadline=None)
@given(coord, coord, depth)
def test_reached_tip_lies_on_a_shaft_through_the_rcm_within_the_cone_and_slide(x, y, z):
    sol = rigid_ik(TOOL, [x, y, z])
    tip = sol.tip_mm
    r = float(np.linalg.norm(tip))
    # the tip is on the shaft: the RCM, the shaft direction and the tip are collinear
    assert np.allclose(tip, r * sol.direction(), atol=1e-9)
    assert sol.tilt_rad <= TOOL.max_tilt_rad + 1e-12
    assert TOOL.slide_min_mm - 1e-9 <= float(sol.h_mm) <= TOOL.slide_max_mm + 1e-9
    assert r == pytest.approx(TOOL.rcm_to_base_mm + float(sol.h_mm) + TOOL.length_mm)
    if sol.reachable:
        assert np.allclose(tip, [x, y, z], atol=1e-9)
        assert float(sol.tip_angle_deg) == pytest.approx(math.degrees(math.atan2(math.hypot(x, y), z)))


@settings(max_examples=60, deadline=None)
@given(coord, coord, depth)
def test_an_unreachable_target_is_projected_to_the_nearest_reachable_tip(x, y, z):
    p = np.array([x, y, z])
    sol = rigid_ik(TOOL, p)
    # brute force over the reachable set at the target's azimuth (the nearest point shares it)
    a = np.linspace(0.0, TOOL.max_tilt_rad, 400)
    r = np.linspace(TOOL.reach_min_mm, TOOL.reach_max_mm, 400)
    aa, rr = np.meshgrid(a, r)
    b = math.atan2(y, x)
    cand = np.stack([rr * np.sin(aa) * math.cos(b), rr * np.sin(aa) * math.sin(b), rr * np.cos(aa)], -1)
    best = float(np.min(np.linalg.norm(cand - p, axis=-1)))
    assert float(sol.projection_mm) <= best + 0.5  # grid spacing ~0.2 mm in r, 0.04 deg in tilt
    assert float(sol.projection_mm) == pytest.approx(float(np.linalg.norm(sol.tip_mm - p)))


def test_soft_tool_reaches_every_paper_path_with_a_vertical_tip_and_the_rigid_tool_tilts():
    for name in PAPER:
        pts = make_trajectory(name, DEFAULT_GEOMETRY).points_mm
        soft = soft_tool_summary(DEFAULT_GEOMETRY, pts)
        assert soft["reachable_fraction"] == 1.0, name
        assert soft["theta_rms_deg"] < 1e-6, name
        assert soft["position_rmse_mm"] < 1e-6, name
        rigid = rigid_tool_summary(TOOL, pts)
        expected = np.degrees(np.arctan2(np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]))
        reach = expected <= 15.0 + 1e-9
        assert rigid["reachable_fraction"] == pytest.approx(float(np.mean(reach))), name
        assert rigid["theta_rms_deg"] == pytest.approx(float(np.sqrt(np.mean(np.minimum(expected, 15.0) ** 2)))), name
        assert rigid["theta_rms_deg"] > 5.0, name  # off-axis paths force the shaft, hence the tip, to tilt


def test_a_wider_cone_reaches_more_and_a_cone_of_zero_reaches_only_the_axis():
    pts = make_trajectory("star", DEFAULT_GEOMETRY).points_mm
    fr = [float(np.mean(rigid_ik(RigidTool.like(max_tilt_deg=t), pts).reachable)) for t in (0.0, 10.0, 15.0, 20.0)]
    assert fr[0] == 0.0 and fr[0] < fr[1] < fr[2] < fr[3] == 1.0
    on_axis = rigid_ik(RigidTool.like(max_tilt_deg=0.0), [0.0, 0.0, 170.0])
    assert bool(on_axis.reachable) and float(on_axis.h_mm) == pytest.approx(20.0)


def test_bad_configs_and_inputs_are_rejected():
    with pytest.raises(ConfigError):
        RigidTool.like(max_tilt_deg=95.0)
    with pytest.raises(ConfigError):
        RigidTool(length_mm=-1.0, rcm_to_base_mm=50.0, slide_min_mm=0.0, slide_max_mm=80.0)
    with pytest.raises(InvalidInputError):
        rigid_ik(TOOL, [[1.0, 2.0]])
    with pytest.raises(InvalidInputError):
        rigid_ik(TOOL, [math.nan, 0.0, 170.0])


def test_bench_rigid_json_has_both_tools_per_trajectory():
    from vertip.server.cli import main

    buf = io.StringIO()
    with redirect_stdout(buf):
        assert main(["bench", "rigid", "--json"]) == 0
    out = json.loads(buf.getvalue())
    names = [r["trajectory"] for r in out["rows"]]
    assert set(PAPER) <= set(names)
    for r in out["rows"]:
        for tool in ("soft", "rigid"):
            assert 0.0 <= r[tool]["reachable_fraction"] <= 1.0 and r[tool]["theta_rms_deg"] >= 0.0
        assert r["soft"]["reachable_fraction"] == 1.0 and r["soft"]["theta_rms_deg"] < 1e-6
    assert out["field"]["soft_reachable_fraction"] == 1.0
    # the 15 deg cone covers (tan 15 * 170 / 63.7)^2 ~ 51 % of the soft tool's field
    assert out["field"]["rigid_reachable_fraction"] == pytest.approx(
        (170.0 * math.tan(math.radians(15.0)) / out["field"]["radius_mm"]) ** 2, abs=0.01
    )


def test_the_console_scene_draws_a_hidden_rigid_ghost_through_the_rcm_that_the_operator_can_show():
    from vertip.server.scene import MM, Scene

    scene = Scene(DEFAULT_GEOMETRY, port=0)
    try:
        assert scene.ghost.visible is False  # off until asked for
        des = [30.0, -25.0, 170.0]
        scene.draw({"psi_rad": [0.3, 0.2, 0.3, 0.2 + math.pi], "h_mm": 20.0, "desired_tip_mm": des})
        seg = np.asarray(scene.ghost.points, float)[0] / MM
        assert np.allclose(seg[1], des, atol=1e-3)  # the tip at the reference
        assert np.linalg.norm(np.cross(seg[0], seg[1])) < 1e-3 * np.linalg.norm(seg[1]) ** 2  # a line through the RCM
        assert scene.ghost_tilt_deg == pytest.approx(math.degrees(math.atan2(math.hypot(30.0, 25.0), 170.0)), abs=1e-6)
        scene.draw({"psi_rad": [0.3, 0.2, 0.3, 0.2 + math.pi], "h_mm": 20.0, "desired_tip_mm": [60.0, 0.0, 170.0]})
        assert tuple(np.asarray(scene.ghost.colors).reshape(-1, 3)[0]) == (220, 60, 60)  # out of the 15 deg cone
        scene.set_rigid_ghost(True)
        assert scene.ghost.visible is True
        assert not scene.server.gui._gui_input_handle_from_uuid  # still no GUI inputs in viser
    finally:
        scene.close()
