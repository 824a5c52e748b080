"""Named surgical-field scenes (container of uneven depth, pools, bleeding sources) and the
endoscope's top-view rendering of a field with the nozzle drawn in it (pure).

Scenes are laid out around the work-plane point (22, 12) mm (RCM x, y), inside the robot's
reach, and sized for the simulator's endoscope (0.25 mm/px, 640x480 = 160 x 120 mm).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .field import FieldParams, FieldState, Source, fill_basin, make_field
from .homography import PlaneHomography, apply_h
from .scenes import smooth_noise, tissue_background

CENTRE_MM = (22.0, 12.0)
CELL_MM = 1.0
EXTENT_MM = (76.0, 60.0)  # grid width, height


@dataclass(frozen=True)
class FieldScene:
    """A named field layout: blood volume (ml), bleeding sources and which terrain features it has."""

    name: str
    description: str
    volume_ml: float
    sources: tuple[Source, ...] = ()
    island: bool = False
    two_pools: bool = False
    slope_source: bool = False


SCENES: dict[str, FieldScene] = {
    s.name: s
    for s in (
        FieldScene("pool", "one pool, 4 mL, in a container deeper on one side", 4.0),
        FieldScene("island", "a pool around a tissue island", 3.5, island=True),
        FieldScene("two_pools", "two pools split by a ridge", 4.0, two_pools=True),
        FieldScene(
            "bleed_10",
            "a pool with a steady 10 mL/min bleed at its rim",
            3.0,
            sources=(Source(CENTRE_MM[0] + 10.0, CENTRE_MM[1] - 7.0, 10.0),),
        ),
        FieldScene(
            "bleed_20",
            "a pool with a steady 20 mL/min bleed at its rim",
            3.0,
            sources=(Source(CENTRE_MM[0] + 10.0, CENTRE_MM[1] - 7.0, 20.0),),
        ),
        FieldScene(
            "pulsatile",
            "a pool with a pulsatile bleed (15 mL/min mean, 1.2 Hz)",
            3.0,
            sources=(Source(CENTRE_MM[0] - 9.0, CENTRE_MM[1] + 6.0, 15.0, pulse_hz=1.2, pulse_amplitude=0.8),),
        ),
        FieldScene(
            "spreading",
            "a small pool; a 10 mL/min bleed up the slope spreads down into it",
            1.0,
            sources=(Source(CENTRE_MM[0] + 16.0, CENTRE_MM[1] + 8.0, 10.0),),
            slope_source=True,
        ),
    )
}


def _floor(scene: FieldScene, seed: int) -> tuple[np.ndarray, tuple[float, float]]:
    w, h = EXTENT_MM
    origin = (CENTRE_MM[0] - w / 2, CENTRE_MM[1] - h / 2)
    c, r = int(w / CELL_MM), int(h / CELL_MM)
    x = origin[0] + (np.arange(c) + 0.5) * CELL_MM - CENTRE_MM[0]
    y = origin[1] + (np.arange(r) + 0.5) * CELL_MM - CENTRE_MM[1]
    xx, yy = np.meshgrid(x, y)
    rr = (xx / 22.0) ** 2 + (yy / 15.0) ** 2
    # a bowl, deeper on the -x side (the paper's "uneven depth on each side"), rising steeply past the rim
    floor = 6.0 * rr + 1.2 * (xx / 22.0 + 1.0) + 12.0 * np.maximum(0.0, rr - 1.0)
    floor += 0.35 * smooth_noise(np.random.default_rng([seed, 5]), (r, c), 6)
    if scene.island:
        floor += 12.0 * np.exp(-((xx + 2.0) ** 2 + (yy - 1.0) ** 2) / (2 * 5.5**2))
    if scene.two_pools:
        floor += 12.0 * np.exp(-((xx - 1.0) ** 2) / (2 * 2.5**2))
    return floor - floor.min(), origin


def _ij(ij: tuple[Any, ...]) -> tuple[int, int]:
    return int(ij[0]), int(ij[1])


def make_field_scene(name: str, *, seed: int = 0, params: FieldParams = FieldParams()) -> FieldState:  # noqa: B008
    """The field of scene ``name`` (see SCENES)."""
    scene = SCENES.get(name)
    if scene is None:
        raise InvalidInputError(f"unknown field scene {name!r}; choose one of {sorted(SCENES)}")
    floor, origin = _floor(scene, seed)
    vol = scene.volume_ml * 1000.0
    if scene.two_pools:
        r, c = floor.shape
        left = np.unravel_index(np.argmin(np.where(np.arange(c)[None, :] < c // 2 - 2, floor, np.inf)), floor.shape)
        right = np.unravel_index(np.argmin(np.where(np.arange(c)[None, :] > c // 2 + 4, floor, np.inf)), floor.shape)
        depth = fill_basin(floor, _ij(left), 0.55 * vol, CELL_MM) + fill_basin(floor, _ij(right), 0.45 * vol, CELL_MM)
    else:
        depth = fill_basin(floor, _ij(np.unravel_index(np.argmin(floor), floor.shape)), vol, CELL_MM)
    return make_field(floor, depth, origin_mm=origin, cell_mm=CELL_MM, sources=scene.sources, params=params)


class FieldRenderer:
    """Draws a field (and the nozzle) into the endoscope image. Mapping and tissue are cached."""

    BLOOD_RGB = np.array([128.0, 14.0, 18.0], np.float32)

    def __init__(
        self,
        field: FieldState,
        homography: PlaneHomography,
        size: tuple[int, int] = (640, 480),
        *,
        seed: int = 3,
        tube_radius_mm: float = 4.5,
        nozzle_radius_mm: float = 1.8,
    ):
        w, h = int(size[0]), int(size[1])
        self.size, self.hom = (w, h), homography
        self.origin, self.cell, self.shape = field.origin_mm, field.cell_mm, field.depth_mm.shape
        uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
        xy = apply_h(homography.H, np.column_stack([uu.ravel(), vv.ravel()]))
        self.mx = ((xy[:, 0] - self.origin[0]) / self.cell - 0.5).reshape(h, w).astype(np.float32)
        self.my = ((xy[:, 1] - self.origin[1]) / self.cell - 0.5).reshape(h, w).astype(np.float32)
        bg = tissue_background(seed, (w, h)).astype(np.float32)
        floor = cv2.remap(
            field.floor_mm.astype(np.float32), self.mx, self.my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        )
        self.bg = bg * (0.8 + 0.2 * np.clip(floor / 8.0, 0, 1))[:, :, None]  # deeper tissue is darker
        rng = np.random.default_rng(seed)
        glare = np.zeros((h, w), np.float32)
        ((gu, gv),) = homography.to_image(np.array([CENTRE_MM]))
        for _ in range(6):  # reflections of the light on the liquid around the container's middle
            c = (int(gu + rng.uniform(-0.15, 0.15) * w), int(gv + rng.uniform(-0.12, 0.12) * h))
            cv2.ellipse(
                glare,
                c,
                (int(rng.uniform(4, 12)), int(rng.uniform(2, 6))),
                rng.uniform(0, 180),
                0,
                360,
                1.0,
                -1,
                cv2.LINE_AA,
            )
        self.glare = np.clip(cv2.GaussianBlur(glare, (0, 0), 2.0) * 1.5, 0, 1)
        self.glare_px = np.nonzero(self.glare > 0.02)
        self.bg8 = np.clip(self.bg, 0, 255).astype(np.uint8)
        q = np.arange(256, dtype=np.float32) / 40.0  # depth index: 0.025 mm steps up to 6.4 mm
        self.alpha_lut = (1.0 - np.exp(-q / 0.3)).astype(np.float32)
        col = self.BLOOD_RGB[None, :] * (1.0 - 0.35 * np.clip(q / 5.0, 0, 1))[:, None]
        self.blood_lut = np.clip(col, 0, 255).astype(np.uint8).reshape(256, 1, 3)
        self.tube_radius_mm, self.nozzle_radius_mm = tube_radius_mm, nozzle_radius_mm

    def depth_image(self, depth_mm: np.ndarray) -> np.ndarray:
        """The (R, C) depth grid (mm) resampled into the endoscope image: float32 (h, w) mm, 0 off the grid."""
        return np.asarray(
            cv2.remap(
                depth_mm.astype(np.float32),
                self.mx,
                self.my,
                cv2.INTER_LINEAR,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=0.0,
            )
        )

    def truth_mask(self, depth_mm: np.ndarray, visible_mm: float = 0.05) -> np.ndarray:
        """Ground truth for grading: where the liquid is deep enough to be seen (image px)."""
        return self.depth_image(depth_mm) > visible_mm

    def render(self, depth_mm: np.ndarray, tip_mm: np.ndarray | None = None) -> np.ndarray:
        """The endoscope RGB uint8 (h, w, 3) image of the field, with the nozzle drawn at ``tip_mm`` (RCM
        mm) if given. Raises InvalidInputError if ``depth_mm`` is not the renderer's grid shape."""
        if depth_mm.shape != self.shape:
            raise InvalidInputError(f"depth grid {depth_mm.shape} does not match the renderer's {self.shape}")
        d = self.depth_image(depth_mm)
        q = cv2.convertScaleAbs(d, alpha=40.0)  # uint8 depth index (saturating)
        alpha = self.alpha_lut[q]
        blood = cv2.LUT(cv2.merge([q, q, q]), self.blood_lut)
        out = cv2.blendLinear(self.bg8, blood, 1.0 - alpha, alpha)
        gi, gj = self.glare_px
        g = self.glare[gi, gj] * (alpha[gi, gj] > 0.9)
        out[gi, gj] = (out[gi, gj] * (1 - g[:, None]) + 250.0 * g[:, None]).astype(np.uint8)
        if tip_mm is not None:
            self.draw_nozzle(out, tip_mm)
        return np.asarray(out)

    def draw_nozzle(self, rgb: np.ndarray, tip_mm: Any) -> None:
        """The suction tube seen from above: a shaded grey disk with the dark opening."""
        ((u, v),) = self.hom.to_image(np.asarray(tip_mm, float).reshape(1, -1)[:, :2])
        if not (np.isfinite(u) and np.isfinite(v)):
            return
        s = float(self.hom.mm_per_px(np.array([[u, v]]))[0])
        c = (int(round(u * 16)), int(round(v * 16)))
        rt, rn = int(round(self.tube_radius_mm / s * 16)), int(round(self.nozzle_radius_mm / s * 16))
        cv2.circle(rgb, (c[0] + 48, c[1] + 48), rt, (60, 40, 40), -1, cv2.LINE_AA, 4)  # shadow
        cv2.circle(rgb, c, rt, (172, 172, 178), -1, cv2.LINE_AA, 4)
        cv2.circle(rgb, (c[0] - rt // 4, c[1] - rt // 4), rt // 3, (215, 215, 220), -1, cv2.LINE_AA, 4)
        cv2.circle(rgb, c, rn, (35, 28, 28), -1, cv2.LINE_AA, 4)
