"""Tracking benchmark: Table I and Table II in the simulated `paper` scenario, open vs closed loop.

Runs the whole tick on rendered RGB-D frames (camera -> MarkerTracker -> TipEstimator ->
TipController -> sim drivers) with a manual clock, faster than real time. Ground truth comes from
the plant; "camera" numbers are what the tracker+estimator saw, like the paper's tables (which are
hardware values and are printed beside ours, marked as such).
"""

from __future__ import annotations

import argparse
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.control import ControllerConfig, TipController
from vertip.core.metrics import PAPER_TABLE_I, PAPER_TABLE_II, percentile, rmse_table
from vertip.core.trajectories import PAPER_DURATIONS_S, Trajectory, make_trajectory
from vertip.drivers.sim import make_sim_rig
from vertip.server.commands.bench_tracking_targets import identification_errors, plant_targets
from vertip.server.control.vision import TRACK_MARGIN_S, TrackingWorker

TABLE_I = ("oval", "square", "eight", "heart", "polytechnic")
TABLE_II_S = (22.45, 14.95, 11.25)


class ManualClock:
    """A clock (s) that moves only when ``t`` is set: ticks run without sleeping."""

    def __init__(self, t0: float = 0.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t


_DYNAMICS: dict[str, object] = {}
# what an identification runs: the fit, the plants, and the measurement (tracker, reference correction, collect)
_IDENT_CODE = (
    "core/identification.py",
    "core/plants",
    "core/plant.py",
    "core/tracking.py",
    "core/markers.py",
    "core/reference.py",
    "server/commands/calibrate_dynamics.py",
)


def bench_dynamics(geometry: RobotGeometry, plant: str):
    """The identified dynamics of ``plant`` the default law runs with, as on a rig: the file the
    identification shipped for the scenario, else ``identify_sim`` once per plant (cached on disk)."""
    import json

    from vertip.core.identification import DynamicsCalibration
    from vertip.server.dynamics import shipped_sim_file

    if plant in _DYNAMICS:
        return _DYNAMICS[plant]
    f = shipped_sim_file(plant)
    cache_dir = _cache_dir()
    # keyed on the code that produced it: a changed fit or plant model never reuses an old result
    cache = cache_dir / f"{f.stem}-{_code_key(*_IDENT_CODE)}.json"
    cal = None
    for p in (f, cache):
        if p.exists():
            cal = DynamicsCalibration.from_dict(json.loads(p.read_text())["dynamics"])
            break
    if cal is None:
        from vertip.server.commands.calibrate_dynamics import identify_sim

        cal = identify_sim(geometry, plant, seed=7)[0]
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps({"dynamics": cal.to_dict()}))
    # the cable preload: closed-loop runs after the fit (core.identification.select_cable_preload)
    pre = _preload_path(plant, cal)
    if pre.exists():
        _DYNAMICS[plant] = replace(cal, cable_preload_mm=float(json.loads(pre.read_text())["cable_preload_mm"]))
        return _DYNAMICS[plant]
    best, scores = select_sim_preload(geometry, plant, cal)
    pre.parent.mkdir(parents=True, exist_ok=True)
    pre.write_text(json.dumps({"cable_preload_mm": best, "scores": {f"{k:g}": v for k, v in scores.items()}}))
    _DYNAMICS[plant] = replace(cal, cable_preload_mm=best)
    return _DYNAMICS[plant]


PRELOAD_SCORES: dict[str, dict[float, float]] = {}


def _cache_dir() -> Path:
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "vertip"


def _code_key(*parts: str, extra: str = "") -> str:
    """A short hash of the package's source files under ``parts`` (paths from the package root)."""
    import hashlib

    root = Path(__file__).resolve().parents[2]
    h = hashlib.sha1(extra.encode())
    for part in parts:
        p = root / part
        for src in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            if src.exists():
                h.update(src.read_bytes())
    return h.hexdigest()[:12]


