"""The robot's marker layout: where the coloured markers sit and what colour and size they are.

One source of truth for the tracker (what to threshold), the estimator and the controller (where
the nozzle markers sit beyond the distal tip) and the simulator's renderer (what to paint). It is
part of the robot's geometry config (``RobotGeometry.markers``), so a printed robot with other
markers changes the config, not the code.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .validation import check, check_each, reject_unknown_keys, require


@dataclass(frozen=True)
class MarkerSpec:
    """One marker: nominal colour (RGB), OpenCV HSV threshold, radius (mm) and colour group."""

    rgb: tuple[int, int, int]  # nominal colour (the simulator paints with it)
    hsv_lo: tuple[int, int, int]  # OpenCV HSV threshold (H 0-180)
    hsv_hi: tuple[int, int, int]
    radius_mm: float
    group: str  # markers sharing a colour share a group


def _default_specs() -> tuple[tuple[str, MarkerSpec], ...]:
    return (
        ("seg1_tip", MarkerSpec((30, 190, 60), (50, 110, 50), (80, 255, 255), 5.5, "green")),
        ("seg2_tip", MarkerSpec((200, 40, 190), (140, 110, 50), (165, 255, 255), 5.5, "magenta")),
        ("tip_marker_1", MarkerSpec((30, 60, 210), (103, 110, 50), (127, 255, 255), 3.5, "blue")),
        ("tip_marker_2", MarkerSpec((30, 60, 210), (103, 110, 50), (127, 255, 255), 3.5, "blue")),
    )


@dataclass(frozen=True)
class MarkerLayout:
    """Marker names -> spec, and the nozzle markers' distances beyond the distal tip (mm, along
    the tip tangent: tip_marker_1, tip_marker_2)."""

    nozzle_offsets_mm: tuple[float, float] = (11.0, 27.0)
    specs: tuple[tuple[str, MarkerSpec], ...] = field(default_factory=_default_specs)

    def __post_init__(self) -> None:
        offsets = check_each("markers.nozzle_offsets_mm", self.nozzle_offsets_mm, gt=0.0)
        require(len(offsets) == 2, "markers.nozzle_offsets_mm", self.nozzle_offsets_mm, "two distances (mm)")
        o1, o2 = offsets
        require(o1 < o2, "markers.nozzle_offsets_mm", self.nozzle_offsets_mm, "two increasing distances (mm)")
        names = [n for n, _ in self.specs]
        needed = ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2")
        require(sorted(names) == sorted(needed), "markers.specs", names, f"one spec each for {list(needed)}")
        for n, spec in self.specs:
            check(f"markers.{n}.radius_mm", spec.radius_mm, gt=0.0)
        object.__setattr__(self, "nozzle_offsets_mm", (o1, o2))

    def spec_dict(self) -> dict[str, MarkerSpec]:
        """Marker name -> spec."""
        return dict(self.specs)


DEFAULT_MARKER_LAYOUT = MarkerLayout()


def layout_to_dict(m: MarkerLayout) -> dict[str, Any]:
    """Plain-JSON form of a marker layout (offsets mm, colours, radii mm), the inverse of ``layout_from_dict``."""
    from dataclasses import asdict

    return {
        "nozzle_offsets_mm": list(m.nozzle_offsets_mm),
        "specs": {n: {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(s).items()} for n, s in m.specs},
    }


def layout_from_dict(d: Mapping[str, Any]) -> MarkerLayout:
    """From a config mapping (TOML/JSON); unknown keys are refused with their name."""
    if isinstance(d, MarkerLayout):
        return d
    reject_unknown_keys("geometry.markers", d, ("nozzle_offsets_mm", "specs"))
    base = dict(DEFAULT_MARKER_LAYOUT.specs)
    for name, s in (d.get("specs") or {}).items():
        reject_unknown_keys("geometry.markers.specs", {name: s}, base)
        reject_unknown_keys(f"geometry.markers.specs.{name}", s, ("rgb", "hsv_lo", "hsv_hi", "radius_mm", "group"))
        old = base[name]
        base[name] = MarkerSpec(
            tuple(s.get("rgb", old.rgb)),
            tuple(s.get("hsv_lo", old.hsv_lo)),
            tuple(s.get("hsv_hi", old.hsv_hi)),
            float(s.get("radius_mm", old.radius_mm)),
            str(s.get("group", old.group)),
        )
    return MarkerLayout(
        tuple(d.get("nozzle_offsets_mm", DEFAULT_MARKER_LAYOUT.nozzle_offsets_mm)),
        tuple((n, base[n]) for n, _ in DEFAULT_MARKER_LAYOUT.specs),
    )
