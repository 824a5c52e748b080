"""Fast RGB-D rendering of the simulated robot with cv2 drawing (no ray tracing of the scene).

The static background (bench + ChArUco calibration board) is rendered once; every frame copies
it, draws the tube as depth-sorted thick polylines (painter's algorithm, colour and depth) and
ray-casts only the small patches of the spherical markers (exact sphere depth, Lambert shading),
so a 640x480 frame costs a few ms.

Marker colours (RGB) and what the tracker thresholds on (see core/tracking.DEFAULT_MARKER_SPECS):
seg1_tip green, seg2_tip magenta, tip_marker_1/2 blue (told apart by position along the tip), and
the layout's fixed reference marker on the mount (yellow-orange), painted at its true place.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from vertip.core.calibration import DEFAULT_BOARD
from vertip.core.markers import DEFAULT_MARKER_LAYOUT, REFERENCE, ReferenceMarker
from vertip.core.plant import PlantState
from vertip.core.tracking import DEFAULT_MARKER_SPECS
from vertip.core.types import D435_640x480, Intrinsics

TUBE_RADIUS_MM = 4.5
NOZZLE_RADIUS_MM = 2.0
TUBE_RGB = (165, 160, 150)
SHAFT_RGB = (120, 125, 130)
BENCH_RGB = (38, 40, 46)
BOARD_SQUARES = DEFAULT_BOARD.squares
BOARD_SQUARE_MM = DEFAULT_BOARD.square_mm


def look_at(
    eye_rcm: Sequence[float] | np.ndarray,
    target_rcm: Sequence[float] | np.ndarray,
    down_rcm: Sequence[float] | np.ndarray = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """camera_to_rcm H (4x4, p_rcm = H p_cam) of a camera at eye looking at target, image-down ~ down."""
    eye, target = np.asarray(eye_rcm, float), np.asarray(target_rcm, float)
    zc = target - eye
    zc /= np.linalg.norm(zc)
    down = np.asarray(down_rcm, float)
    yc = down - zc * (down @ zc)
    yc /= np.linalg.norm(yc)
    xc = np.cross(yc, zc)
    h = np.eye(4)
    h[:3, :3] = np.stack([xc, yc, zc], axis=1)
    h[:3, 3] = eye
    return h


def make_board() -> cv2.aruco.CharucoBoard:
    """The calibration ChArUco board (``DEFAULT_BOARD``) the renderer paints."""
    return DEFAULT_BOARD.board()


def default_board_to_rcm() -> np.ndarray:
    """Board pose in RCM: a vertical plate behind and beside the robot, facing the camera.
    Board x (columns) along -x_rcm, board y (rows) along +z_rcm."""
    h = np.eye(4)
    h[:3, 0] = (-1.0, 0.0, 0.0)
    h[:3, 1] = (0.0, 0.0, 1.0)
    h[:3, 2] = (0.0, 1.0, 0.0)
    h[:3, 3] = (-85.0, 110.0, 50.0)
    return h


@dataclass(frozen=True)
class RenderNoise:
    """Sensor model. Defaults give marker positions within the paper's +-2 mm after calibration."""

    depth_sigma_mm: float = 1.2  # per pixel
    depth_frame_bias_mm: float = 0.25  # per frame, shared by the whole image
    centre_jitter_mm: float = 0.08  # per marker per frame (edge/pixel noise)
    hole_rate: float = 0.03  # pixels without depth


