"""Speed baseline of ``vertip bench tracking``: the tracker before the one-pass labelling.

Not product code: the console never runs it. ``stage_costs`` times it on the same frames as the
product's tracker (same process, alternating order) for a like-for-like speed ratio, and the
test of the one-pass tracker checks both agree.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from vertip.core.tracking import MarkerTracker, _median


class LegacyMarkerTracker(MarkerTracker):
    """The tracker before the one-pass labelling (commit 564e7ed): one connected-components
    pass per colour group over its whole ROI, the older per-blob depth code. Kept only as the
    speed baseline of ``bench_tracking.stage_costs`` (same frames, same process)."""

    def track(self, frame):
        """Marker positions (RCM frame, mm) and pixels (image px) in one RGB-D frame, the old way; empty when the frame
        has no colour, depth or intrinsics."""
        from vertip.core.types import Measurement

        k = self.intrinsics or frame.intrinsics
        rgb, depth = frame.color_rgb, frame.depth_mm
        if rgb is None or rgb.ndim != 3 or depth is None or not (k.fx > 0 and k.fy > 0):
            return Measurement(t_s=frame.t_s, points_mm={}, pixel_uv={})
        h_img, w_img = rgb.shape[:2]
        rot, trans = self.camera_to_rcm[:3, :3], self.camera_to_rcm[:3, 3]
        points: dict[str, np.ndarray] = {}
        pixels: dict[str, np.ndarray] = {}
        full_hsv: list[np.ndarray] = []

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
            hsv = hsv_full() if full else hsv_union[y0 - uy0 : y1 - uy0, x0 - ux0 : x1 - ux0]
            found = self._find_legacy(depth, x0, y0, spec, len(names), k, hsv)
            lost = self._last_blobs < len(names) or any(self._misses.get(n, 0) >= self.max_roi_misses for n in names)
            if len(found) < len(names) and not full and lost:
                found = self._find_legacy(depth, 0, 0, spec, len(names), k, hsv_full())
            cand = [(uv, rot @ pc + trans, r) for uv, pc, r in found]
            assign = (
                ({names[0]: cand[0]} if cand else {}) if len(names) == 1 else self._assign_pair(names, cand, points)
            )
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
        droi = depth[y0 : y0 + mask.shape[0], x0 : x0 + mask.shape[1]]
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
        vv, uu = np.nonzero(labels[by : by + bh, bx : bx + bw] == idx)
        z = depth_roi[by : by + bh, bx : bx + bw][vv, uu]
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