def _preload_path(plant: str, cal: Any) -> Path:
    """Where the preload chosen for ``cal`` (its fit, preload not yet chosen) is cached: keyed on the
    fit and on the law, estimator and reference correction that the selection runs (a new one re-selects)."""
    import json

    fit = json.dumps(replace(cal, cable_preload_mm=0.0).to_dict(), sort_keys=True)
    key = _code_key(
        "core/control", "core/estimation.py", "core/reference.py", "core/identification.py", "server/control", extra=fit
    )
    return _cache_dir() / f"preload-{plant.replace(':', '-')}-{key}.json"


def select_sim_preload(geometry: RobotGeometry, plant: str, cal) -> tuple[float, dict[float, float]]:
    """select_cable_preload on the simulated rig: each candidate drives the product's closed loop
    (default law, the fitted calibration plus that preload) on the tuning motion; the score is
    what the camera saw (RMS |p| mm + RMS Theta deg), as it would be on the rig."""
    from vertip.core.identification import preload_tuning_motion, select_cable_preload

    traj = preload_tuning_motion(geometry)

    def score(c: float) -> float:
        _DYNAMICS[plant] = replace(cal, cable_preload_mm=c)
        r = run_trial(traj, mode="closed", law="improved", seed=7, scenario=plant, geometry=geometry)
        cam = rmse_table(r["desired"], r["cam_tip"], r["cam_theta"])
        return float(cam["norm_mm"] + cam["theta_deg"])

    best, scores = select_cable_preload(score)
    PRELOAD_SCORES[plant] = scores
    return best, scores


class ProductLoop:
    """The console's ``ControlLoop`` (default pipeline, limits guard, supervisor, recording) on the
    simulator and a manual clock: what every figure of this benchmark is measured on."""

    def __init__(
        self,
        geometry: RobotGeometry,
        *,
        scenario: str,
        seed: int,
        rate_hz: float,
        controller: ControllerConfig | None,
        settle_s: float,
        recordings_dir: str,
        camera_fps: float = 20.0,
        camera_size_px: tuple[int, int] = (640, 480),
    ):
        from vertip.core.types import D435_PROFILES
        from vertip.server.config import ServerConfig
        from vertip.server.loop import ControlLoop, tracks_between_ticks
        from vertip.server.pipeline import default_pipeline

        self.clock = ManualClock(0.0)
        self.cfg = ServerConfig(
            rate_hz=rate_hz,
            viser=False,
            recordings_dir=Path(recordings_dir),
            scenario=scenario,
            seed=seed,
            run_settle_s=settle_s,
            geometry=geometry,
            planner_process=False,
            camera_fps=camera_fps,
            camera_size_px=camera_size_px,
        )
        self.rig = make_sim_rig(
            geometry,
            scenario=scenario,
            seed=seed,
            clock=self.clock,
            with_endoscope=False,
            camera_fps=camera_fps,
            intrinsics=D435_PROFILES[self.cfg.camera_size_px],
        )
        dyn = bench_dynamics(geometry, scenario) if controller is None or controller.law != "paper" else None
        pipe = default_pipeline(geometry, self.rig, dyn)
        base = controller or ControllerConfig()
        g_c, cfg_c = geometry, base
        if dyn is not None:
            from vertip.core.identification import controller_setup

            g_c, cfg_c = controller_setup(dyn, geometry, base)
        # closed loop: the law under test on the identified model; open loop: the paper's baseline
        # (nominal model, no feedback), which is what the "3x better than open loop" compares with
        pipe.make_controller = lambda mode: (
            TipController(g_c, replace(cfg_c, mode=mode))
            if mode == "closed"
            else TipController(geometry, replace(base, mode=mode))
        )
        self.pipe = pipe
        self.loop = ControlLoop(self.cfg, self.rig, pipe, lease=None, clock=self.clock)
        self.loop.open_devices()
        # as the console does at this rate: a frame delivered up to TRACK_MARGIN_S before a tick is
        # tracked between ticks and taken by that tick (on the manual clock, so the measurements
        # carry the console's latency)
        self.vision = TrackingWorker(self.rig.camera, pipe.tracker) if tracks_between_ticks(self.cfg) else None
        self.loop.vision = self.vision

    def tick(self):
        """Advance the manual clock one period (tracking a frame ``TRACK_MARGIN_S`` s before the tick when the console
        would) and run one tick; returns its record."""
        if self.vision is not None:
            self.clock.t += self.cfg.period_s - TRACK_MARGIN_S
            self.vision.track_once()
            self.clock.t += TRACK_MARGIN_S
        else:
            self.clock.t += self.cfg.period_s
        self.loop.tick_sync(self.clock.t)
        return self.loop.last_record

    def request(self, req, payload=None):
        """Submit a request, run one tick, return its result."""
        fut = self.loop.submit(req, payload)
        self.tick()
        return fut.result(0)

    def to_ready(self, max_ticks: int = 4000) -> None:
        """Enable and home, ticking until READY with a valid tip estimate. Raises RuntimeError after ``max_ticks``."""
        from vertip.server.states import Request, State

        self.request(Request.ENABLE)
        self.request(Request.HOME)
        for _ in range(max_ticks):
            if self.loop.state == State.READY and self.loop.tip_state is not None and self.loop.tip_state.valid:
                return
            self.tick()
        raise RuntimeError(f"the simulated rig did not home: {self.loop.state} {self.loop.fault}")

    def close(self) -> None:
        """Shut the loop and its devices down."""
        self.loop.shutdown()


