"""Identification of the robot's dynamics from a short open-loop motion and the camera's markers.

Instead of constants tuned to one simulator, the default law's compensation (body lag, cable play
and slack, cable radius, segment lengths, slide offset, inter-segment coupling, gravity sag) comes
from here, once per robot (``vertip calibrate dynamics``; the same code runs on the simulator):

    motion = identification_motion(geometry)            # ~20 s: slow circle, fast circle, reversals, steps
    ... drive motion.q_mm[k], motion.h_mm[k] at motion.t_s[k], collect tracker Measurements ...
    cal = fit_dynamics(geometry, IdentificationRecord(motion.t_s, motion.q_mm, motion.h_mm, meas))
    geometry_c, config_c = controller_setup(cal, geometry)  # what the default law runs with

The fit is a grey-box least-squares: the deviation model of :class:`~vertip.core.plant.PcPlant`
(its documented structure: radius and length mismatch, coupling, slack, play, first-order lag,
gravity sag, slide offset, curvature skew) is simulated with the recorded cable and slide commands,
and its parameters are chosen to minimise the distance between its markers and the measured ones
at the frames' capture times (scipy ``least_squares``, bounded, robust loss for tracker outliers).
``fit_marker_offset`` also fits a constant lateral offset of every marker (the camera extrinsics'
error: the model's base cannot move sideways), not stored: the values then match the plant's own,
without it radius and gravity sag move apart (near-collinear) to explain the offset. Off by
default: the controller closes its loop on the same camera, and a model fitted to what the camera
sees tracked better (cosserat star@11.25 1.30 mm/1.75 deg with the offset fitted, 0.97/1.02 without).
On a body outside that structure (the Cosserat rod, the real robot) the fit is the best model in it,
and the closed loop's feedback and online map correction take the rest.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields, replace
from typing import TYPE_CHECKING, Any

import numpy as np

from .config import RobotGeometry
from .errors import InvalidInputError
from .ik import PointIK
from .plant import PcPlant, PlantParams
from .types import Measurement

if TYPE_CHECKING:
    from .control import ControllerConfig
    from .trajectories import Trajectory

FIT_MARKERS = ("seg1_tip", "seg2_tip", "tip_marker_1", "tip_marker_2")

# name, lower bound, upper bound, start value (the start is "no deviation" plus a small lag and
# play so the non-smooth terms have a gradient; none of them is a tuned plant value)
_PARAMS: tuple[tuple[str, float, float, float], ...] = (
    ("radius_scale", 0.7, 1.4, 1.0),
    ("length_delta_1_mm", -8.0, 8.0, 0.0),
    ("length_delta_2_mm", -8.0, 8.0, 0.0),
    ("coupling", -0.1, 0.4, 0.0),
    ("slack_mm", 0.0, 0.6, 0.05),
    ("hysteresis_mm", 0.0, 0.8, 0.05),
    ("lag_s", 0.0, 0.6, 0.05),
    ("gravity_rad", 0.0, 0.2, 0.0),
    ("slide_offset_mm", -6.0, 6.0, 0.0),
    ("curvature_skew", -0.5, 0.5, 0.0),
)
PARAM_NAMES = tuple(p[0] for p in _PARAMS)
# nuisance: the lateral (x, y) offset of every measured marker, mm (a camera calibration error)
MARKER_OFFSET_BOUND_MM = 3.0


@dataclass(frozen=True)
class IdentificationMotion:
    """Open-loop cable and slide goals at 20 Hz (times from 0, s)."""

    t_s: np.ndarray  # (n,)
    q_mm: np.ndarray  # (n, n_cables)
    h_mm: np.ndarray  # (n,)
    phases: tuple[tuple[str, float, float], ...]  # (name, start s, end s)


def identification_motion(
    geometry: RobotGeometry, *, rate_hz: float = 20.0, centre_z_mm: float | None = None, scale: float = 1.0
) -> IdentificationMotion:
    """The excitation: hold, a slow circle (static map), a fast circle (lag), small reversals
    (play and slack) and steps (lag again), through the nominal verticalised IK, open loop.
    ``scale`` < 1 shrinks the motion (a cautious first run on a new robot)."""
    if not (rate_hz > 0 and 0 < scale <= 1.5):
        raise InvalidInputError("rate_hz must be > 0 and scale in (0, 1.5]")
    z = geometry.work_plane_z_mm if centre_z_mm is None else float(centre_z_mm)
    r = 24.0 * scale
    segs: list[tuple[str, float, Any]] = [
        ("hold", 1.0, lambda t: (0.0, 0.0)),
        ("slow_circle", 8.0, lambda t: (r * math.cos(2 * math.pi * t / 8.0), r * math.sin(2 * math.pi * t / 8.0))),
        (
            "fast_circle",
            4.0,
            lambda t: (0.8 * r * math.cos(2 * math.pi * t / 2.0), 0.8 * r * math.sin(2 * math.pi * t / 2.0)),
        ),
        (
            "reversals",
            4.0,
            lambda t: (
                r + 4.0 * scale * math.sin(2 * math.pi * t / 1.0),
                6.0 * scale * math.sin(2 * math.pi * t / 4.0),
            ),
        ),
        (
            "steps",
            4.0,
            lambda t: [(-0.5 * r, 0.5 * r), (0.5 * r, -0.5 * r), (-0.6 * r, -0.3 * r), (0.0, 0.0)][min(3, int(t))],
        ),
    ]
    ik = PointIK(geometry)
    ts, qs, hs, phases = [], [], [], []
    t0 = 0.0
    n_cab = geometry.n_cables
    from .control import clamp_command  # local: control imports this module's users, not vice versa

    for name, dur, f in segs:
        n = int(round(dur * rate_hz))
        phases.append((name, t0, t0 + dur))
        for k in range(n):
            x, y = f(k / rate_hz)
            if name == "slow_circle":  # blend in from the centre over the first second
                w = min(1.0, k / rate_hz)
                x, y = w * x, w * y
            th1, ph1, th2, ph2, h = ik.solve(float(x), float(y), z)
            cmd = clamp_command(geometry, np.array([th1, ph1, th2, ph2]), h)
            ts.append(t0 + k / rate_hz)
            qs.append(np.asarray(cmd.cables_mm, float).reshape(n_cab))
            hs.append(cmd.slide_mm)
        t0 += dur
    return IdentificationMotion(np.array(ts), np.array(qs), np.array(hs), tuple(phases))


@dataclass(frozen=True)
class IdentificationRecord:
    """What one identification run produced: the goals sent at t_cmd_s (held until the next one)
    and the tracker's measurements (their t_s = frame capture time, same clock)."""

    t_cmd_s: np.ndarray
    q_cmd_mm: np.ndarray
    h_cmd_mm: np.ndarray
    measurements: tuple[Measurement, ...]


