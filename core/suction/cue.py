"""When to propose a re-plan to the operator, from one blood measurement (BloodMonitor).

Two cues: blood outside the planned region (new bleeding, spreading: ``outside_roi_mm2``) while
or after a run, and a run that ended with blood left. The proposal's seed is the pixel deepest
inside the largest remaining blood patch (full-frame pixels), so a plan seeded there starts in it.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

OUTSIDE_MM2 = 30.0  # blood outside the plan worth a new plan (about a 6 mm patch)
LEFT_MM2 = 30.0  # blood left after a run worth another pass
LEFT_FRACTION = 0.05


def deepest_point_px(mask: np.ndarray, scale: float) -> list[float] | None:
    """Full-frame pixel deepest inside the largest connected patch of ``mask`` (at ``scale``)."""
    m = np.asarray(mask, np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        return None
    big = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    dist = cv2.distanceTransform((labels == big).astype(np.uint8), cv2.DIST_L2, 3)
    v, u = np.unravel_index(int(np.argmax(dist)), dist.shape)
    return [float((u + 0.5) / scale - 0.5), float((v + 0.5) / scale - 0.5)]


def replan_cue(m: Any, *, run_ended: bool, frame_size: tuple[int, int], scale: float) -> dict[str, Any] | None:
    """``{reason_kind, reason, seed_px, area_mm2}`` or None when the plan still fits the field."""
    if m.outside_roi_mm2 >= OUTSIDE_MM2:
        kind, why = (
            "outside",
            f"{m.outside_roi_mm2:.0f} mm² of blood outside the planned region (bleeding or spreading)",
        )
    elif run_ended and m.area_mm2 >= LEFT_MM2 and m.remaining_fraction >= LEFT_FRACTION:
        kind, why = (
            "left",
            f"the run ended with {100 * m.remaining_fraction:.0f} % of the blood left ({m.area_mm2:.0f} mm²)",
        )
    else:
        return None
    seed = deepest_point_px(m.mask, scale)
    if seed is None:
        return None
    seed = [min(max(seed[0], 0.0), frame_size[0] - 1.0), min(max(seed[1], 0.0), frame_size[1] - 1.0)]
    return {"reason_kind": kind, "reason": why, "seed_px": seed, "area_mm2": round(float(m.area_mm2), 1)}
