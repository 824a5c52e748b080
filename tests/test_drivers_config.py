"""Hardware config: the example loads; every invalid input is a ConfigError naming the problem."""

from __future__ import annotations

import copy
import dataclasses
import tomllib

import pytest

from vertip.core.config import DEFAULT_GEOMETRY
from vertip.core.errors import ConfigError
from vertip.drivers.hwconfig import EXAMPLE_PATH, HardwareConfig, load_hardware_config, parse_hardware_config


@pytest.fixture
def data():
    return tomllib.loads(EXAMPLE_PATH.read_text())


def test_example_loads_with_geometry_checks():
    cfg = load_hardware_config(EXAMPLE_PATH, DEFAULT_GEOMETRY)
    assert isinstance(cfg, HardwareConfig)
    assert cfg.dynamixel.servo_ids == (1, 2, 3, 4, 5, 6)
    assert len(cfg.dynamixel.cables) == DEFAULT_GEOMETRY.n_cables
    assert cfg.slide.travel_mm == (0.0, 80.0) and cfg.endoscope is not None
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.slide.port = "x"  # type: ignore[misc]


def test_optional_tables_default(data):
    del data["endoscope"], data["camera"], data["pump"]
    cfg = parse_hardware_config(data, DEFAULT_GEOMETRY)
    assert cfg.endoscope is None and cfg.pump.enabled and cfg.camera.width_px == 640


@pytest.mark.parametrize(
    "mutate, key",
    [
        (lambda d: d["dynamixel"].update(baud=1), "baud"),
        (lambda d: d["dynamixel"]["cables"][2].update(spool_radius=10.0), "cables[2].spool_radius"),
        (lambda d: d.update(camara={}), "camara"),
        (lambda d: d["slide"].update(travel=[0, 80]), "slide.travel"),
    ],
)
def test_unknown_keys_are_reported_by_path(data, mutate, key):
    mutate(data)
    with pytest.raises(ConfigError, match=key.replace("[", r"\[").replace("]", r"\]")):
        parse_hardware_config(data)


def test_duplicate_servo_ids(data):
    data["dynamixel"]["cables"][4]["servo_id"] = 2
    with pytest.raises(ConfigError, match=r"hardware.dynamixel.cables must be distinct servo ids, got \[2\]"):
        parse_hardware_config(data)


@pytest.mark.parametrize(
    "path",
    [
        ("dynamixel", "cables", 0, "spool_radius_mm"),
        ("slide", "max_feed_mm_s"),
        ("dynamixel", "cables", 5, "pretension_offset_mm"),
    ],
)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_values(data, path, value):
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    with pytest.raises(ConfigError, match="finite"):
        parse_hardware_config(data)


def test_non_finite_from_toml_text(tmp_path):
    text = EXAMPLE_PATH.read_text().replace("tension_limit_ma = 400.0", "tension_limit_ma = nan", 1)
    p = tmp_path / "hw.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match="tension_limit_ma"):
        load_hardware_config(p)


@pytest.mark.parametrize(
    "mutate, match",
    [
        (lambda d: d["dynamixel"]["cables"][0].update(direction=0), "direction"),
        (lambda d: d["dynamixel"]["cables"][0].update(servo_id=300), "servo_id"),
        (lambda d: d["dynamixel"]["cables"][0].update(tension_limit_ma=5000.0), r"cables\[0\].tension_limit_ma"),
        (lambda d: d["dynamixel"].update(baud_bps=12345), "baud_bps"),
        (lambda d: d["dynamixel"].update(return_delay_us=3), "return_delay_us"),
        (lambda d: d["dynamixel"]["cables"][0].update(servo_id="1"), "integer"),
        (lambda d: d["dynamixel"]["cables"][0].update(servo_id=True), "integer"),
        (lambda d: d["slide"].update(travel_mm=[80.0, 0.0]), "travel_mm"),
        (lambda d: d["slide"].update(travel_mm=[0.0, 1.0, 2.0]), "expected 2"),
        (lambda d: d["slide"].pop("port"), "missing required key 'port'"),
        (lambda d: d["pump"].update(enabled="yes"), "true/false"),
    ],
)
def test_invalid_values(data, mutate, match):
    mutate(data)
    with pytest.raises(ConfigError, match=match):
        parse_hardware_config(data)


def test_geometry_cross_checks(data):
    five = copy.deepcopy(data)
    five["dynamixel"]["cables"].pop()
    parse_hardware_config(five)  # fine on its own
    with pytest.raises(ConfigError, match="geometry has 6"):
        parse_hardware_config(five, DEFAULT_GEOMETRY)
    data["slide"]["travel_mm"] = [0.0, 120.0]
    with pytest.raises(ConfigError, match="slide range"):
        parse_hardware_config(data, DEFAULT_GEOMETRY)


def test_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_hardware_config(tmp_path / "missing.toml")
    p = tmp_path / "dup.toml"
    p.write_text('[slide]\nport = "a"\nport = "b"\n')
    with pytest.raises(ConfigError, match="invalid TOML"):
        load_hardware_config(p)


def test_config_travel_override_is_never_looser_than_geometry(data):
    from vertip.drivers.dynamixel import DynamixelCables

    data["dynamixel"]["travel_mm"] = 8.0
    assert DynamixelCables(parse_hardware_config(data).dynamixel, DEFAULT_GEOMETRY).travel_mm == 8.0
    data["dynamixel"]["travel_mm"] = 50.0
    assert (
        DynamixelCables(parse_hardware_config(data).dynamixel, DEFAULT_GEOMETRY).travel_mm
        == DEFAULT_GEOMETRY.cable_travel_mm
    )


@pytest.mark.parametrize(
    "mutate, key, allowed, value",
    [
        (
            lambda d: d["dynamixel"].update(current_limit_ma=4000.0),
            "hardware.dynamixel.current_limit_ma",
            "a finite number in (0, 3209]",
            4000.0,
        ),
        (
            lambda d: d["dynamixel"]["cables"][1].update(servo_id=300),
            "hardware.dynamixel.cables[1].servo_id",
            "an integer in [0, 252]",
            300,
        ),
        (
            lambda d: d["dynamixel"]["cables"][0].update(tension_limit_ma=5000.0),
            "hardware.dynamixel.cables[0].tension_limit_ma",
            "a finite number in (0, 1000]",
            5000.0,
        ),
        (lambda d: d["slide"].update(h_direction=0), "hardware.slide.h_direction", "one of [1, -1]", 0),
        (
            lambda d: d["camera"].update(kind="webcam"),
            "hardware.camera.kind",
            "one of ['realsense', 'virtual', 'absent']",
            "webcam",
        ),
        (
            lambda d: d["slide"].update(reset_window_s=-1.0),
            "hardware.slide.reset_window_s",
            "a finite number in [0, inf)",
            -1.0,
        ),
    ],
)
def test_a_bad_value_names_its_full_key_and_the_allowed_range(data, mutate, key, allowed, value):
    mutate(data)
    with pytest.raises(ConfigError) as info:
        parse_hardware_config(data)
    err = info.value
    assert (err.key, err.allowed, err.value) == (key, allowed, value)
    assert str(err) == f"{key} must be {allowed}, got {value!r}"
