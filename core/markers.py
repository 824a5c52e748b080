"""The robot's marker layout: where the coloured markers sit and what colour and size they are.

One source of truth for the tracker (what to threshold), the estimator and the controller (where
the nozzle markers sit beyond the distal tip) and the simulator's renderer (what to paint). It is
part of the robot's geometry config (``RobotGeometry.markers``), so a printed robot with other
markers changes the config, not the code.

Optionally a fifth bead, the *reference*, sits rigidly on the mount at a known RCM position, in a
colour of its own: what the camera measures there minus where it is, is the camera calibration's
bias, which core/reference.py takes off every marker. The default layout (the simulator's, the
designed mount) has it; ``reference=None`` is a rig without one (tracked as before).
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


REFERENCE = "reference"  # the reference marker's name in specs and measurements
ROBOT_MARKERS = ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2")


def _default_specs() -> tuple[tuple[str, MarkerSpec], ...]:
    return (
        ("seg1_tip", MarkerSpec((30, 190, 60), (50, 110, 50), (80, 255, 255), 5.5, "green")),
        ("seg2_tip", MarkerSpec((200, 40, 190), (140, 110, 50), (165, 255, 255), 5.5, "magenta")),
        ("tip_marker_1", MarkerSpec((30, 60, 210), (103, 110, 50), (127, 255, 255), 3.5, "blue")),
        ("tip_marker_2", MarkerSpec((30, 60, 210), (103, 110, 50), (127, 255, 255), 3.5, "blue")),
    )


@dataclass(frozen=True)
class ReferenceMarker:
    """A bead fixed on the mount: its centre in the RCM frame (mm) and its look (a colour group of its own)."""

    position_mm: tuple[float, float, float]
    spec: MarkerSpec

    def __post_init__(self) -> None:
        key = "markers.reference"
        pos = check_each(f"{key}.position_mm", self.position_mm)
        require(len(pos) == 3, f"{key}.position_mm", self.position_mm, "three coordinates (mm, RCM frame)")
        object.__setattr__(self, "position_mm", pos)
        s = self.spec
        check(f"{key}.radius_mm", s.radius_mm, gt=0.0)
        for what, v, top in (("hsv_lo", s.hsv_lo, 180), ("hsv_hi", s.hsv_hi, 180), ("rgb", s.rgb, 255)):
            require(len(v) == 3, f"{key}.{what}", v, "three values")
            check(f"{key}.{what}[0]", v[0], ge=0, le=top, integer=True)
            check_each(f"{key}.{what}", v, ge=0, le=255)
        require(s.hsv_lo[0] <= s.hsv_hi[0], f"{key}.hsv_hi", s.hsv_hi, f"a hue >= hsv_lo's ({s.hsv_lo[0]})")


# Beside the base, on an arm of the fixed mount: ~104 mm from the tip at the work plane (so a
# 0.04 deg calibration rotation leaves 0.07 mm, see core/reference.py), right of the robot in the
# default camera's image (u ~ 420 px, where the bending tube never passes). Yellow-orange: the
# one hue band (H 12-32) no robot marker, the grey tube or the board uses.
DEFAULT_REFERENCE = ReferenceMarker(
    (-60.0, -10.0, 80.0), MarkerSpec((235, 170, 20), (12, 110, 50), (32, 255, 255), 6.0, REFERENCE)
)


@dataclass(frozen=True)
class MarkerLayout:
    """Marker names -> spec, the nozzle markers' distances beyond the distal tip (mm, along
    the tip tangent: tip_marker_1, tip_marker_2) and the optional fixed reference marker."""

    nozzle_offsets_mm: tuple[float, float] = (11.0, 27.0)
    specs: tuple[tuple[str, MarkerSpec], ...] = field(default_factory=_default_specs)
    reference: ReferenceMarker | None = DEFAULT_REFERENCE

    def __post_init__(self) -> None:
        offsets = check_each("markers.nozzle_offsets_mm", self.nozzle_offsets_mm, gt=0.0)
        require(len(offsets) == 2, "markers.nozzle_offsets_mm", self.nozzle_offsets_mm, "two distances (mm)")
        o1, o2 = offsets
        require(o1 < o2, "markers.nozzle_offsets_mm", self.nozzle_offsets_mm, "two increasing distances (mm)")
        names = [n for n, _ in self.specs]
        needed = ROBOT_MARKERS
        require(sorted(names) == sorted(needed), "markers.specs", names, f"one spec each for {list(needed)}")
        for n, spec in self.specs:
            check(f"markers.{n}.radius_mm", spec.radius_mm, gt=0.0)
        object.__setattr__(self, "nozzle_offsets_mm", (o1, o2))
        if self.reference is not None:
            _check_reference(self.reference, self.specs)

    def spec_dict(self) -> dict[str, MarkerSpec]:
        """Marker name -> spec: the robot's markers, and ``REFERENCE`` when the layout has one."""
        out = dict(self.specs)
        if self.reference is not None:
            out[REFERENCE] = self.reference.spec
        return out


