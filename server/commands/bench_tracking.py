"""Tracking benchmark: Table I and Table II in the simulated `paper` scenario, open vs closed loop.

Runs the whole tick on rendered RGB-D frames (camera -> MarkerTracker -> TipEstimator ->
TipController -> sim drivers) with a manual clock, faster than real time. Ground truth comes from
the plant; "camera" numbers are what the tracker+estimator saw, like the paper's tables (which are
hardware values and are printed beside ours, marked as such).
"""
from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace

import cv2
import numpy as np

from vertip.core.config import DEFAULT_GEOMETRY, RobotGeometry
from vertip.core.control import ControllerConfig, TipController
from vertip.core.estimation import TipEstimator
from vertip.core.metrics import PAPER_TABLE_I, PAPER_TABLE_II, rmse_table
from vertip.core.tracking import MarkerTracker, _median, tip_angle_from_markers_deg
from vertip.core.trajectories import PAPER_DURATIONS_S, Trajectory, make_trajectory
from vertip.drivers.sim import make_sim_rig

TABLE_I = ("oval", "square", "eight", "heart", "polytechnic")
TABLE_II_S = (22.45, 14.95, 11.25)


class ManualClock:
    def __init__(self, t0: float = 0.0):
        self.t = t0

    def __call__(self) -> float:
        return self.t


def settle_to_start(rig, ctrl: TipController, traj: Trajectory, clock: ManualClock, settle_s: float = 2.0) -> None:
    """Open-loop move to the first node and let the body settle (the paper starts each trial there)."""
    out = ctrl.update(traj.points_mm[0], None, None, clock.t, 0.05)
    rig.actuators.write_displacements(out.command.cables_mm)
    rig.slide.move_to(out.command.slide_mm, 50.0)
    clock.t += settle_s
    rig.world.advance()


def run_trial(trajectory: Trajectory, *, mode: str = "closed", law: str = "improved", seed: int = 0,
              scenario: str = "paper", geometry: RobotGeometry = DEFAULT_GEOMETRY,
              controller: ControllerConfig | None = None, occlusions: tuple = (), preroll_s: float = 3.0) -> dict:
    """One trial: settle open loop at the first node, (closed loop: hold it for preroll_s), then run."""
    clock = ManualClock()
    rig = make_sim_rig(geometry, scenario=scenario, seed=seed, clock=clock, with_endoscope=False)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 6.0
    cfg = controller or ControllerConfig(mode=mode, law=law)
    ctrl = TipController(geometry, cfg)
    tracker = MarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    est = TipEstimator(geometry)
    ctrl_open = TipController(geometry, ControllerConfig(mode="open"))
    settle_to_start(rig, ctrl_open, trajectory, clock)
    ctrl.reset(ctrl_open.last_command.psi_rad, ctrl_open.last_command.slide_mm)
    dt = 1.0 / trajectory.rate_hz
    pts = trajectory.points_mm
    vel = trajectory.velocity_mm_s  # forward difference: ref + vel * dt is the next node
    n_pre = int(round(preroll_s / dt)) if cfg.mode == "closed" else 0
    ref = np.concatenate([np.repeat(pts[:1], n_pre, axis=0), pts])
    ref_vel = np.concatenate([np.zeros((n_pre, 3)), vel])
    t_start = clock.t + n_pre * dt
    gt_tip, gt_theta, cam_tip, cam_theta, tick_s, tick_cpu_s, degraded = [], [], [], [], [], [], []
    last_seq = -1
    for k in range(-n_pre, len(pts)):
        now = t_start + k * dt
        clock.t = now
        for (marker, at_s, dur_s) in occlusions:
            if abs(now - t_start - at_s) < dt / 2:
                rig.faults.occlude(marker, dur_s)
        gt = rig.ground_truth()
        frame = rig.camera.latest()
        t0 = time.perf_counter()
        c0 = time.thread_time()
        meas = None
        if frame is not None and frame.seq != last_seq:
            meas = tracker.track(frame)
            last_seq = frame.seq
        state = est.update(meas, now, model_points_mm=ctrl.model_markers_mm())
        out = ctrl.update(ref[k + n_pre], ref_vel[k + n_pre], state, now, dt)
        tick_s.append(time.perf_counter() - t0)
        tick_cpu_s.append(time.thread_time() - c0)
        rig.actuators.write_displacements(out.command.cables_mm)
        rig.slide.move_to(out.command.slide_mm, 50.0)
        if k < 0:
            continue
        gt_tip.append(gt["tip_mm"])
        gt_theta.append(gt["tip_angle_deg"])
        cam_tip.append(state.tip_mm.copy())
        cam_theta.append(state.tip_angle_deg)
        degraded.append(out.degraded)
    # finishing time: last node time plus the time to come within 1 mm of the final node
    finish = (len(pts) - 1) * dt
    for j in range(40):
        clock.t = t_start + finish + j * dt
        if np.linalg.norm(rig.ground_truth()["tip_mm"] - pts[-1]) < 1.0:
            break
        frame = rig.camera.latest()
        meas = tracker.track(frame) if frame is not None and frame.seq != last_seq else None
        last_seq = frame.seq if frame is not None else last_seq
        state = est.update(meas, clock.t, model_points_mm=ctrl.model_markers_mm())
        out = ctrl.update(pts[-1], np.zeros(3), state, clock.t, dt)
        rig.actuators.write_displacements(out.command.cables_mm)
        rig.slide.move_to(out.command.slide_mm, 50.0)
    finish_s = finish + j * dt  # first time the true tip is within 1 mm of the last node (capped +2 s)
    return {"gt_tip": np.array(gt_tip), "gt_theta": np.array(gt_theta), "cam_tip": np.array(cam_tip),
            "cam_theta": np.array(cam_theta), "tick_s": np.array(tick_s), "tick_cpu_s": np.array(tick_cpu_s),
            "finish_s": finish_s,
            "degraded": degraded, "desired": pts}