@dataclass(frozen=True)
class DynamicsCalibration:
    """Identified deviations of the robot from the nominal PCC model (PcPlant's structure)."""

    radius_scale: float
    length_delta_mm: tuple[float, float]
    coupling: float
    slack_mm: float
    hysteresis_mm: float
    lag_s: float
    gravity_rad: float
    slide_offset_mm: float
    curvature_skew: float
    residual_rms_mm: float  # marker fit residual after identification
    residual_rms_nominal_mm: float  # the same for the nominal model (no deviation, no lag)
    n_frames: int
    duration_s: float
    fit_cpu_s: float = 0.0
    version: int = 1
    # chosen by a short closed-loop run after the fit (select_cable_preload); 0: off / not run
    cable_preload_mm: float = 0.0

    def plant_params(self) -> PlantParams:
        """The identified deviations as PcPlant parameters (unquantised), for a plant that mimics the robot."""
        return PlantParams(
            radius_scale=self.radius_scale,
            length_delta_mm=tuple(self.length_delta_mm),
            coupling=self.coupling,
            slack_mm=self.slack_mm,
            hysteresis_mm=self.hysteresis_mm,
            lag_s=self.lag_s,
            gravity_rad=self.gravity_rad,
            slide_offset_mm=self.slide_offset_mm,
            curvature_skew=self.curvature_skew,
            quantise=False,
        )

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict of every field (``length_delta_mm`` as a list, mm)."""
        d = asdict(self)
        d["length_delta_mm"] = list(self.length_delta_mm)
        return d

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DynamicsCalibration:
        """Parse ``to_dict`` output; raises InvalidInputError on unknown or missing keys, a non-finite
        value or a version other than 1."""
        if not isinstance(data, Mapping):
            raise InvalidInputError("dynamics calibration must be an object")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInputError(f"dynamics calibration: unknown key(s) {unknown}; allowed: {sorted(known)}")
        optional = ("fit_cpu_s", "version", "cable_preload_mm")
        missing = sorted(f.name for f in fields(cls) if f.name not in data and f.name not in optional)
        if missing:
            raise InvalidInputError(f"dynamics calibration: missing key(s) {missing}")
        kw = dict(data)
        kw["length_delta_mm"] = tuple(float(v) for v in kw["length_delta_mm"])
        for k, v in kw.items():
            if k != "length_delta_mm" and not (isinstance(v, (int, float)) and math.isfinite(float(v))):
                raise InvalidInputError(f"dynamics calibration: {k} must be a finite number, got {v!r}")
        if int(kw.get("version", 1)) != 1:
            raise InvalidInputError(f"dynamics calibration: unsupported version {kw.get('version')!r}")
        return cls(**kw)


def _params_from_vector(x: np.ndarray) -> PlantParams:
    v = dict(zip(PARAM_NAMES, (float(a) for a in x[: len(PARAM_NAMES)]), strict=True))
    return PlantParams(
        radius_scale=v["radius_scale"],
        length_delta_mm=(v["length_delta_1_mm"], v["length_delta_2_mm"]),
        coupling=v["coupling"],
        slack_mm=max(0.0, v["slack_mm"]),
        hysteresis_mm=max(0.0, v["hysteresis_mm"]),
        lag_s=max(0.0, v["lag_s"]),
        gravity_rad=max(0.0, v["gravity_rad"]),
        slide_offset_mm=v["slide_offset_mm"],
        curvature_skew=float(np.clip(v["curvature_skew"], -0.9, 0.9)),
        quantise=False,
    )


def _targets(
    record: IdentificationRecord, t_first: float, t_last: float
) -> tuple[list[float], list[dict[str, np.ndarray]]]:
    """Measurement times (sorted) and a flat target vector with a per-entry (time index, marker, axis)."""
    times, rows = [], []
    for m in record.measurements:
        if not (t_first <= m.t_s <= t_last):
            continue
        pts = {k: np.asarray(v, float) for k, v in m.points_mm.items() if k in FIT_MARKERS and np.all(np.isfinite(v))}
        if pts:
            times.append(float(m.t_s))
            rows.append(pts)
    order = np.argsort(times)
    return [times[i] for i in order], [rows[i] for i in order]


def simulate_markers(
    geometry: RobotGeometry,
    params: PlantParams,
    record: IdentificationRecord,
    times: Sequence[float],
    step_s: float = 0.025,
) -> list[dict[str, np.ndarray]]:
    """Markers of PcPlant(geometry, params) driven by the record's goals, at the given times."""
    plant = PcPlant(geometry, params)
    tc, q, h = record.t_cmd_s, record.q_cmd_mm, record.h_cmd_mm
    plant.reset(q[0], float(h[0]))
    out = []
    t = float(tc[0])
    i = 0
    for t_m in times:
        while t < t_m - 1e-12:
            while i + 1 < len(tc) and tc[i + 1] <= t + 1e-12:
                i += 1
            t_next = min(t_m, t + step_s, float(tc[i + 1]) if i + 1 < len(tc) else math.inf)
            plant.advance(q[i], float(h[i]), t_next - t)
            t = t_next
        out.append(plant.state.markers_mm)
    return out