def run_trial(
    trajectory: Trajectory,
    *,
    mode: str = "closed",
    law: str = "improved",
    seed: int = 0,
    scenario: str = "paper",
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    controller: ControllerConfig | None = None,
    occlusions: tuple = (),
    preroll_s: float = 3.0,
    camera_fps: float = 20.0,
    camera_size_px: tuple[int, int] = (640, 480),
) -> dict:
    """One trial through the product's step: enable, home, then a run of ``trajectory`` as the
    console starts it (approach, hold the first point ``preroll_s``, track). Ground truth from the
    plant at each tracking tick; "camera" is what the console's tracker + estimator saw. The loop
    runs at ``trajectory.rate_hz`` on a ``camera_size_px`` camera at ``camera_fps``."""
    import tempfile

    from vertip.server.runs import RunSpec
    from vertip.server.states import Request, State

    cfg = controller or ControllerConfig(mode=mode, law=law)
    with tempfile.TemporaryDirectory(prefix="vertip-bench-") as rec_dir:
        p = ProductLoop(
            geometry,
            scenario=scenario,
            seed=seed,
            rate_hz=trajectory.rate_hz,
            controller=cfg,
            settle_s=preroll_s if mode == "closed" else 0.5,
            recordings_dir=rec_dir,
            camera_fps=camera_fps,
            camera_size_px=camera_size_px,
        )
        try:
            p.to_ready()
            spec = RunSpec(
                kind="trajectory",
                name=trajectory.name,
                t_s=trajectory.t_s,
                points_mm=trajectory.points_mm,
                duration_s=trajectory.duration_s,
                loop=mode,
                client_id="bench",
            )
            p.request(Request.RUN, spec)
            gt_tip, gt_theta, cam_tip, cam_theta, desired, tick_s, tick_cpu_s, degraded = ([] for _ in range(8))
            pending = list(occlusions)
            for _ in range(int(10 * (trajectory.duration_s + 60) * trajectory.rate_hz)):
                if p.loop.state != State.RUNNING:
                    break
                rec = p.tick()
                tag = rec.run
                if tag is None or tag.phase != "track" or not tag.sample:
                    continue
                for occ in list(pending):
                    marker, at_s, dur_s = occ
                    if tag.run_t_s >= at_s:
                        faults = p.rig.faults
                        assert faults is not None, "occlusions need the simulator's faults"
                        faults.occlude(marker, dur_s)
                        pending.remove(occ)
                gt = p.rig.ground_truth()
                gt_tip.append(gt["tip_mm"])
                gt_theta.append(gt["tip_angle_deg"])
                cam_tip.append(np.asarray(rec.tip_mm, float))
                cam_theta.append(rec.theta_deg)
                desired.append(np.asarray(rec.desired_tip_mm, float))
                tick_s.append(rec.compute_ms / 1e3)
                tick_cpu_s.append(p.loop.compute_cpu_ms[-1] / 1e3)
                degraded.append(rec.degraded)
            end = p.loop.run_infos.get(next(reversed(p.loop.runs))) if p.loop.runs else None
            if p.loop.state != State.READY:
                raise RuntimeError(f"the run did not complete: {p.loop.state} {p.loop.fault} {end}")
            # finishing time: last node time plus the time to come within 1 mm of the final node
            last = trajectory.points_mm[-1]
            j = 0
            for j in range(40):  # noqa: B007
                if np.linalg.norm(p.rig.ground_truth()["tip_mm"] - last) < 1.0:
                    break
                p.tick()
            finish_s = trajectory.duration_s + j / trajectory.rate_hz
        finally:
            p.close()
    return {
        "gt_tip": np.array(gt_tip),
        "gt_theta": np.array(gt_theta),
        "cam_tip": np.array(cam_tip),
        "cam_theta": np.array(cam_theta),
        "tick_s": np.array(tick_s),
        "tick_cpu_s": np.array(tick_cpu_s),
        "finish_s": finish_s,
        "degraded": degraded,
        "desired": np.array(desired),
    }