def _row(name: str, duration_s: float, mode: str, law: str, seeds, geometry) -> dict:
    traj = make_trajectory(name, geometry, duration_s=duration_s)
    runs = [run_trial(traj, mode=mode, law=law, seed=s, geometry=geometry) for s in seeds]
    des = np.stack([r["desired"] for r in runs])
    gt = rmse_table(des, np.stack([r["gt_tip"] for r in runs]), np.stack([r["gt_theta"] for r in runs]))
    cam = rmse_table(des, np.stack([r["cam_tip"] for r in runs]), np.stack([r["cam_theta"] for r in runs]))
    ticks = np.concatenate([r["tick_s"] for r in runs]) * 1e3
    return {"trajectory": name, "duration_s": duration_s, "mode": mode, "law": law if mode == "closed" else "open",
            "trials": len(seeds), "ground_truth": gt, "camera": cam,
            "finish_s": float(np.mean([r["finish_s"] for r in runs])),
            "tick_ms": ticks, "degraded_ticks": int(sum(d != "ok" for r in runs for d in r["degraded"]))}


class LegacyMarkerTracker(MarkerTracker):
    """The tracker before the one-pass labelling (commit 564e7ed): one connected-components
    pass per colour group over its whole ROI, the older per-blob depth code. Kept only as the
    speed baseline of :func:`stage_costs` (same frames, same process)."""

    def track(self, frame):
        from vertip.core.types import Measurement
        k = self.intrinsics or frame.intrinsics
        rgb, depth = frame.color_rgb, frame.depth_mm
        if rgb is None or rgb.ndim != 3 or depth is None or not (k.fx > 0 and k.fy > 0):
            return Measurement(t_s=frame.t_s, points_mm={}, pixel_uv={})
        h_img, w_img = rgb.shape[:2]
        rot, trans = self.camera_to_rcm[:3, :3], self.camera_to_rcm[:3, 3]
        points, pixels, full_hsv = {}, {}, []

        def hsv_full():
            if not full_hsv:
                full_hsv.append(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV))
            return full_hsv[0]

        groups = sorted(self._groups.items(), key=lambda g: len(g[1]))
        rois = {g: self._roi(names, w_img, h_img) for g, names in groups}
        boxes = np.array(list(rois.values()))
        ux0, uy0 = boxes[:, :2].min(axis=0)
        ux1, uy1 = boxes[:, 2:].max(axis=0)
        hsv_union = cv2.cvtColor(rgb[uy0:uy1, ux0:ux1], cv2.COLOR_RGB2HSV)
        if (ux1 - ux0) * (uy1 - uy0) >= w_img * h_img:
            full_hsv.append(hsv_union)
        for group, names in groups:
            spec = self.specs[names[0]]
            x0, y0, x1, y1 = rois[group]
            full = (x1 - x0) * (y1 - y0) >= w_img * h_img
            hsv = hsv_full() if full else hsv_union[y0 - uy0:y1 - uy0, x0 - ux0:x1 - ux0]
            found = self._find_legacy(depth, x0, y0, spec, len(names), k, hsv)
            lost = self._last_blobs < len(names) or any(self._misses.get(n, 0) >= self.max_roi_misses for n in names)
            if len(found) < len(names) and not full and lost:
                found = self._find_legacy(depth, 0, 0, spec, len(names), k, hsv_full())
            cand = [(uv, rot @ pc + trans, r) for uv, pc, r in found]
            assign = ({names[0]: cand[0]} if cand else {}) if len(names) == 1 else self._assign_pair(names, cand, points)
            for n in names:
                if n in assign:
                    uv, p, r = assign[n]
                    points[n], pixels[n] = p, uv
                    self._prev_uv[n], self._prev_r_px[n] = uv, r
                    self._misses[n] = 0
                else:
                    self._misses[n] = self._misses.get(n, 0) + 1
                    if self._misses[n] > self.max_roi_misses:
                        self._prev_uv.pop(n, None)
        return Measurement(t_s=frame.t_s, points_mm=points, pixel_uv=pixels)

    def _find_legacy(self, depth, x0, y0, spec, count, k, hsv):
        if hsv.size == 0:
            return []
        mask = cv2.inRange(hsv, spec.hsv_lo, spec.hsv_hi)
        n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        areas = stats[1:, cv2.CC_STAT_AREA]
        self._last_blobs = int(np.sum(areas >= self.min_area_px))
        if n <= 1:
            return []
        out = []
        droi = depth[y0:y0 + mask.shape[0], x0:x0 + mask.shape[1]]
        for i in np.argsort(-areas)[:count] + 1:
            if stats[i, cv2.CC_STAT_AREA] < self.min_area_px:
                continue
            uv = cents[i] + (x0, y0)
            pc = self._centre_legacy(droi, labels, i, stats[i], uv, x0, y0, spec, k)
            if pc is None:
                continue
            r_px = k.fx * spec.radius_mm / pc[2]
            if stats[i, cv2.CC_STAT_AREA] < self.min_fill * math.pi * r_px * r_px:
                self.partial_rejects += 1
                continue
            out.append((uv, pc, r_px))
        return out

    def _centre_legacy(self, depth_roi, labels, idx, stat, uv, x0, y0, spec, k):
        bx, by, bw, bh = stat[:4]
        vv, uu = np.nonzero(labels[by:by + bh, bx:bx + bw] == idx)
        z = depth_roi[by:by + bh, bx:bx + bw][vv, uu]
        ok = np.isfinite(z) & (z > self.depth_range_mm[0]) & (z < self.depth_range_mm[1])
        if int(ok.sum()) < self.min_depth_px:
            return None
        z = z[ok].astype(float)
        r_px = k.fx * spec.radius_mm / (_median(z) + 0.7 * spec.radius_mm)
        du = uu[ok] + bx + x0 - uv[0]
        dv = vv[ok] + by + y0 - uv[1]
        s2 = np.minimum((du * du + dv * dv) / (r_px * r_px), 1.0)
        d = _median(z + spec.radius_mm * np.sqrt(1.0 - s2))
        p = np.array([d * (uv[0] - k.cx) / k.fx, d * (uv[1] - k.cy) / k.fy, d])
        return p if np.all(np.isfinite(p)) else None


