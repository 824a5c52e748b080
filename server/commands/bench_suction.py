"""Suction planning benchmark: segmentation IoU (paper vs robust), coverage, path length, planning time,
simulated suction.

Scenes come from vertip.core.suction.scenes (ground-truth masks). A top-view camera
(D435-like intrinsics, 120 mm above the work plane) gives the homography. The simulated run
uses the pool model on the ground-truth mask and an ideal tip following the robust plan.
"""

from __future__ import annotations

import argparse
import os
import time
from typing import Any

import cv2
import numpy as np

from vertip.core.metrics import percentile


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    parser.add_argument("--scenes", type=int, default=50, help="number of 640x480 scenes (>= 50 for the report)")
    parser.add_argument("--big", type=int, default=5, help="number of 3840x2160 planning-time samples")
    parser.add_argument("--sim", type=int, default=8, help="number of simulated suction runs")
    parser.add_argument("--seed", type=int, default=0, help="first scene seed")
    parser.add_argument("--hard-seeds", type=int, default=3, help="seeds per kind of the hard segmentation set")
    parser.add_argument(
        "--live",
        default="pool,island,two_pools,bleed_10,bleed_20,pulsatile,spreading",
        help="field scenes for the live section (comma-separated; '' skips it)",
    )
    parser.add_argument("--live-t-max", type=float, default=90.0, help="live section: run time limit per mode, s")
    parser.add_argument("--stream-frames", type=int, default=60, help="frames read from the live stream (0 skips)")


def _stats(v) -> dict:
    a = np.asarray(v, float)
    return (
        {
            "mean": float(a.mean()),
            "min": float(a.min()),
            "p10": percentile(a, 10),
            "p50": float(np.median(a)),
            "max": float(a.max()),
        }
        if len(a)
        else {}
    )


def _plane_grid(hom, shape):
    h, w = shape
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    uv = np.column_stack([uu.ravel(), vv.ravel()])
    return hom.to_plane(uv).reshape(h, w, 2), hom.mm_per_px(uv).reshape(h, w)


def _gt_coverage(plan, gt: np.ndarray, grid, rho_max: float, radius_mm: float) -> float:
    """Fraction of reachable ground-truth blood pixels within the footprint radius of the sucking path."""
    xy, mmpp = grid
    reach = gt & (np.hypot(xy[..., 0], xy[..., 1]) <= rho_max)
    if not reach.any():
        return float("nan")
    canvas = np.full(gt.shape, 255, np.uint8)
    pts = np.round(plan.path_px * 16).astype(np.int32)
    for a, b, p in zip(pts[:-1], pts[1:], plan.piece[1:], strict=False):
        if p >= 0:
            cv2.line(canvas, tuple(int(v) for v in a), tuple(int(v) for v in b), 0, 1, cv2.LINE_8, shift=4)
    dist_px = cv2.distanceTransform(canvas, cv2.DIST_L2, 5)
    return float(np.mean(dist_px[reach] * mmpp[reach] <= radius_mm + 0.5 * mmpp[reach]))