def _row(
    name: str,
    duration_s: float,
    mode: str,
    law: str,
    seeds,
    geometry,
    scenario: str = "paper",
    rate_hz: float = 20.0,
    camera_fps: float = 20.0,
    camera_size_px: tuple[int, int] = (640, 480),
) -> dict:
    traj = make_trajectory(name, geometry, duration_s=duration_s, rate_hz=rate_hz)
    runs, failed = [], []
    for s in seeds:
        try:
            runs.append(
                run_trial(
                    traj,
                    mode=mode,
                    law=law,
                    seed=s,
                    geometry=geometry,
                    scenario=scenario,
                    camera_fps=camera_fps,
                    camera_size_px=camera_size_px,
                )
            )
        except RuntimeError as exc:  # a run the console paused/faulted: reported, not a crash of the table
            failed.append({"seed": s, "reason": str(exc)[:300]})
    row = {
        "plant": scenario,
        "trajectory": name,
        "duration_s": duration_s,
        "mode": mode,
        "law": law if mode == "closed" else "open",
        "rate_hz": rate_hz,
        "camera_profile": f"{camera_size_px[0]}x{camera_size_px[1]}@{camera_fps:g}",
        "trials": len(runs),
        "failed_trials": failed,
    }
    if not runs:
        return {**row, "ground_truth": None, "camera": None, "tick_ms": np.zeros(0), "degraded_ticks": 0}
    des = np.stack([r["desired"] for r in runs])
    gt = rmse_table(des, np.stack([r["gt_tip"] for r in runs]), np.stack([r["gt_theta"] for r in runs]))
    cam = rmse_table(des, np.stack([r["cam_tip"] for r in runs]), np.stack([r["cam_theta"] for r in runs]))
    ticks = np.concatenate([r["tick_s"] for r in runs]) * 1e3
    return {
        **row,
        "ground_truth": gt,
        "camera": cam,
        "finish_s": float(np.mean([r["finish_s"] for r in runs])),
        "tick_ms": ticks,
        "degraded_ticks": int(sum(d != "ok" for r in runs for d in r["degraded"])),
    }


def _pcts(x_s) -> dict:
    a = np.asarray(x_s, float) * 1e3
    return {
        "p50": percentile(a, 50),
        "p99": percentile(a, 99),
        "mean": float(a.mean()),
        "n": int(a.size),
    }