def _pcts(x_s) -> dict:
    a = np.asarray(x_s, float) * 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean()),
            "n": int(a.size)}


def stage_costs(geometry: RobotGeometry = DEFAULT_GEOMETRY, *, seed: int = 98, duration_s: float = 22.45) -> dict:
    """Thread-CPU ms per stage of one closed-loop tick (star, improved law, manual clock, one tick
    per reference node = 20 Hz): plant integration, sim render, tracker, the legacy tracker on the
    same frames (its ratio is the one like-for-like comparison; absolute ms depend on the load),
    estimator (with the controller's model markers) and controller."""
    clock = ManualClock()
    rig = make_sim_rig(geometry, scenario="paper", seed=seed, clock=clock, with_endoscope=False)
    rig.open_all()
    rig.actuators.set_torque(True)
    rig.slide.home()
    clock.t = 6.0
    traj = make_trajectory("star", geometry, duration_s=duration_s)
    ctrl = TipController(geometry, ControllerConfig())
    ctrl_open = TipController(geometry, ControllerConfig(mode="open"))
    tracker = MarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    legacy = LegacyMarkerTracker(rig.camera_to_rcm, intrinsics=rig.camera.intrinsics)
    est = TipEstimator(geometry)
    settle_to_start(rig, ctrl_open, traj, clock)
    ctrl.reset(ctrl_open.last_command.psi_rad, ctrl_open.last_command.slide_mm)
    dt = 1.0 / traj.rate_hz
    t_start = clock.t
    cost = {k: [] for k in ("plant", "render", "tracker", "tracker_legacy", "estimator", "controller")}
    max_diff_mm, same_markers, last_seq = 0.0, True, -1
    for k, (ref, vel) in enumerate(zip(traj.points_mm, traj.velocity_mm_s)):
        clock.t = t_start + k * dt
        c = time.thread_time()
        rig.world.advance()
        cost["plant"].append(time.thread_time() - c)
        c = time.thread_time()
        frame = rig.camera.latest()
        cost["render"].append(time.thread_time() - c)
        meas = None
        if frame is not None and frame.seq != last_seq:
            last_seq = frame.seq
            for which in (("tracker", "tracker_legacy") if k % 2 else ("tracker_legacy", "tracker")):
                c = time.thread_time()
                m = (tracker if which == "tracker" else legacy).track(frame)
                cost[which].append(time.thread_time() - c)
                if which == "tracker":
                    meas = m
                else:
                    m_old = m
            same_markers &= set(meas.points_mm) == set(m_old.points_mm)
            for n in set(meas.points_mm) & set(m_old.points_mm):
                max_diff_mm = max(max_diff_mm, float(np.max(np.abs(meas.points_mm[n] - m_old.points_mm[n]))))
        c = time.thread_time()
        state = est.update(meas, clock.t, model_points_mm=ctrl.model_markers_mm())
        cost["estimator"].append(time.thread_time() - c)
        c = time.thread_time()
        out = ctrl.update(ref, vel, state, clock.t, dt)
        cost["controller"].append(time.thread_time() - c)
        rig.actuators.write_displacements(out.command.cables_mm)
        rig.slide.move_to(out.command.slide_mm, 50.0)
    out = {name: _pcts(v) for name, v in cost.items()}
    new, old = np.asarray(cost["tracker"]), np.asarray(cost["tracker_legacy"])
    out["tracker_speedup_vs_legacy"] = {"mean": float(old.mean() / new.mean()),
                                        "p50": float(np.median(old) / np.median(new)),
                                        "p99": float(np.percentile(old, 99) / np.percentile(new, 99))}
    out["tracker_vs_legacy_max_diff_mm"] = max_diff_mm
    out["tracker_vs_legacy_same_markers"] = bool(same_markers)
    out["what"] = ("thread CPU ms per call, one tick per 20 Hz node; render = camera.latest() rendering on the caller's "
                   "thread (make_sim_rig(threaded_camera=True) moves it to the camera's own thread); tracker and "
                   "tracker_legacy only on ticks with a new frame, alternating which runs first")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--quick", action="store_true", help="1 trial, 2 rows (CI smoke)")
    parser.add_argument("--trials", type=int, default=4)
    parser.add_argument("--law", choices=("improved", "paper", "both"), default="both")
    parser.add_argument("--workers", type=int, default=2)