@dataclass
class SceneRenderer:
    """Paints the robot, its markers and the board as the eye-to-hand RGB-D camera at ``camera_to_rcm``
    (4x4, p_rcm = H p_cam) sees them; depth in mm along the optical axis, 0 where nothing is."""

    camera_to_rcm: np.ndarray
    intrinsics: Intrinsics = D435_640x480
    board_to_rcm: np.ndarray = field(default_factory=default_board_to_rcm)
    noise: RenderNoise = field(default_factory=RenderNoise)
    show_board: bool = True
    reference: ReferenceMarker | None = DEFAULT_MARKER_LAYOUT.reference  # the mount's bead (None: no reference)

    def __post_init__(self) -> None:
        self._rcm_to_cam = np.linalg.inv(self.camera_to_rcm)
        self._styles: dict[int, tuple[np.ndarray, list[tuple[int, ...]]]] = {}
        k = self.intrinsics
        self._bg_rgb = np.empty((k.height, k.width, 3), np.uint8)
        self._bg_rgb[:] = BENCH_RGB
        self._bg_depth = np.zeros((k.height, k.width), np.float32)
        if self.show_board:
            self._draw_board()

    # ---- geometry -------------------------------------------------------------------------
    def to_cam(self, p_rcm: np.ndarray) -> np.ndarray:
        """RCM points (..., 3) mm -> the camera frame (mm)."""
        p = np.asarray(p_rcm, float)
        out: np.ndarray = p @ self._rcm_to_cam[:3, :3].T + self._rcm_to_cam[:3, 3]
        return out

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) mm -> pixel (u, v) (..., 2) through the pinhole intrinsics."""
        k = self.intrinsics
        z = np.maximum(p_cam[..., 2], 1e-6)
        return np.stack([k.fx * p_cam[..., 0] / z + k.cx, k.fy * p_cam[..., 1] / z + k.cy], axis=-1)

    def _draw_board(self) -> None:
        px_per_mm = 4.0
        w_mm, h_mm = BOARD_SQUARES[0] * BOARD_SQUARE_MM, BOARD_SQUARES[1] * BOARD_SQUARE_MM
        margin_mm = 8.0
        img = make_board().generateImage((int(w_mm * px_per_mm), int(h_mm * px_per_mm)))
        img = cv2.copyMakeBorder(img, *(int(margin_mm * px_per_mm),) * 4, cv2.BORDER_CONSTANT, value=255)
        # board-plane mm -> image pixel of the board picture
        corners_mm = np.array(
            [
                [-margin_mm, -margin_mm],
                [w_mm + margin_mm, -margin_mm],
                [w_mm + margin_mm, h_mm + margin_mm],
                [-margin_mm, h_mm + margin_mm],
            ]
        )
        src = (corners_mm + margin_mm) * px_per_mm - 0.5  # pixel centres sit at +0.5
        p_rcm = np.c_[corners_mm, np.zeros(4), np.ones(4)] @ self.board_to_rcm.T
        dst = self.project(self.to_cam(p_rcm[:, :3]))
        hom = cv2.getPerspectiveTransform(src.astype(np.float32), dst.astype(np.float32))
        k = self.intrinsics
        ss = 4  # supersample, then area-average: no aliasing bias on the corners
        up = np.diag([ss, ss, 1.0]) @ np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]]) @ hom
        up = np.array([[1, 0, -0.5], [0, 1, -0.5], [0, 0, 1.0]]) @ up
        big = cv2.warpPerspective(img, up, (k.width * ss, k.height * ss), flags=cv2.INTER_LINEAR, borderValue=0)
        bigm = cv2.warpPerspective(np.full(img.shape, 255, np.uint8), up, (k.width * ss, k.height * ss), borderValue=0)
        warped = cv2.resize(big, (k.width, k.height), interpolation=cv2.INTER_AREA)
        mask = cv2.resize(bigm, (k.width, k.height), interpolation=cv2.INTER_AREA) > 128
        shade = (warped.astype(np.float32) * 0.85 + 20).astype(np.uint8)
        self._bg_rgb[mask] = shade[mask][:, None]
        # depth of the board plane along each pixel ray
        n_cam = self._rcm_to_cam[:3, :3] @ self.board_to_rcm[:3, 2]
        o_cam = self.to_cam(self.board_to_rcm[:3, 3])
        vv, uu = np.nonzero(mask)
        d = np.stack([(uu - k.cx) / k.fx, (vv - k.cy) / k.fy, np.ones_like(uu, float)], axis=-1)
        t = (o_cam @ n_cam) / (d @ n_cam)
        self._bg_depth[vv, uu] = t.astype(np.float32)

    # ---- per frame ------------------------------------------------------------------------
    def render(
        self,
        state: PlantState | None,
        rng: np.random.Generator,
        *,
        hidden: frozenset[str] = frozenset(),
        nan_depth: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """One RGB (h, w, 3) uint8 and depth (h, w) float32 mm image of ``state`` (None: the empty bench),
        with this renderer's noise; ``hidden`` markers are left out, ``nan_depth`` blanks the depth."""
        rgb = self._bg_rgb.copy()
        depth = self._bg_depth.copy()
        if state is not None:
            self._draw_body(rgb, depth, state)
            bias = float(rng.normal(0.0, self.noise.depth_frame_bias_mm))
            for name, spec in DEFAULT_MARKER_SPECS.items():
                if name in hidden or name not in state.markers_mm:
                    continue
                c = state.markers_mm[name] + rng.normal(0.0, self.noise.centre_jitter_mm, 3)
                self._draw_sphere(rgb, depth, self.to_cam(c), spec.radius_mm, spec.rgb, rng, bias)
            ref = self.reference
            if ref is not None and REFERENCE not in hidden:  # last: the robot's noise draws stay as they were
                c = np.asarray(ref.position_mm) + rng.normal(0.0, self.noise.centre_jitter_mm, 3)
                self._draw_sphere(rgb, depth, self.to_cam(c), ref.spec.radius_mm, ref.spec.rgb, rng, bias)
        if nan_depth:
            depth[:] = np.nan
        return rgb, depth

    def _draw_body(self, rgb: np.ndarray, depth: np.ndarray, state: PlantState) -> None:
        bb = state.backbone_mm
        n_seg = len(bb)  # the shaft, then one stroke per backbone interval (the last is the nozzle)
        starts = np.empty((n_seg, 3))
        ends = np.empty((n_seg, 3))
        starts[0], ends[0] = bb[0] - (0.0, 0.0, 45.0), bb[0]
        starts[1:], ends[1:] = bb[:-1], bb[1:]
        radius, colours = self._stroke_style(n_seg)
        a, b = self.to_cam(starts), self.to_cam(ends)
        zm = 0.5 * (a[:, 2] + b[:, 2])
        order = np.argsort(-(a[:, 2] + b[:, 2]))
        th = np.maximum(1, np.rint(2 * self.intrinsics.fx * radius / zm)).astype(int).tolist()
        p1 = np.rint(self.project(a) * 16).astype(int).tolist()
        p2 = np.rint(self.project(b) * 16).astype(int).tolist()
        z = (zm - 0.3 * radius).tolist()
        for i in order.tolist():
            cv2.line(rgb, p1[i], p2[i], colours[i], th[i], cv2.LINE_8, 4)
            cv2.line(depth, p1[i], p2[i], z[i], th[i], cv2.LINE_8, 4)

    def _stroke_style(self, n_seg: int) -> tuple[np.ndarray, list[tuple[int, ...]]]:
        """Per stroke radius (mm) and shaded colour, cached per stroke count (fixed per plant)."""
        style = self._styles.get(n_seg)
        if style is None:
            radius = np.array([5.0] + [TUBE_RADIUS_MM] * (n_seg - 2) + [NOZZLE_RADIUS_MM])
            colours: list[tuple[int, ...]] = []
            for i in range(n_seg):
                col = SHAFT_RGB if i == 0 else TUBE_RGB
                shade = 0.8 + 0.2 * math.cos(i * 0.7)
                colours.append(tuple(int(c * shade) for c in col))
            style = self._styles[n_seg] = (radius, colours)
        return style

    def _draw_sphere(
        self,
        rgb: np.ndarray,
        depth: np.ndarray,
        c_cam: np.ndarray,
        radius_mm: float,
        col: Sequence[int],
        rng: np.random.Generator,
        bias: float,
    ) -> None:
        k = self.intrinsics
        if c_cam[2] <= radius_mm + 1:
            return
        u0, v0 = self.project(c_cam)
        rpx = k.fx * radius_mm / c_cam[2] + 2
        x0, x1 = max(0, int(u0 - rpx)), min(k.width, int(u0 + rpx) + 2)
        y0, y1 = max(0, int(v0 - rpx)), min(k.height, int(v0 + rpx) + 2)
        if x1 <= x0 or y1 <= y0:
            return
        dx = ((np.arange(x0, x1, dtype=float) - k.cx) / k.fx)[None, :]
        dy = ((np.arange(y0, y1, dtype=float) - k.cy) / k.fy)[:, None]
        dd = dx * dx + dy * dy + 1.0
        dc = dx * c_cam[0] + dy * c_cam[1] + c_cam[2]
        disc = np.maximum(dc * dc - dd * (c_cam @ c_cam - radius_mm * radius_mm), 0.0)
        zbuf = depth[y0:y1, x0:x1]
        t = (dc - np.sqrt(disc)) / dd  # depth z (ray has d_z = 1)
        # a bead sits around the tube: the tube within one bead radius of it cannot hide it
        # (flat-depth tube strokes would), body parts further in front still do
        hit = (disc > 0) & ((zbuf <= 0) | (t < zbuf + radius_mm) | ~np.isfinite(zbuf))
        if not hit.any():
            return
        disc_hit = disc[hit]
        cos_view = np.sqrt(disc_hit / np.broadcast_to(dd, hit.shape)[hit]) / radius_mm  # -normal . view ray
        shade = np.clip(0.5 + 0.5 * cos_view, 0.5, 1.0)
        colour = np.asarray(col, float)[None, :] * shade[:, None]
        rgb[y0:y1, x0:x1][hit] = np.clip(colour, 0, 255).astype(np.uint8)
        t_hit = t[hit]
        z = t_hit + bias + rng.normal(0.0, self.noise.depth_sigma_mm, t_hit.shape)
        if self.noise.hole_rate > 0:
            z[rng.random(z.shape) < self.noise.hole_rate] = 0.0
        zbuf[hit] = z.astype(np.float32)
