"""Kinematics and verticalised IK, no robot and no server.

Solve the verticalised-tip IK for one of the paper's trajectories, check it with forward
kinematics (tip on target, tip axis vertical), turn the configuration into cable
displacements, and see an out-of-reach target refused (or projected, when asked).

    python examples/01_kinematics_ik.py
"""

from __future__ import annotations

import numpy as np

from vertip.core import (
    DEFAULT_GEOMETRY,
    UnreachableError,
    cables_from_config,
    forward,
    ik_vertical,
    make_trajectory,
    plane_reach_mm,
)


def main() -> None:
    g = DEFAULT_GEOMETRY
    traj = make_trajectory("oval", g)  # (N, 3) mm in the RCM frame, on the work plane
    sol = ik_vertical(g, traj.points_mm)  # refuses unreachable targets (none here)
    pose = forward(g, sol.psi_rad, sol.h_mm)
    err_mm = np.linalg.norm(pose.tip_mm - traj.points_mm, axis=-1)
    print(
        f"oval: {len(traj.points_mm)} points, max |FK(IK(p)) - p| = {err_mm.max():.2e} mm, "
        f"max tip angle = {float(np.max(pose.tip_angle_deg)):.2e} deg"
    )
    q_mm = cables_from_config(g, sol.psi_rad[0])
    print(
        f"first point: psi = {np.round(sol.psi_rad[0], 4).tolist()} rad, h = {float(sol.h_mm[0]):.2f} mm, "
        f"cables = {np.round(q_mm, 3).tolist()} mm"
    )

    reach = plane_reach_mm(g, g.work_plane_z_mm)
    far = [reach.rho_max_mm + 5.0, 0.0, g.work_plane_z_mm]
    try:
        ik_vertical(g, [traj.points_mm[0], far])
    except UnreachableError as exc:
        print(f"refused: {exc}")
    projected = ik_vertical(g, far, project=True)
    print(
        f"projected instead: tip {np.round(projected.tip_mm, 2).tolist()} mm, "
        f"{float(projected.projection_mm):.2f} mm from the target"
    )


if __name__ == "__main__":
    main()