def run(args: argparse.Namespace) -> dict:
    """Suction bench: segmentation IoU, coverage, path length (mm) and planning time (s) over generated scenes,
    simulated runs, live-field scenes and the stream; returns the JSON report."""
    from vertip.core.config import DEFAULT_GEOMETRY
    from vertip.core.ik import plane_reach_mm
    from vertip.core.suction import homography_from_pose, iou, plan_suction, segment_blood, top_view_pose
    from vertip.core.suction.pool import pool_from_image_mask
    from vertip.core.suction.scenes import make_scene
    from vertip.core.suction.sim import simulate_suction
    from vertip.core.types import D435_640x480, Intrinsics

    t_start = time.perf_counter()
    geom = DEFAULT_GEOMETRY
    z = geom.work_plane_z_mm
    rho_max = plane_reach_mm(geom, z).rho_max_mm
    r, t = top_view_pose(120.0, z)
    hom = homography_from_pose(D435_640x480, r, t, z)
    iou_paper, iou_robust, cov, cov_gt, length, t_plan, reach_frac, excursion, fallback = (
        [],
        [],
        [],
        [],
        [],
        [],
        [],
        [],
        [],
    )
    scenes, plans, c_plan, c_big = [], [], [], []
    over, over_paper = [], []
    grid = _plane_grid(hom, (480, 640))
    for k in range(args.scenes):
        sc = make_scene(args.seed + k)
        iou_paper.append(iou(segment_blood(sc.image_rgb, method="paper"), sc.mask_gt))
        t0, c0 = time.perf_counter(), time.process_time()
        plan = plan_suction(sc.image_rgb, homography=hom, geometry=geom)  # robust, all blood
        t_plan.append(time.perf_counter() - t0)
        c_plan.append(time.process_time() - c0)
        iou_robust.append(iou(plan.mask, sc.mask_gt))  # the plan's mask is the robust segmentation
        cov.append(plan.coverage)
        over.append(plan.path_over_blood)
        paper_plan = plan_suction(sc.image_rgb, homography=hom, geometry=geom, stay_in_blood=False)
        over_paper.append(paper_plan.path_over_blood)
        cov_gt.append(_gt_coverage(plan, sc.mask_gt, grid, rho_max, float(plan.footprint_mm or 0.0) / 2))
        length.append(plan.path_length_mm)
        reach_frac.append(plan.reachable_fraction)
        excursion.append(plan.max_excursion_mm)
        fallback.append(plan.smoothing["linear"] / max(1, plan.smoothing["spans"]))
        if k < args.sim:
            scenes.append(sc)
            plans.append(plan)
    big_k = Intrinsics(width=3840, height=2160, fx=3690.0, fy=3690.0, cx=1920.0, cy=1080.0)
    hom_big = homography_from_pose(big_k, r, t, z)
    t_big = []
    for k in range(args.big):
        base = make_scene(args.seed + 1000 + k, (960, 540))
        img = cv2.resize(base.image_rgb, (3840, 2160), interpolation=cv2.INTER_LINEAR)
        t0, c0 = time.perf_counter(), time.process_time()
        plan_suction(img, homography=hom_big, geometry=geom)
        t_big.append(time.perf_counter() - t0)
        c_big.append(time.process_time() - c0)
    removed, band, immersed, durations, t_sim = [], [], [], [], []
    for sc, plan in zip(scenes, plans, strict=False):
        pool = pool_from_image_mask(sc.mask_gt, hom, initial_height_mm=3.0)
        t0 = time.perf_counter()
        res = simulate_suction(plan, pool, dt_s=0.05)
        t_sim.append(time.perf_counter() - t0)
        removed.append(res.fraction_removed)
        band.append(res.fraction_in_band)
        immersed.append(res.fraction_immersed)
        durations.append(res.duration_s)
    ir, ip = np.mean(iou_robust), np.mean(iou_paper)
    out: dict[str, Any] = {
        "scenes": args.scenes,
        "segmentation_iou": {"paper": _stats(iou_paper), "robust": _stats(iou_robust)},
        "coverage_of_reachable_segmented_region": _stats(cov),
        "path_over_blood_fraction": {"in_blood": _stats(over), "paper_algorithm2": _stats(over_paper)},
        "coverage_of_reachable_ground_truth": _stats(cov_gt),
        "reachable_fraction": _stats(reach_frac),
        "path_length_mm": _stats(length),
        "max_excursion_outside_region_mm": _stats(excursion),
        "linear_fallback_span_fraction": _stats(fallback),
        "plan_time_s": {
            "640x480_p50": float(np.median(t_plan)),
            "640x480_max": float(np.max(t_plan)),
            "3840x2160_p50": float(np.median(t_big)) if t_big else None,
            "3840x2160_max": float(np.max(t_big)) if t_big else None,
            "cpu_640x480_p50": float(np.median(c_plan)),
            "cpu_3840x2160_p50": float(np.median(c_big)) if c_big else None,
            "load_average_1min": os.getloadavg()[0],
        },
        "simulated_suction": {
            "runs": len(removed),
            "fraction_removed": _stats(removed),
            "fraction_in_band_while_achievable": _stats(band),
            "fraction_of_run_immersed": _stats(immersed),
            "duration_s": _stats(durations),
            "note": "band 0.25-2.0 mm under the local surface, counted while the pump runs and the liquid is "
            "deep enough for it (>= floor margin 0.5 mm + 0.25 mm); 3 mm initial depth, 80 mL/min",
        },
        "targets": {
            "robust_iou>=0.90": bool(ir >= 0.90),
            "robust_better_than_paper": bool(ir > ip),
            "coverage>=0.98": bool(np.min(cov) >= 0.98),
            "path_over_blood>=0.98": bool(np.min(over) >= 0.98),
            "in_band>=0.95": bool(len(band) == 0 or np.nanmin(band) >= 0.95),
            "removed>=0.95": bool(len(removed) == 0 or np.min(removed) >= 0.95),
        },
    }
    out["hard_segmentation"] = _hard_set(args.hard_seeds)
    out["targets"]["hard_set_iou>=0.90_every_scene"] = out["hard_segmentation"]["min_iou"] >= 0.90
    from vertip.server.commands.bench_live import live_scenes, stream_stats

    field_scenes = [s for s in args.live.split(",") if s]
    if field_scenes:
        live: dict[str, Any] = {
            "scenes": live_scenes(field_scenes, t_max_s=args.live_t_max),
            "note": "nozzle follows the commanded path through a 0.08 s lag on the field model (core/suction/"
            "live.py), not the product's control step; both modes use the robust segmentation via "
            "BloodMonitor; immersion_fraction: of all pump-on time, the share with the opening under the "
            "liquid's surface (mean over the opening, field depth map) and above the tissue (truth grades)",
        }
        if args.stream_frames > 0:
            live["stream"] = stream_stats(args.stream_frames)
        out["live"] = live
        rows = live["scenes"].values()
        out["targets"].update(
            {
                "live_path_over_blood>=0.98": all((r["live"]["path_over_blood_fraction"] or 0) >= 0.98 for r in rows),
                "live_coverage>=0.98": all((r["live"]["coverage_fraction"] or 0) >= 0.98 for r in rows),
                "live_clears_every_scene": all(r["live"]["time_to_clear_s"] is not None for r in rows),
                "paper_single_pass_fails_with_inflow": all(
                    r["paper"]["time_to_clear_s"] is None
                    for k, r in live["scenes"].items()
                    if k.startswith(("bleed", "puls", "spread"))
                ),
                "live_zero_tissue_contacts": all(r["live"]["tissue_contacts"] == 0 for r in rows),
                "live_immersion>=0.95": all((r["live"]["immersion_fraction"] or 0) >= 0.95 for r in rows),
            }
        )
        if "stream" in live:
            out["targets"]["stream_fps>=10"] = (live["stream"]["fps"] or 0) >= 10
            out["targets"]["stream_latency_p95<150ms"] = (live["stream"]["latency_p95_ms"] or 1e9) < 150
    out["bench_time_s"] = time.perf_counter() - t_start
    return out


def _hard_set(seeds: int) -> dict:
    """IoU of the robust and paper segmentations on every scene of scene_set (blood-free scenes:
    1 - falsely found fraction of the image)."""
    from vertip.core.suction import iou, segment_blood
    from vertip.core.suction.scene_set import scene_set

    rows = {}
    for name, sc in scene_set(seeds):
        r = segment_blood(sc.image_rgb)
        p = segment_blood(sc.image_rgb, method="paper")
        score = (lambda m: iou(m, sc.mask_gt)) if sc.mask_gt.any() else (lambda m: 1.0 - float(m.mean()))  # noqa: B023
        rows[name] = {"robust": round(score(r), 4), "paper": round(score(p), 4)}
    vals = [v["robust"] for v in rows.values()]
    return {
        "per_scene": rows,
        "min_iou": float(min(vals)),
        "mean_iou": float(np.mean(vals)),
        "paper_min_iou": float(min(v["paper"] for v in rows.values())),
    }
