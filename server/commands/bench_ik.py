"""IK speed and accuracy: the paper's Algorithm 1 against the exact verticalised IK."""

from __future__ import annotations

import argparse
import time

import numpy as np


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add this bench's command-line options to ``p``."""
    p.add_argument("--repeats", type=int, default=5, help="timing repeats (best of)")


def _best(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def run(args: argparse.Namespace) -> dict:
    """Time the IK solvers (Algorithm 1, batched exact, per-point) on the paper trajectories (RCM frame, mm); best of
    ``--repeats``, times in s."""
    from vertip.core.config import DEFAULT_GEOMETRY as g
    from vertip.core.ik import PointIK, ik_vertical
    from vertip.core.ik_paper import PointCloudLibrary, algorithm1
    from vertip.core.kinematics import forward
    from vertip.core.trajectories import TRAJECTORY_NAMES, make_trajectory

    pts = np.concatenate([make_trajectory(n, g).points_mm for n in TRAJECTORY_NAMES if n != "polytechnic"])
    pts_alg1 = pts[:600]  # Algorithm 1 is slow: time it on a subset, per point
    t_lib0 = time.perf_counter()
    lib = PointCloudLibrary.generate(g)
    lib_s = time.perf_counter() - t_lib0
    repeats = max(1, args.repeats)
    alg1_s = _best(lambda: algorithm1(g, lib, pts_alg1), min(repeats, 3))
    exact_s = _best(lambda: ik_vertical(g, pts, project=True), repeats)
    single = PointIK(g)
    sub = pts[:2000].tolist()
    single_s = _best(lambda: [single.solve(x, y, z) for x, y, z in sub], repeats)

    res_alg1 = algorithm1(g, lib, pts_alg1)
    err_alg1 = np.linalg.norm(forward(g, res_alg1.psi_rad, res_alg1.h_mm).tip_mm - pts_alg1, axis=1)
    res = ik_vertical(g, pts, project=True)
    err_exact = np.linalg.norm(forward(g, res.psi_rad, res.h_mm).tip_mm - pts, axis=1)[res.reachable]
    single_sol = np.array([single.solve(*p) for p in pts[:200]])
    single_err = float(
        np.max(np.linalg.norm(forward(g, single_sol[:, :4], single_sol[:, 4]).tip_mm - pts[:200], axis=1))
    )
    alg1_us = alg1_s / len(pts_alg1) * 1e6
    exact_us = exact_s / len(pts) * 1e6
    single_us = single_s / len(sub) * 1e6
    return {
        "points": int(len(pts)),
        "alg1_points_timed": int(len(pts_alg1)),
        "library_points": int(len(lib.points_mm)),
        "library_generation_s": lib_s,
        "alg1_us_per_point": alg1_us,
        "exact_us_per_point": exact_us,
        "exact_single_us": single_us,
        "speedup": alg1_us / exact_us,
        "single_speedup": alg1_us / single_us,
        "alg1_max_error_mm": float(err_alg1.max()),
        "alg1_rms_error_mm": float(np.sqrt(np.mean(err_alg1**2))),
        "exact_max_error_mm": float(err_exact.max()),
        "exact_single_max_error_mm": single_err,
        "paper_reported_us_per_point": 1250.0,
        "targets": {"speedup": ">= 1000", "single_speedup": ">= 50", "exact_max_error_mm": "<= 1e-6"},
    }
