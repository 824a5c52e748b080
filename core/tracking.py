"""Colour-marker tracker on RGB-D frames (real D435 or simulated), Section IV-A.

Per colour group: HSV threshold inside a region of interest around the previous pixel position
(full frame when lost), connected components, sub-pixel centroid (first moments of the blob),
robust depth, deprojection with the intrinsics, transform to the RCM frame with H (camera_to_rcm).

Markers are spheres/beads of known radius r. The depth camera sees their surface, so each blob
pixel i at normalised distance s_i = |uv_i - uv_c| / R_px from the centroid gives its own estimate
of the centre depth  D_i = z_i + r sqrt(1 - s_i^2);  the median of D_i is robust to holes, speckle
and partial occlusion by the tube (a single pixel or a plain median would sit ~0.7 r too near).

Colours (OpenCV HSV, H in 0..180): seg1_tip green H 50-80, seg2_tip magenta H 140-165, tip
markers blue H 103-127 (two blobs: tip_marker_1 is the one nearer seg2_tip, the proximal one). The
mount's fixed reference bead (yellow-orange H 12-32, core/markers.py) is tracked by a tracker of its
own, a few times a second (core/reference.py), so it never widens the robot's region of interest.
Θ = angle between marker_1 -> marker_2 and +z (Section IV-A): :func:`tip_angle_from_markers_deg`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .errors import InvalidInputError
from .markers import DEFAULT_MARKER_LAYOUT, MarkerSpec
from .types import Frame, Intrinsics, Measurement

# a colour's mask cropped to its pixels: (x, y) offset in the image (px) and the mask
_Box = tuple[int, int, np.ndarray]
# connected components of one box: (x, y, labels view, stats, centroids, component ids)
_Labelled = tuple[int, int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
# one bead: centroid (u, v) px, centre (mm, camera or RCM frame), apparent radius px
_Blob = tuple[np.ndarray, np.ndarray, float]

# the layout lives in the robot config (core/markers.py); these names stay for the callers
DEFAULT_MARKER_SPECS: dict[str, MarkerSpec] = DEFAULT_MARKER_LAYOUT.spec_dict()


def tip_angle_from_markers_deg(p1_mm: np.ndarray, p2_mm: np.ndarray) -> float:
    """Θ = atan2(|d|_xy, d_z) with d = marker_2 - marker_1 (RCM frame, +z toward the surface)."""
    d = np.asarray(p2_mm, float) - np.asarray(p1_mm, float)
    return float(np.degrees(math.atan2(math.hypot(d[0], d[1]), d[2])))


def _median(x: np.ndarray) -> float:
    """Median via partition (np.median's NaN checks cost more than the sort on small blobs)."""
    n = x.size
    k = n // 2
    p = np.partition(x, (k - 1, k) if n % 2 == 0 else k)
    return float(0.5 * (p[k - 1] + p[k])) if n % 2 == 0 else float(p[k])


def _colour_box(hsv: np.ndarray, spec: MarkerSpec, x0: int, y0: int) -> _Box | None:
    """Threshold one colour in an HSV region at image offset (x0, y0) and crop the mask to the
    bounding box of its pixels -> (x, y, mask) in image pixels, or None if the colour is absent."""
    if hsv.size == 0:
        return None
    mask = cv2.inRange(hsv, spec.hsv_lo, spec.hsv_hi)
    mx, my, mw, mh = cv2.boundingRect(mask)
    if mw == 0 or mh == 0:
        return None
    return x0 + mx, y0 + my, mask[my : my + mh, mx : mx + mw]


def _label_boxes(boxes: list[_Box | None]) -> list[_Labelled | None]:
    """Connected components (8-connectivity) of several mask boxes in one pass: they are stacked
    on one canvas with a zero row between them, so no component crosses from one box to another.
    Per box -> (x, y, labels view, stats, centroids, ids), or None: the box's components are
    ``ids`` in the labels view, with their rows of stats and centroids in box coordinates."""
    present = [b for b in boxes if b is not None]
    if not present:
        return [None] * len(boxes)
    width = max(m.shape[1] for _, _, m in present)
    height = sum(m.shape[0] for _, _, m in present) + len(present) - 1
    canvas = np.zeros((height, width), np.uint8)
    tops, row = [], 0
    for _, _, m in present:
        canvas[row : row + m.shape[0], : m.shape[1]] = m
        tops.append(row)
        row += m.shape[0] + 1
    _, labels, stats, cents = cv2.connectedComponentsWithStats(canvas, connectivity=8)
    slot = np.searchsorted(np.array(tops), stats[1:, cv2.CC_STAT_TOP], side="right") - 1
    out: list[_Labelled | None] = []
    j = 0
    for b in boxes:
        if b is None:
            out.append(None)
            continue
        x, y, m = b
        top = tops[j]
        ids = np.flatnonzero(slot == j) + 1
        st, ce = stats[ids], cents[ids]
        st[:, cv2.CC_STAT_TOP] -= top
        ce[:, 1] -= top
        out.append((x, y, labels[top : top + m.shape[0], : m.shape[1]], st, ce, ids))
        j += 1
    return out


def _check_h(h: np.ndarray) -> np.ndarray:
    h = np.asarray(h, dtype=float)
    if h.shape != (4, 4) or not np.all(np.isfinite(h)):
        raise InvalidInputError("camera_to_rcm must be a finite 4x4 homogeneous matrix")
    if not np.allclose(h[:3, :3] @ h[:3, :3].T, np.eye(3), atol=1e-3) or not np.allclose(h[3], (0, 0, 0, 1)):
        raise InvalidInputError("camera_to_rcm rotation must be orthonormal with last row (0,0,0,1)")
    return h


class MarkerTracker:
    """Stateful only in its ROI memory (previous pixel position per marker); otherwise pure."""

    def __init__(
        self,
        camera_to_rcm: np.ndarray,
        *,
        intrinsics: Intrinsics | None = None,
        specs: dict[str, MarkerSpec] | None = None,
        roi_margin_px: int = 36,
        min_area_px: int = 6,
        min_depth_px: int = 5,
        depth_range_mm: tuple[float, float] = (100.0, 1500.0),
        min_fill: float = 0.6,
    ):
        self.camera_to_rcm = _check_h(camera_to_rcm)
        self.intrinsics = intrinsics
        self.specs = dict(specs or DEFAULT_MARKER_SPECS)
        self.roi_margin_px = int(roi_margin_px)
        self.min_area_px = int(min_area_px)
        self.min_depth_px = int(min_depth_px)
        self.depth_range_mm = depth_range_mm
        self.min_fill = float(min_fill)  # blob area / expected disc area; below: partly hidden, dropped
        self.partial_rejects = 0
        self._groups: dict[str, list[str]] = {}
        for name, spec in self.specs.items():
            self._groups.setdefault(spec.group, []).append(name)
        self._prev_uv: dict[str, np.ndarray] = {}
        self._prev_r_px: dict[str, float] = {}
        self._misses: dict[str, int] = {}
        self.max_roi_misses = 3

    def reset(self) -> None:
        """Forget the previous frame's regions of interest: the next frame is searched in full."""
        self._misses.clear()
        self._prev_uv.clear()
        self._prev_r_px.clear()

    # ---- helpers ------------------------------------------------------------------------
    def _roi(self, names: list[str], w: int, h: int) -> tuple[int, int, int, int]:
        prev = self._prev_uv
        if not all(n in prev for n in names):
            return 0, 0, w, h
        us = [float(prev[n][0]) for n in names]
        vs = [float(prev[n][1]) for n in names]
        m = self.roi_margin_px + max(self._prev_r_px.get(n, 10.0) for n in names) * 2
        x0, y0 = math.floor(min(us) - m), math.floor(min(vs) - m)
        x1, y1 = math.ceil(max(us) + m), math.ceil(max(vs) + m)
        return max(0, x0), max(0, y0), min(w, x1), min(h, y1)

    def _centre(
        self,
        depth_roi: np.ndarray,
        labels: np.ndarray,
        idx: int,
        stat: np.ndarray,
        uv: np.ndarray,
        x0: int,
        y0: int,
        spec: MarkerSpec,
        k: Intrinsics,
    ) -> np.ndarray | None:
        bx, by, bw, bh = stat  # plain ints (the caller passes the stats row as a list)
        sub_z = depth_roi[by : by + bh, bx : bx + bw]
        lo, hi = self.depth_range_mm
        # blob pixels with a valid depth (the comparisons are False for NaN, so no isfinite)
        valid = labels[by : by + bh, bx : bx + bw] == idx
        valid &= sub_z > lo
        valid &= sub_z < hi
        vv, uu = np.nonzero(valid)
        if vv.size < self.min_depth_px:
            return None
        z = sub_z[vv, uu].astype(float)
        r = spec.radius_mm
        d0 = _median(z) + 0.7 * r
        r_px = k.fx * r / d0
        u, v = float(uv[0]), float(uv[1])
        du = uu - (u - bx - x0)
        dv = vv - (v - by - y0)
        s2 = du * du
        s2 += dv * dv
        s2 *= 1.0 / (r_px * r_px)
        np.minimum(s2, 1.0, out=s2)
        np.subtract(1.0, s2, out=s2)
        np.sqrt(s2, out=s2)
        s2 *= r
        s2 += z
        d = _median(s2)
        px, py = d * (u - k.cx) / k.fx, d * (v - k.cy) / k.fy
        if not (math.isfinite(px) and math.isfinite(py) and math.isfinite(d)):
            return None  # never hand on a non-finite point
        return np.array([px, py, d])

    # ---- public -------------------------------------------------------------------------
    def track(self, frame: Frame) -> Measurement:
        """Find the markers in one RGB-D frame; positions in the RCM frame (mm), per-marker validity."""
        k = self.intrinsics or frame.intrinsics
        rgb, depth = frame.color_rgb, frame.depth_mm
        if rgb is None or rgb.ndim != 3 or depth is None or not (k.fx > 0 and k.fy > 0):
            return Measurement(t_s=frame.t_s, points_mm={}, pixel_uv={})
        h_img, w_img = rgb.shape[:2]
        rot, trans = self.camera_to_rcm[:3, :3], self.camera_to_rcm[:3, 3]
        points: dict[str, np.ndarray] = {}
        pixels: dict[str, np.ndarray] = {}
        full_hsv: list[np.ndarray] = []  # converted once per frame, only if some group is lost

        def hsv_full() -> np.ndarray:
            if not full_hsv:
                full_hsv.append(cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV))
            return full_hsv[0]

        groups = sorted(self._groups.items(), key=lambda g: len(g[1]))
        rois = {g: self._roi(names, w_img, h_img) for g, names in groups}
        rv = list(rois.values())
        ux0, uy0 = min(b[0] for b in rv), min(b[1] for b in rv)
        ux1, uy1 = max(b[2] for b in rv), max(b[3] for b in rv)
        hsv_union = cv2.cvtColor(rgb[uy0:uy1, ux0:ux1], cv2.COLOR_RGB2HSV)  # one conversion per frame
        if (ux1 - ux0) * (uy1 - uy0) >= w_img * h_img:
            full_hsv.append(hsv_union)
        # one labelling pass over the boxes around every group's colour pixels (one OpenCV call:
        # its per-call thread dispatch, not the pixels, is the cost on these small boxes)
        boxes, fulls = [], []
        for group, names in groups:
            x0, y0, x1, y1 = rois[group]
            full = (x1 - x0) * (y1 - y0) >= w_img * h_img
            hsv = hsv_full() if full else hsv_union[y0 - uy0 : y1 - uy0, x0 - ux0 : x1 - ux0]
            boxes.append(_colour_box(hsv, self.specs[names[0]], x0, y0))
            fulls.append(full)
        labelled = _label_boxes(boxes)
        for (_group, names), lab, full in zip(groups, labelled, fulls, strict=True):
            spec = self.specs[names[0]]
            found, blobs = self._blobs(lab, depth, spec, len(names), k)
            lost = blobs < len(names) or any(self._misses.get(n, 0) >= self.max_roi_misses for n in names)
            # search everywhere if the colour left the ROI (not if a bead is there but partly hidden)
            if len(found) < len(names) and not full and lost:
                lab = _label_boxes([_colour_box(hsv_full(), spec, 0, 0)])[0]
                found, _ = self._blobs(lab, depth, spec, len(names), k)
            cand = [(uv, rot @ pc + trans, r) for uv, pc, r in found]
            if len(names) == 1:
                assign = {names[0]: cand[0]} if cand else {}
            else:
                assign = self._assign_pair(names, cand, points)
            for n in names:
                if n in assign:
                    uv, p, r = assign[n]
                    points[n], pixels[n] = p, uv
                    self._prev_uv[n], self._prev_r_px[n] = uv, r
                    self._misses[n] = 0
                else:  # keep the ROI for a few frames (brief occlusion), then search the full frame
                    self._misses[n] = self._misses.get(n, 0) + 1
                    if self._misses[n] > self.max_roi_misses:
                        self._prev_uv.pop(n, None)
        return Measurement(t_s=frame.t_s, points_mm=points, pixel_uv=pixels)

    def _blobs(
        self, lab: _Labelled | None, depth: np.ndarray, spec: MarkerSpec, count: int, k: Intrinsics
    ) -> tuple[list[_Blob], int]:
        """The ``count`` largest whole beads of one labelled box -> ([(uv, p_cam, r_px)], blob count)."""
        if lab is None:
            return [], 0
        x0, y0, labels, stats, cents, ids = lab
        areas = stats[:, cv2.CC_STAT_AREA].tolist()
        blobs = sum(a >= self.min_area_px for a in areas)
        if blobs == 0:
            return [], 0
        droi = depth[y0 : y0 + labels.shape[0], x0 : x0 + labels.shape[1]]
        out: list[_Blob] = []
        # the largest first; equal areas in label order (a stable sort, as np.argsort(kind="stable"))
        for j in sorted(range(len(areas)), key=lambda i: -areas[i])[:count]:
            if areas[j] < self.min_area_px:
                continue
            uv = cents[j] + (x0, y0)
            pc = self._centre(droi, labels, int(ids[j]), stats[j, :4].tolist(), uv, x0, y0, spec, k)
            if pc is None:
                continue
            r_px = k.fx * spec.radius_mm / float(pc[2])
            # a partly hidden bead has a shifted centroid: better no measurement than a biased one
            if areas[j] < self.min_fill * math.pi * r_px * r_px:
                self.partial_rejects += 1
                continue
            out.append((uv, pc, r_px))
        return out, blobs

    def _assign_pair(self, names: list[str], cand: list[_Blob], points: dict[str, np.ndarray]) -> dict[str, _Blob]:
        """Two same-colour blobs: the proximal one (names[0]) is nearer seg2_tip (else smaller z)."""
        if len(cand) < 2:
            if len(cand) == 1 and all(n in self._prev_uv for n in names):
                uv = cand[0][0]
                dists = [np.linalg.norm(uv - self._prev_uv[n]) for n in names]
                return {names[int(np.argmin(dists))]: cand[0]}
            return {}
        ref = points.get("seg2_tip")
        if ref is not None:
            key = [np.linalg.norm(c[1] - ref) for c in cand]
        else:
            key = [c[1][2] for c in cand]
        first = int(np.argmin(key))
        return {names[0]: cand[first], names[1]: cand[1 - first]}