def _job(spec):
    return _row(*spec)


def run(args) -> dict:
    geometry = DEFAULT_GEOMETRY
    quick = bool(getattr(args, "quick", False))
    trials = 1 if quick else int(getattr(args, "trials", 4))
    law_arg = getattr(args, "law", "both")
    laws = ("improved", "paper") if law_arg == "both" else (law_arg,)
    seeds = tuple(range(trials))
    rows1 = ("oval", "square") if quick else TABLE_I
    rows2 = (11.25,) if quick else TABLE_II_S
    specs = []
    for name in rows1:
        for mode, law in [("open", "improved")] + [("closed", l) for l in laws]:
            specs.append((name, PAPER_DURATIONS_S[name], mode, law, seeds, geometry))
    for dur in rows2:
        for mode, law in [("open", "improved")] + [("closed", l) for l in laws]:
            specs.append(("star", dur, mode, law, seeds, geometry))
    t0 = time.perf_counter()
    workers = max(1, int(getattr(args, "workers", 2)))
    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            rows = list(ex.map(_job, specs))
    else:
        rows = [_job(s) for s in specs]
    for r in rows:
        r.pop("tick_ms")
    # compute time of one tick, measured alone in this process (the pool above shares the CPU)
    timing = run_trial(make_trajectory("star", geometry, duration_s=22.45), seed=99, preroll_s=0.0)
    wall, cpu = timing["tick_s"] * 1e3, timing["tick_cpu_s"] * 1e3
    for r in rows:
        if r["trajectory"] == "star":
            r["hardware_paper"] = dict(PAPER_TABLE_II[r["duration_s"]], source="hardware (paper Table II)")
        else:
            r["hardware_paper"] = dict(PAPER_TABLE_I[r["trajectory"]], source="hardware (paper Table I)")
    summary = _summary(rows, laws)
    summary["tick_ms"] = {"wall_p50": float(np.percentile(wall, 50)), "wall_p99": float(np.percentile(wall, 99)),
                          "cpu_p50": float(np.percentile(cpu, 50)), "cpu_p99": float(np.percentile(cpu, 99)),
                          "n": int(wall.size), "load_avg_1min": _load(),
                          "what": "tracker + estimator + controller (improved law) on a 640x480 RGB-D frame; "
                                  "cpu = thread CPU time, robust to other processes on the machine"}
    summary["target_tick_p99_le_5ms"] = summary["tick_ms"]["cpu_p99"] <= 5.0
    summary["stage_cpu_ms"] = stage_costs(geometry)
    summary["wall_s"] = time.perf_counter() - t0
    return {"scenario": "paper", "quick": quick, "trials": trials, "summary": summary, "rows": rows}