def _hue_overlap(a: MarkerSpec, b: MarkerSpec) -> bool:
    return a.hsv_lo[0] <= b.hsv_hi[0] and b.hsv_lo[0] <= a.hsv_hi[0]


def _check_reference(ref: ReferenceMarker, specs: tuple[tuple[str, MarkerSpec], ...]) -> None:
    """A reference the tracker cannot confuse with a robot marker: a colour group of its own and a
    hue band that overlaps no robot marker's (a shared colour would swap beads)."""
    s = ref.spec
    groups = {spec.group for _, spec in specs}
    key = "markers.reference"
    require(s.group not in groups, f"{key}.group", s.group, f"a colour group of its own (not one of {sorted(groups)})")
    clash = [n for n, spec in specs if _hue_overlap(s, spec)]
    require(not clash, f"{key}.hsv_lo", s.hsv_lo, f"a hue band that overlaps no robot marker's (overlaps {clash})")


DEFAULT_MARKER_LAYOUT = MarkerLayout()


def _spec_to_dict(s: MarkerSpec) -> dict[str, Any]:
    from dataclasses import asdict

    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(s).items()}


def _spec_from_dict(where: str, s: Mapping[str, Any], old: MarkerSpec) -> MarkerSpec:
    reject_unknown_keys(where, s, ("rgb", "hsv_lo", "hsv_hi", "radius_mm", "group"))
    return MarkerSpec(
        tuple(s.get("rgb", old.rgb)),
        tuple(s.get("hsv_lo", old.hsv_lo)),
        tuple(s.get("hsv_hi", old.hsv_hi)),
        float(s.get("radius_mm", old.radius_mm)),
        str(s.get("group", old.group)),
    )


def layout_to_dict(m: MarkerLayout) -> dict[str, Any]:
    """Plain-JSON form of a marker layout (offsets mm, colours, radii mm, the reference or None), the inverse of
    ``layout_from_dict``."""
    ref = m.reference
    return {
        "nozzle_offsets_mm": list(m.nozzle_offsets_mm),
        "specs": {n: _spec_to_dict(s) for n, s in m.specs},
        "reference": None if ref is None else {"position_mm": list(ref.position_mm), **_spec_to_dict(ref.spec)},
    }


def _reference_from(d: Any) -> ReferenceMarker | None:
    """``None``/``false``: no reference marker; a table: the default one with these fields changed."""
    if d is None or d is False:
        return None
    key = "geometry.markers.reference"
    require(isinstance(d, Mapping), key, d, "a table {position_mm, rgb, hsv_lo, hsv_hi, radius_mm, group} or none")
    reject_unknown_keys(key, d, ("position_mm", "rgb", "hsv_lo", "hsv_hi", "radius_mm", "group"))
    base = DEFAULT_REFERENCE
    rest = {k: v for k, v in d.items() if k != "position_mm"}
    pos = d.get("position_mm", base.position_mm)
    require(isinstance(pos, (list, tuple)), f"{key}.position_mm", pos, "three coordinates (mm, RCM frame)")
    return ReferenceMarker(tuple(pos), _spec_from_dict(key, rest, base.spec))


def layout_from_dict(d: Mapping[str, Any]) -> MarkerLayout:
    """From a config mapping (TOML/JSON); unknown keys are refused with their name."""
    if isinstance(d, MarkerLayout):
        return d
    reject_unknown_keys("geometry.markers", d, ("nozzle_offsets_mm", "specs", "reference"))
    base = dict(DEFAULT_MARKER_LAYOUT.specs)
    for name, s in (d.get("specs") or {}).items():
        reject_unknown_keys("geometry.markers.specs", {name: s}, base)
        base[name] = _spec_from_dict(f"geometry.markers.specs.{name}", s, base[name])
    return MarkerLayout(
        tuple(d.get("nozzle_offsets_mm", DEFAULT_MARKER_LAYOUT.nozzle_offsets_mm)),
        tuple((n, base[n]) for n, _ in DEFAULT_MARKER_LAYOUT.specs),
        _reference_from(d.get("reference", {})),  # absent: the default reference
    )
