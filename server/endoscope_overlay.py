"""Overlays drawn into the live endoscope view (BGR, in place)."""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

REGION_BGR = (255, 255, 0)  # cyan: planned region boundary
PATH_BGR = (0, 200, 255)  # amber: path ahead
DONE_BGR = (90, 90, 90)  # grey: path travelled
TIP_BGR = (0, 255, 0)
BLOOD_BGR = (255, 0, 255)  # magenta: measured blood outline


def _contours(mask: np.ndarray, size: tuple[int, int]) -> list[np.ndarray]:
    m = mask.astype(np.uint8)
    if (m.shape[1], m.shape[0]) != size:
        m = cv2.resize(m, size, interpolation=cv2.INTER_NEAREST)
    cs, _ = cv2.findContours(m, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    return list(cs)


def draw_overlays(
    bgr: np.ndarray,
    *,
    plan: dict[str, Any] | None,
    t_run_s: float | None,
    tip_px: np.ndarray | None,
    measurement: Any,
    monitor: Any,
) -> float | None:
    """Region boundary, path (travelled part greyed), tip marker, measured blood and its text.
    Returns the progress along the path in [0, 1] (None without a running plan)."""
    h, w = bgr.shape[:2]
    progress = None
    if plan is not None:
        if plan.get("mask") is not None:
            cv2.drawContours(bgr, _contours(np.asarray(plan["mask"]), (w, h)), -1, REGION_BGR, 1, cv2.LINE_AA)
        pts = np.asarray(plan.get("path_px") or [], float).reshape(-1, 2)
        if len(pts) > 1:
            pts16 = np.round(pts * 16).astype(np.int32)
            k = 0
            t = plan.get("path_t_s")
            if t_run_s is not None and t is not None and len(t) == len(pts):
                k = int(np.searchsorted(np.asarray(t, float), float(t_run_s)))
                progress = float(min(1.0, t_run_s / max(float(t[-1]), 1e-9)))
            if k > 1:
                cv2.polylines(bgr, [pts16[:k].reshape(-1, 1, 2)], False, DONE_BGR, 1, cv2.LINE_AA, 4)
            if k < len(pts) - 1:
                cv2.polylines(bgr, [pts16[max(0, k - 1) :].reshape(-1, 1, 2)], False, PATH_BGR, 1, cv2.LINE_AA, 4)
    if measurement is not None:
        cv2.drawContours(bgr, _contours(np.asarray(measurement.mask), (w, h)), -1, BLOOD_BGR, 1, cv2.LINE_AA)
        txt = f"blood {measurement.area_mm2:.0f} mm2  remaining {100 * measurement.remaining_fraction:.0f}%" + (
            "" if progress is None else f"  path {100 * progress:.0f}%"
        )
        cv2.putText(bgr, txt, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(bgr, txt, (8, h - 10), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    if tip_px is not None and np.all(np.isfinite(tip_px)):
        u, v = int(round(tip_px[0])), int(round(tip_px[1]))
        cv2.drawMarker(bgr, (u, v), TIP_BGR, cv2.MARKER_CROSS, 18, 2)
    return progress