def stage_costs(
    geometry: RobotGeometry = DEFAULT_GEOMETRY,
    *,
    seed: int = 98,
    duration_s: float = 22.45,
    rate_hz: float = 20.0,
    camera_fps: float = 20.0,
    camera_size_px: tuple[int, int] = (640, 480),
) -> dict:
    """Thread-CPU ms per stage of the product's tick (the console's step on the `paper` star run,
    improved law, manual clock, 20 Hz): plant integration, sim render, tracker, the legacy tracker on
    the same frames (its ratio is the like-for-like comparison; absolute ms depend on the load),
    estimator and controller, each timed where the step calls it, and the whole step."""
    import tempfile

    from vertip.server.commands.bench_baselines import LegacyMarkerTracker
    from vertip.server.runs import RunSpec
    from vertip.server.states import Request, State

    cost: dict[str, list[float]] = {
        k: [] for k in ("plant", "render", "tracker", "tracker_legacy", "reference", "estimator", "controller", "step")
    }
    active = [False]
    cmp: dict[str, Any] = {"max_diff_mm": 0.0, "same": True, "n": 0}

    def timed(name, fn):
        def call(*a, **k):
            c = time.thread_time()
            out = fn(*a, **k)
            if active[0]:
                cost[name].append(time.thread_time() - c)
            return out

        return call

    traj = make_trajectory("star", geometry, duration_s=duration_s, rate_hz=rate_hz)
    with tempfile.TemporaryDirectory(prefix="vertip-bench-") as rec_dir:
        p = ProductLoop(
            geometry,
            scenario="paper",
            seed=seed,
            rate_hz=traj.rate_hz,
            controller=ControllerConfig(),
            settle_s=1.0,
            recordings_dir=rec_dir,
            camera_fps=camera_fps,
            camera_size_px=camera_size_px,
        )
        rig, pipe = p.rig, p.pipe
        # the robot's tracker against the baseline (both the four robot markers); the reference stage (the
        # mount's bead looked at a few times a second, the correction on every frame) timed on its own
        inner = getattr(pipe.tracker, "tracker", pipe.tracker)
        legacy = LegacyMarkerTracker(
            rig.camera_to_rcm, intrinsics=rig.camera.intrinsics, specs=dict(geometry.markers.specs)
        )
        world = rig.world
        assert world is not None, "the stage costs run on the simulator"
        world.advance = timed("plant", world.advance)  # type: ignore[method-assign]
        rig.camera.latest = timed("render", rig.camera.latest)  # type: ignore[method-assign]
        track, track_legacy = timed("tracker", inner.track), timed("tracker_legacy", legacy.track)

        def both(frame):
            first, second = (track, track_legacy) if cmp["n"] % 2 else (track_legacy, track)
            cmp["n"] += 1
            a, b = first(frame), second(frame)
            new, old = (a, b) if first is track else (b, a)
            cmp["same"] &= set(new.points_mm) == set(old.points_mm)
            for n in set(new.points_mm) & set(old.points_mm):
                cmp["max_diff_mm"] = max(cmp["max_diff_mm"], float(np.max(np.abs(new.points_mm[n] - old.points_mm[n]))))
            return new

        inner.track = both
        if hasattr(pipe.tracker, "refer"):
            pipe.tracker.refer = timed("reference", pipe.tracker.refer)
        pipe.estimator.update = timed("estimator", pipe.estimator.update)
        make = pipe.make_controller

        def make_timed(mode):
            ctrl = make(mode)
            ctrl.update = timed("controller", ctrl.update)
            return ctrl

        pipe.make_controller = make_timed
        try:
            p.to_ready()
            p.request(
                Request.RUN,
                RunSpec(
                    kind="trajectory",
                    name="star",
                    t_s=traj.t_s,
                    points_mm=traj.points_mm,
                    duration_s=traj.duration_s,
                    client_id="bench",
                ),
            )
            while p.loop.state == State.RUNNING:
                tag = p.loop.run.phase if p.loop.run is not None else None
                active[0] = tag == "track"
                c = time.thread_time()
                p.tick()
                if active[0]:
                    cost["step"].append(time.thread_time() - c)
        finally:
            active[0] = False
            p.close()
    out: dict[str, Any] = {name: _pcts(v) for name, v in cost.items() if v}
    new, old = np.asarray(cost["tracker"]), np.asarray(cost["tracker_legacy"])
    out["tracker_speedup_vs_legacy"] = {
        "mean": float(old.mean() / new.mean()),
        "p50": float(np.median(old) / np.median(new)),
        "p99": float(np.percentile(old, 99) / np.percentile(new, 99)),
    }
    out["tracker_vs_legacy_max_diff_mm"] = cmp["max_diff_mm"]
    out["tracker_vs_legacy_same_markers"] = bool(cmp["same"])
    out["what"] = (
        "thread CPU ms per call inside the console's step (ControlLoop.tick_sync) during the star run's "
        "tracking ticks; step = the whole tick including the legacy tracker's extra call; render = "
        "camera.latest() rendering on the caller's thread (the console renders on the camera's own "
        "thread); tracker and tracker_legacy (the robot's four markers) on the same frames, alternating which "
        "runs first; reference = the reference-marker stage (the bead at 5 Hz, the correction every frame)"
    )
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    parser.add_argument("--quick", action="store_true", help="1 trial, 2 rows (CI smoke)")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--law", choices=("improved", "paper", "both"), default="both")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--plants",
        default="paper",
        help="comma-separated plants (scenarios): paper, harsh, cosserat, random:SEED, "
        "or 'ci' = paper,harsh,cosserat and random:1..8",
    )
    parser.add_argument(
        "--rate-hz",
        default="20",
        help="loop rate(s), Hz; a list (20,100) runs each configuration side by side, paired with --camera-fps",
    )
    parser.add_argument("--camera-fps", default="20", help="camera rate(s), fps (20,60); 848x480 above 30 fps")
    parser.add_argument(
        "--rows", default="", help="only these rows: oval,square,...,star (every star row) or star@11.25"
    )
    parser.add_argument("--no-stages", action="store_true", help="skip the per-stage cost and timing runs")