def _residual(
    geometry: RobotGeometry,
    record: IdentificationRecord,
    times: Sequence[float],
    rows: Sequence[Mapping[str, np.ndarray]],
    x: np.ndarray,
    step_s: float,
) -> np.ndarray:
    pred = simulate_markers(geometry, _params_from_vector(x), record, times, step_s)
    off = np.zeros(3)
    off[: len(x) - len(PARAM_NAMES)] = x[len(PARAM_NAMES) :]
    res = [p[k] + off - row[k] for p, row in zip(pred, rows, strict=False) for k in row]
    return np.concatenate(res) if res else np.zeros(0)


def fit_dynamics(
    geometry: RobotGeometry,
    record: IdentificationRecord,
    *,
    max_nfev: int = 60,
    step_s: float = 0.025,
    fit_marker_offset: bool = False,
) -> DynamicsCalibration:
    """Least-squares fit of the deviation parameters to the measured markers (see module doc).
    ``step_s``: the model's integration step (the sim world's MAX_STEP_S; the play sees it)."""
    import time

    from scipy.optimize import least_squares

    if len(record.t_cmd_s) < 20 or len(record.measurements) < 20:
        raise InvalidInputError("identification needs at least 20 commands and 20 measurements")
    c0 = time.process_time()
    t_first, t_last = float(record.t_cmd_s[0]) + 0.5, float(record.t_cmd_s[-1])
    times, rows = _targets(record, t_first, t_last)
    if len(times) < 20:
        raise InvalidInputError(f"only {len(times)} frames with markers in the identification window; need 20")
    b, n_off = MARKER_OFFSET_BOUND_MM, 2 if fit_marker_offset else 0
    lo = np.array([p[1] for p in _PARAMS] + [-b] * n_off)
    hi = np.array([p[2] for p in _PARAMS] + [b] * n_off)
    x0 = np.array([p[3] for p in _PARAMS] + [0.0] * n_off)

    def f(x: np.ndarray) -> np.ndarray:
        return _residual(geometry, record, times, rows, x, step_s)

    nominal = np.array(x0)
    nominal[[4, 5, 6]] = 0.0
    r_nom = f(nominal)
    sol = least_squares(
        f,
        x0,
        bounds=(lo, hi),
        x_scale=np.array([0.05, 1.0, 1.0, 0.05, 0.05, 0.05, 0.05, 0.02, 1.0, 0.1] + [0.3] * n_off),
        diff_step=1e-3,
        loss="soft_l1",
        f_scale=1.0,
        max_nfev=max_nfev,
    )
    x = sol.x
    p = _params_from_vector(x)
    r = f(x)
    n_pts = max(1, len(r) // 3)
    return DynamicsCalibration(
        radius_scale=p.radius_scale,
        length_delta_mm=(float(p.length_delta_mm[0]), float(p.length_delta_mm[1])),
        coupling=p.coupling,
        slack_mm=p.slack_mm,
        hysteresis_mm=p.hysteresis_mm,
        lag_s=p.lag_s,
        gravity_rad=p.gravity_rad,
        slide_offset_mm=p.slide_offset_mm,
        curvature_skew=p.curvature_skew,
        residual_rms_mm=float(np.sqrt(np.sum(r**2) / n_pts)),
        residual_rms_nominal_mm=float(np.sqrt(np.sum(r_nom**2) / max(1, len(r_nom) // 3))),
        n_frames=len(times),
        duration_s=t_last - t_first,
        fit_cpu_s=time.process_time() - c0,
    )


# compensation margins of the default law: the feed-forward inverts slightly less play and slack
# than identified (an over-inverted play limit-cycles, an under-inverted one only lags a little).
# Controller design choices, the same for every robot.
PLAY_INVERSION_FRACTION = 0.85
SLACK_INVERSION_FRACTION = 0.8


def controller_setup(
    cal: DynamicsCalibration, geometry: RobotGeometry, config: ControllerConfig | None = None
) -> tuple[RobotGeometry, ControllerConfig]:
    """(geometry, ControllerConfig) for the default law on the identified robot: the controller's
    model geometry gets the identified segment lengths, cable radius and base offset (the slide
    offset moves the base), and its compensation the identified lag, play, slack and coupling."""
    from dataclasses import replace as dc_replace

    from .control import ControllerConfig

    lengths = tuple(max(5.0, ln + d) for ln, d in zip(geometry.segment_lengths_mm, cal.length_delta_mm, strict=False))
    cables = tuple(dc_replace(c, radius_mm=c.radius_mm * cal.radius_scale) for c in geometry.cables)
    g = geometry.replace(
        segment_lengths_mm=lengths, cables=cables, rcm_to_base_mm=geometry.rcm_to_base_mm + cal.slide_offset_mm
    )
    base = config or ControllerConfig()
    cfg = replace(
        base,
        model_lag_s=cal.lag_s,
        cable_backlash_mm=PLAY_INVERSION_FRACTION * cal.hysteresis_mm,
        cable_slack_mm=SLACK_INVERSION_FRACTION * cal.slack_mm,
        model_coupling=cal.coupling,
        model_curvature_skew=float(np.clip(cal.curvature_skew, -0.9, 0.9)),
        cable_preload_mm=cal.cable_preload_mm,
    )
    return g, cfg


# the cable preload is not in the fit's model (PcPlant's cables are ideal strings); it is chosen
# by closed-loop runs of a short fast motion with corners, scored on what the camera measures
PRELOAD_CANDIDATES_MM: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3)
PRELOAD_MIN_GAIN = 0.1  # a preload must beat none by 10 % of the score (no preload on noise)
# too little preload is a cliff (slack: cosserat scores 5.7 at 0, 2.5 at 0.1 mm), too much a slope
# (+5 % at 0.3). On cosserat 0.1 beat 0.2 by 0.2 % and 1.4 % (two estimator/gain versions) and
# lost by 4.7 % on a third, and 0.1 fails the wider star (1.25 mm vs 0.93 at 0.2 and 0.3): within
# this of the best score the largest preload wins
PRELOAD_TIE = 0.03


def preload_tuning_motion(geometry: RobotGeometry, rate_hz: float = 20.0, speed_mm_s: float = 45.0) -> Trajectory:
    """The closed-loop motion the preload is chosen on: straight strokes through the centre along
    0, 60 and 120 deg (+-20 mm) and the chords between them, at ``speed_mm_s`` (the paper's
    fastest star runs at 48 mm/s): every cable reverses at the stroke ends. Not a benchmark row."""
    from .trajectories import trajectory_from_points

    r, z = 20.0, geometry.work_plane_z_mm
    pts = [(0.0, 0.0)]
    for a in (0.0, 60.0, 120.0):
        d = (r * math.cos(math.radians(a)), r * math.sin(math.radians(a)))
        pts += [d, (-d[0], -d[1])]
    pts.append((0.0, 0.0))
    xyz = np.array([(x, y, z) for x, y in pts])
    length = float(np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1)))
    return trajectory_from_points(xyz, duration_s=length / speed_mm_s, rate_hz=rate_hz, name="preload_strokes")


def select_cable_preload(
    score: Callable[[float], float],
    candidates: Sequence[float] = PRELOAD_CANDIDATES_MM,
    min_gain: float = PRELOAD_MIN_GAIN,
    tie: float = PRELOAD_TIE,
) -> tuple[float, dict[float, float]]:
    """The preload (mm per spanned segment) of least ``score`` (a closed-loop run's camera error,
    e.g. RMS |p| mm + RMS Theta deg); 0 unless it beats 0 by ``min_gain`` (relative), else the
    largest candidate within ``tie`` (relative) of the least. Returns the choice and every
    candidate's score. On the rig and on the simulator the same function runs; ``score`` drives
    the console's closed loop with the calibration under test."""
    scores = {float(c): float(score(float(c))) for c in candidates}
    if not scores:
        raise InvalidInputError("select_cable_preload needs at least one candidate")
    best = min(scores, key=lambda c: scores[c])
    base = scores.get(0.0)
    if base is not None and best != 0.0 and not scores[best] < (1.0 - min_gain) * base:
        best = 0.0
    if best != 0.0:
        best = max(c for c in scores if c != 0.0 and scores[c] <= (1.0 + tie) * scores[best])
    return best, scores
