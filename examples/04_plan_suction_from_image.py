"""Plan suction from an image: segment the blood, map it to the work plane, sweep it.

A synthetic endoscope image (``make_scene``) stands in for a photo; the camera looks straight
down from 120 mm above the work plane, which gives the image -> plane homography. Pass a
PNG/JPEG path to plan on your own image with the same (assumed) camera pose.

    python examples/04_plan_suction_from_image.py [image.png]
"""

from __future__ import annotations

import sys
from pathlib import Path

from vertip.core import DEFAULT_GEOMETRY, Intrinsics
from vertip.core.suction import decode_image, homography_from_pose, plan_suction, top_view_pose
from vertip.core.suction.scenes import make_scene


def main(argv: list[str]) -> None:
    g = DEFAULT_GEOMETRY
    image = decode_image(Path(argv[0]).read_bytes()) if argv else make_scene(4).image_rgb
    h_px, w_px = image.shape[:2]
    k = Intrinsics(w_px, h_px, fx=0.95 * w_px, fy=0.95 * w_px, cx=w_px / 2, cy=h_px / 2)
    r_cam, t_cam_mm = top_view_pose(120.0, g.work_plane_z_mm)  # camera above the plane, RCM frame
    hom = homography_from_pose(k, r_cam, t_cam_mm, g.work_plane_z_mm)

    plan = plan_suction(image, homography=hom, geometry=g)
    path_mm = plan.robot_path_mm()  # (N, 3) RCM mm on the work plane, all within reach
    print(
        f"blood region {plan.region_area_mm2:.0f} mm^2 ({plan.region_area_px} px), "
        f"reachable {100 * plan.reachable_fraction:.0f} %, covered {100 * plan.coverage:.0f} %"
    )
    print(
        f"sweep: {len(path_mm)} points, {plan.path_length_mm:.0f} mm long, "
        f"row spacing {plan.row_spacing_mm:.2f} mm, about {plan.estimated_time_s:.0f} s"
    )


if __name__ == "__main__":
    main(sys.argv[1:])