def _job(spec):
    return _row(*spec)


def _prepare(plant: str) -> dict:
    """The identified calibration of ``plant`` the default law runs with, and its true values."""
    import json

    cal = bench_dynamics(DEFAULT_GEOMETRY, plant)
    out = {"identified": cal.to_dict()}
    f = _preload_path(plant, cal)
    if f.exists():
        out["preload_scores"] = json.loads(f.read_text()).get("scores")
    try:
        from vertip.core.plants.registry import plant_params

        out["true"] = {k: v for k, v in vars(plant_params(plant)).items() if not k.startswith("_")}
    except Exception as exc:  # a report field, never a failure of the bench
        out["true"] = f"unavailable: {exc}"
    return out


def _configs(args) -> list[tuple[float, float, tuple[int, int]]]:
    rates = [float(v) for v in str(getattr(args, "rate_hz", "20")).split(",") if v.strip()]
    fpss = [float(v) for v in str(getattr(args, "camera_fps", "20")).split(",") if v.strip()]
    if len(fpss) == 1:
        fpss = fpss * len(rates)
    if len(rates) == 1:
        rates = rates * len(fpss)
    if len(rates) != len(fpss):
        raise SystemExit(f"--rate-hz and --camera-fps pair up: {len(rates)} rates, {len(fpss)} fps")
    return [(r, f, (848, 480) if f > 30 else (640, 480)) for r, f in zip(rates, fpss, strict=False)]


def _wanted(rows: str, name: str, duration_s: float) -> bool:
    keys = [k.strip() for k in rows.split(",") if k.strip()]
    return not keys or name in keys or f"{name}@{duration_s:g}" in keys


