"""One validation helper for frozen configs: every bad value is a ConfigError naming key, value and range."""

from __future__ import annotations

import math

import pytest

from vertip.core.config import Cable, RobotGeometry
from vertip.core.errors import ConfigError
from vertip.core.markers import MarkerLayout, layout_from_dict
from vertip.core.plant import PlantParams
from vertip.core.rigid import RigidTool
from vertip.core.validation import check, check_choice, reject_unknown_keys, require


@pytest.mark.parametrize(
    "kwargs, value, allowed",
    [
        ({"gt": 0}, 0.0, "a finite number in (0, inf)"),
        ({"ge": 0, "le": 10}, 10.5, "a finite number in [0, 10]"),
        ({"gt": -1, "lt": 1}, 1.0, "a finite number in (-1, 1)"),
        ({}, math.nan, "a finite number"),
        ({}, "3", "a finite number"),
        ({}, True, "a finite number"),
        ({"ge": 0, "integer": True}, 2.5, "an integer in [0, inf)"),
    ],
)
def test_check_refuses_with_key_value_and_allowed_range(kwargs, value, allowed):
    with pytest.raises(ConfigError) as info:
        check("x_mm", value, **kwargs)
    err = info.value
    assert (err.key, err.allowed) == ("x_mm", allowed)
    assert err.value is value or (isinstance(value, float) and math.isnan(value))
    assert str(err) == f"x_mm must be {allowed}, got {value!r}"


def test_check_accepts_the_bounds_it_names():
    assert check("a", 0, ge=0, le=1) == 0.0
    assert check("a", 1, ge=0, le=1) == 1.0
    assert check("n", 3, ge=0, integer=True) == 3 and isinstance(check("n", 3, integer=True), int)
    assert check_choice("d", -1, (1, -1)) == -1
    require(True, "k", 1, "anything")


def test_choice_require_and_unknown_keys_name_the_key():
    with pytest.raises(ConfigError, match=r"^mode must be one of \['a', 'b'\], got 'c'$"):
        check_choice("mode", "c", ("a", "b"))
    with pytest.raises(ConfigError, match=r"^hi must be > lo \(3\), got 2$"):
        require(False, "hi", 2, "> lo (3)")
    with pytest.raises(ConfigError, match=r"geometry: unknown key\(s\) \['zz'\]; allowed: \['a', 'b'\]") as info:
        reject_unknown_keys("geometry", {"a": 1, "zz": 2}, {"a", "b"})
    assert info.value.key == "geometry.zz"


@pytest.mark.parametrize(
    "build, key, allowed",
    [
        (lambda: RobotGeometry(theta_max_rad=4.0), "theta_max_rad", "a finite number in (0, 3.11018]"),
        (lambda: RobotGeometry(segment_lengths_mm=(50, -1.0)), "segment_lengths_mm[1]", "a finite number in (0, inf)"),
        (lambda: RobotGeometry(slide_max_mm=-5.0), "slide_max_mm", "> slide_min_mm (0.0)"),
        (lambda: Cable(angle_rad=0.0, segment=-1), "cable.segment", "an integer in [0, inf)"),
        (lambda: RobotGeometry(cables=(Cable(0.0, 3),) * 6), "cables[0].segment", "an integer in [0, 1]"),
        (lambda: PlantParams(lag_s=math.inf), "PlantParams.lag_s", "a finite number in [0, inf)"),
        (
            lambda: RigidTool(100.0, 50.0, 0.0, 80.0, max_tilt_rad=2.0),
            "rigid_tool.max_tilt_rad",
            "a finite number in [0, 1.5708)",
        ),
        (
            lambda: MarkerLayout(nozzle_offsets_mm=(11.0, -2.0)),
            "markers.nozzle_offsets_mm[1]",
            "a finite number in (0, inf)",
        ),
        (
            lambda: MarkerLayout(nozzle_offsets_mm=(27.0, 11.0)),
            "markers.nozzle_offsets_mm",
            "two increasing distances (mm)",
        ),
        (lambda: layout_from_dict({"specs": {"seg9": {}}}), "geometry.markers.specs.seg9", None),
    ],
)
def test_core_configs_use_the_one_error_and_message(build, key, allowed):
    with pytest.raises(ConfigError) as info:
        build()
    assert info.value.key == key
    if allowed is not None:  # unknown keys: the message lists the allowed ones instead
        assert info.value.allowed == allowed
        assert str(info.value).startswith(f"{key} must be {allowed}, got ")


@pytest.mark.parametrize(
    "kwargs, key, allowed",
    [
        ({"rate_hz": 600}, "rate_hz", "a finite number in [1, 500]"),
        ({"port": 70000}, "port", "an integer in [0, 65535]"),
        ({"lease_s": 0.0}, "lease_s", "a finite number in (0, inf)"),
        ({"deadman_s": -1.0}, "deadman_s", "a finite number in (0, 63)"),
        ({"run_settle_s": 31.0}, "run_settle_s", "a finite number in [0, 30]"),
        ({"control_rt_priority": 0}, "control_rt_priority", "an integer in [1, 99]"),
        ({"camera_size_px": (1280, 720)}, "camera_size_px", None),
        ({"token": "short"}, "token", "at least 8 characters"),
    ],
)
def test_server_config_uses_the_one_error_and_message(kwargs, key, allowed):
    from vertip.server.config import ServerConfig

    with pytest.raises(ConfigError) as info:
        ServerConfig(**kwargs)
    assert info.value.key == key
    if allowed is not None:
        assert info.value.allowed == allowed
    assert "short" not in str(info.value)  # a token is never echoed