def _load() -> float | None:
    try:
        import os
        return float(os.getloadavg()[0])
    except OSError:
        return None


def _summary(rows, laws) -> dict:
    out = {}
    default_law = laws[0]
    worst = {}
    ratios = []
    for r in rows:
        key = (r["trajectory"], r["duration_s"])
        if r["mode"] == "open":
            worst.setdefault(key, {})["open"] = r["ground_truth"]
        else:
            worst.setdefault(key, {})[r["law"]] = r["ground_truth"]
    for key, d in worst.items():
        if "open" in d and default_law in d:
            ratios.append(d["open"]["norm_mm"] / max(d[default_law]["norm_mm"], 1e-9))
    closed = [d[default_law] for d in worst.values() if default_law in d]
    out["default_law"] = default_law
    out["closed_max_norm_mm"] = max(c["norm_mm"] for c in closed)
    out["closed_max_theta_deg"] = max(c["theta_deg"] for c in closed)
    out["min_open_over_closed"] = min(ratios) if ratios else None
    out["targets"] = {"norm_le_1mm": out["closed_max_norm_mm"] <= 1.0, "theta_le_1deg": out["closed_max_theta_deg"] <= 1.0,
                      "closed_3x_better": (min(ratios) >= 3.0) if ratios else False}
    return out