def run(args) -> dict:
    """Tracking RMSE (mm, deg) of each law on each plant and trajectory row, per loop-rate/camera configuration; returns
    the JSON report."""
    configs = _configs(args)
    out: dict[str, Any] = {"configs": [_run_config(args, *c) for c in configs], "load_avg_1min_end": _load()}
    if len(configs) == 1:  # the single-configuration report keeps its shape
        return {**out["configs"][0], "load_avg_1min_end": out["load_avg_1min_end"]}
    return out


def _run_config(args, rate_hz: float, camera_fps: float, size: tuple[int, int]) -> dict:
    geometry = DEFAULT_GEOMETRY
    quick = bool(getattr(args, "quick", False))
    trials = 1 if quick else int(getattr(args, "trials", 4))
    law_arg = getattr(args, "law", "both")
    laws = ("improved", "paper") if law_arg == "both" else (law_arg,)
    seeds = tuple(range(trials))
    rows1 = ("oval", "square") if quick else TABLE_I
    rows2 = (11.25,) if quick else TABLE_II_S
    only = str(getattr(args, "rows", "") or "")
    cam = (rate_hz, camera_fps, size)
    plants_arg = str(getattr(args, "plants", "paper"))
    plants = (
        ["paper", "harsh", "cosserat"] + [f"random:{i}" for i in range(1, 9)]
        if plants_arg == "ci"
        else [p.strip() for p in plants_arg.split(",") if p.strip()]
    )
    specs = []
    for plant in plants:
        for name, dur in [(n, PAPER_DURATIONS_S[n]) for n in rows1] + [("star", d) for d in rows2]:
            for mode, law in [("open", "improved")] + [("closed", lw) for lw in laws]:
                if _wanted(only, name, dur):
                    specs.append((name, dur, mode, law, seeds, geometry, plant, *cam))
    t0 = time.perf_counter()
    load0 = _load()
    workers = max(1, int(getattr(args, "workers", 2)))
    needs_id = [p for p in plants if "improved" in laws and any(sp[6] == p for sp in specs)]
    # identification (fit + preload selection) once per plant, before the rows (cached on disk)
    if workers > 1 and len(needs_id) > 1:
        with ProcessPoolExecutor(min(workers, len(needs_id))) as ex:
            idents = dict(zip(needs_id, ex.map(_prepare, needs_id), strict=True))
    else:
        idents = {p: _prepare(p) for p in needs_id}
    if workers > 1 and len(specs) > 1:
        with ProcessPoolExecutor(min(workers, len(specs))) as ex:
            rows = list(ex.map(_job, specs))
    else:
        rows = [_job(s) for s in specs]
    for r in rows:
        r.pop("tick_ms")
        if r["trajectory"] == "star":
            r["hardware_paper"] = dict(PAPER_TABLE_II[r["duration_s"]], source="hardware (paper Table II)")
        else:
            r["hardware_paper"] = dict(PAPER_TABLE_I[r["trajectory"]], source="hardware (paper Table I)")
    summary = _summary(rows, laws) if rows else {}
    summary["per_plant"] = {p: _summary([r for r in rows if r["plant"] == p], laws) for p in plants} if rows else {}
    summary["rate_hz"], summary["camera"] = rate_hz, f"{size[0]}x{size[1]}@{camera_fps:g}"
    summary["identification"] = idents
    summary["issue_targets"] = plant_targets(rows, laws[0]) if rows else {}
    summary["identification_errors"] = identification_errors(idents)
    summary["targets_0p5"] = _targets_half_mm([r for r in rows if r["plant"] == "paper"], laws[0])
    if not getattr(args, "no_stages", False):
        # compute time of one tick, measured alone in this process (the pool above shares the CPU)
        timing = run_trial(
            make_trajectory("star", geometry, duration_s=22.45, rate_hz=rate_hz),
            seed=99,
            preroll_s=0.0,
            camera_fps=camera_fps,
            camera_size_px=size,
        )
        wall, cpu = timing["tick_s"] * 1e3, timing["tick_cpu_s"] * 1e3
        summary["tick_ms"] = {
            "wall_p50": percentile(wall, 50),
            "wall_p99": percentile(wall, 99),
            "cpu_p50": percentile(cpu, 50),
            "cpu_p99": percentile(cpu, 99),
            "n": int(wall.size),
            "load_avg_1min": _load(),
            "what": f"the console's step (render on this thread, tracker, estimator, controller) "
            f"at {rate_hz:g} Hz on a {summary['camera']} camera; cpu = thread CPU time",
        }
        summary["target_tick_p99_le_5ms"] = summary["tick_ms"]["cpu_p99"] <= 5.0
        summary["stage_cpu_ms"] = stage_costs(geometry, rate_hz=rate_hz, camera_fps=camera_fps, camera_size_px=size)
    summary["wall_s"] = time.perf_counter() - t0
    summary["load_avg_1min_start"] = load0
    return {"plants": plants, "quick": quick, "trials": trials, "summary": summary, "rows": rows}


def _targets_half_mm(rows, law: str) -> dict:
    """Issue 17's targets: the fast star row <= 0.5 mm and 0.5 deg, every other closed row <= 0.5 mm."""
    closed = [r for r in rows if r["mode"] == "closed" and r["law"] == law and r["ground_truth"] is not None]
    fast = [r for r in closed if r["trajectory"] == "star" and r["duration_s"] == min(TABLE_II_S)]
    other = [r for r in closed if r not in fast]
    return {
        "fast_star_le_0p5mm_0p5deg": None
        if not fast
        else all(r["ground_truth"]["norm_mm"] <= 0.5 and r["ground_truth"]["theta_deg"] <= 0.5 for r in fast),
        "other_rows_le_0p5mm": None if not other else all(r["ground_truth"]["norm_mm"] <= 0.5 for r in other),
    }


def _load() -> float | None:
    try:
        return float(os.getloadavg()[0])
    except OSError:
        return None


def _summary(rows, laws) -> dict:
    out = {}
    default_law = laws[0]
    worst: dict[tuple[Any, ...], dict[str, Any]] = {}
    ratios = []
    failed = [
        f"{r.get('plant')} {r['trajectory']}@{r['duration_s']:g} {r['law']}" for r in rows if r["ground_truth"] is None
    ]
    rows = [r for r in rows if r["ground_truth"] is not None]
    for r in rows:
        key = (r.get("plant"), r["trajectory"], r["duration_s"])
        if r["mode"] == "open":
            worst.setdefault(key, {})["open"] = r["ground_truth"]
        else:
            worst.setdefault(key, {})[r["law"]] = r["ground_truth"]
    for key, d in worst.items():  # noqa: B007
        if "open" in d and default_law in d:
            ratios.append(d["open"]["norm_mm"] / max(d[default_law]["norm_mm"], 1e-9))
    closed = [d[default_law] for d in worst.values() if default_law in d]
    out["default_law"] = default_law
    out["failed_rows"] = failed
    out["closed_max_norm_mm"] = max((c["norm_mm"] for c in closed), default=None)
    out["closed_max_theta_deg"] = max((c["theta_deg"] for c in closed), default=None)
    out["rows_le_1mm_1deg"] = f"{sum(c['norm_mm'] <= 1.0 and c['theta_deg'] <= 1.0 for c in closed)}/{len(closed)}"
    out["min_open_over_closed"] = min(ratios) if ratios else None
    out["targets"] = {
        "norm_le_1mm": bool(closed) and out["closed_max_norm_mm"] <= 1.0,
        "theta_le_1deg": bool(closed) and out["closed_max_theta_deg"] <= 1.0,
        "closed_3x_better": (min(ratios) >= 3.0) if ratios else False,
    }
    return out
