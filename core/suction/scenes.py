"""Synthetic endoscope-like scenes with ground-truth blood masks (deterministic under a seed).

Tissue-coloured textured background with vessels and fat, vignetting (optionally a circular
field stop), specular highlights on blood and on wet tissue, one or more blood pools of varied
shapes and shades, and metallic or black instruments that may occlude pools. The ground truth
is blood not hidden by an instrument; highlights on blood count as blood.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError


@dataclass(frozen=True)
class Scene:
    """One generated scene. ``mask_gt`` (H, W) bool; ``pool_masks`` one (H, W) bool per pool."""

    image_rgb: np.ndarray
    mask_gt: np.ndarray
    pool_masks: tuple[np.ndarray, ...]
    instrument_mask: np.ndarray
    seed: int


def smooth_noise(rng: np.random.Generator, shape: tuple[int, int], cells: int) -> np.ndarray:
    """Zero-mean, unit-ish smooth noise: a coarse random grid upsampled bicubically."""
    h, w = shape
    gh, gw = max(2, int(cells * h / max(h, w)) + 2), max(2, int(cells * w / max(h, w)) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    return np.asarray(cv2.resize(g, (w, h), interpolation=cv2.INTER_CUBIC))


def blob_polygon(rng: np.random.Generator, centre: tuple[float, float], radius: float, n: int = 96) -> np.ndarray:
    """Closed star-shaped blob: r(phi) = r0 (1 + sum_k a_k cos(k phi + p_k)), (n, 2) float (x, y)."""
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r = np.ones(n)
    for k in range(2, 6):
        r += rng.uniform(0.0, 0.28 / k**0.7) * np.cos(k * phi + rng.uniform(0, 2 * np.pi))
    r = radius * np.clip(r, 0.35, None)
    return np.stack([centre[0] + r * np.cos(phi), centre[1] + r * np.sin(phi)], axis=1)


def _tissue(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    h, w = shape
    base = np.array([rng.uniform(175, 225), rng.uniform(95, 140), rng.uniform(85, 125)], np.float32)
    tex = 1.0 + 0.10 * smooth_noise(rng, shape, 6) + 0.04 * smooth_noise(rng, shape, 40)
    img = base[None, None, :] * tex[:, :, None]
    if rng.random() < 0.6:  # yellowish fat patches
        fat = np.clip((smooth_noise(rng, shape, 4) - 0.9) * 2.0, 0, 1)[:, :, None]
        img = img * (1 - fat) + np.array([225, 195, 135], np.float32) * fat
    vessels = np.zeros(shape, np.uint8)
    s = min(h, w)
    for _ in range(rng.integers(2, 7)):
        pts = np.cumsum(rng.normal(0, s * 0.06, (12, 2)), axis=0) + rng.uniform(0, [w, h])
        cv2.polylines(
            vessels, [pts.astype(np.int32)], False, 255, max(1, int(s * rng.uniform(0.003, 0.008))), cv2.LINE_AA
        )
    v = cv2.GaussianBlur(vessels, (0, 0), max(0.8, s * 0.002)).astype(np.float32)[:, :, None] / 255.0
    img = img * (1 - 0.45 * v) + np.array([150, 55, 60], np.float32) * 0.45 * v
    return np.asarray(img)


def _highlights(
    rng: np.random.Generator, shape: tuple[int, int], inside: np.ndarray | None, count: int, size: float
) -> np.ndarray:
    """Soft elliptical specular blobs (alpha in [0, 1]) centred inside ``inside`` if given."""
    h, w = shape
    alpha = np.zeros(shape, np.float32)
    if inside is not None:
        ys, xs = np.nonzero(inside)
        if len(xs) == 0:
            return alpha
    for _ in range(count):
        if inside is not None:
            i = rng.integers(len(xs))
            c = (int(xs[i]), int(ys[i]))
        else:
            c = (int(rng.uniform(0, w)), int(rng.uniform(0, h)))
        ax = (max(1, int(size * rng.uniform(0.3, 1.0))), max(1, int(size * rng.uniform(0.15, 0.5))))
        cv2.ellipse(alpha, c, ax, rng.uniform(0, 180), 0, 360, 1.0, -1, cv2.LINE_AA)
    k = max(0.7, size * 0.25)
    return np.asarray(np.clip(cv2.GaussianBlur(alpha, (0, 0), k) * 1.6, 0, 1))


def _instrument(rng: np.random.Generator, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """A shaft entering from an image edge: (alpha mask, colour image)."""
    h, w = shape
    s = min(h, w)
    side = rng.integers(4)
    start = [
        (rng.uniform(0, w), -s * 0.1),
        (w + s * 0.1, rng.uniform(0, h)),
        (rng.uniform(0, w), h + s * 0.1),
        (-s * 0.1, rng.uniform(0, h)),
    ][side]
    end = (rng.uniform(0.25, 0.75) * w, rng.uniform(0.25, 0.75) * h)
    width = s * rng.uniform(0.04, 0.09)
    m = np.zeros(shape, np.uint8)
    cv2.line(m, (int(start[0]), int(start[1])), (int(end[0]), int(end[1])), 255, int(width), cv2.LINE_AA)
    cv2.circle(m, (int(end[0]), int(end[1])), int(width * 0.5), 255, -1, cv2.LINE_AA)
    # Cross-shaft shading: distance from the axis gives a cylinder's brightness profile.
    d = np.array(end) - np.array(start)
    n = np.array([-d[1], d[0]]) / (np.linalg.norm(d) + 1e-9)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    t = ((xx - start[0]) * n[0] + (yy - start[1]) * n[1]) / (width * 0.5)
    shade = np.clip(1.0 - 0.6 * t**2, 0.2, 1.0) + 0.5 * np.exp(-(((t - 0.3) / 0.15) ** 2))
    grey = rng.uniform(150, 210) if rng.random() < 0.6 else rng.uniform(25, 50)  # steel or black
    col = np.clip(grey * shade, 0, 255)[:, :, None] * np.array([1.0, 1.0, 1.03], np.float32)
    return m.astype(np.float32) / 255.0, col


def tissue_background(seed: int, size: tuple[int, int] = (640, 480), *, vignetting: float = 0.35) -> np.ndarray:
    """Blood-free textured tissue (H, W, 3) uint8, for rendering simulated top views."""
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng(seed)
    img = _tissue(rng, (h, w))
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rr = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)) / np.sqrt(2)
    img *= (1 - vignetting * rr**2)[:, :, None]
    return np.asarray(np.clip(img, 0, 255).astype(np.uint8))


def make_scene(
    seed: int,
    size: tuple[int, int] = (640, 480),
    *,
    n_pools: int | None = None,
    instruments: int | None = None,
    field_stop: bool | None = None,
) -> Scene:
    """Generate scene ``seed`` at ``size`` = (width, height) px."""
    w, h = int(size[0]), int(size[1])
    if w < 32 or h < 32:
        raise InvalidInputError(f"scene size must be >= 32x32, got {size}")
    rng = np.random.default_rng(seed)
    shape = (h, w)
    s = min(h, w)
    img = _tissue(rng, shape)
    wet = _highlights(rng, shape, None, int(rng.integers(0, 8)), s * 0.02)
    n_pools = int(rng.integers(1, 4)) if n_pools is None else n_pools
    pools, radii, blood_alpha = [], [], np.zeros(shape, np.float32)
    for _ in range(n_pools):
        r = s * rng.uniform(0.08, 0.22)
        c = (rng.uniform(0.2, 0.8) * w, rng.uniform(0.2, 0.8) * h)
        poly = blob_polygon(rng, c, r)
        pm = np.zeros(shape, np.uint8)
        cv2.fillPoly(pm, [np.round(poly * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
        a = pm.astype(np.float32) / 255.0
        depth = cv2.GaussianBlur(a, (0, 0), r * 0.35)
        col = np.array([rng.uniform(95, 175), rng.uniform(8, 35), rng.uniform(10, 40)], np.float32)
        shade = (1.0 - 0.35 * depth / max(float(depth.max()), 1e-6))[:, :, None]
        blood = col * shade * (1.0 + 0.03 * smooth_noise(rng, shape, 20))[:, :, None]
        img = img * (1 - a[:, :, None]) + blood * a[:, :, None]
        blood_alpha = np.maximum(blood_alpha, a)
        pools.append(a >= 0.5)
        radii.append(r)
    spec: np.ndarray = wet
    for pool_mask, r in zip(
        pools, radii, strict=False
    ):  # reflections of the light source: a fraction of the pool's size
        hl = _highlights(rng, shape, pool_mask, int(rng.integers(1, 5)), min(s * rng.uniform(0.02, 0.06), 0.3 * r))
        spec = np.maximum(spec, hl * (blood_alpha > 0.5))
    img = img * (1 - spec[:, :, None]) + np.array([252, 248, 245], np.float32) * spec[:, :, None]
    n_inst = int(rng.integers(0, 3)) if instruments is None else instruments
    inst = np.zeros(shape, np.float32)
    for _ in range(n_inst):
        a, col = _instrument(rng, shape)
        shadow = cv2.GaussianBlur(a, (0, 0), s * 0.02)
        img = img * (1 - 0.35 * np.roll(shadow, (int(s * 0.02), int(s * 0.02)), (0, 1)))[:, :, None]
        img = img * (1 - a[:, :, None]) + col * a[:, :, None]
        inst = np.maximum(inst, a)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rr = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)) / np.sqrt(2)
    img *= (1 - rng.uniform(0.25, 0.55) * rr**2)[:, :, None] * rng.uniform(0.85, 1.1)
    stop = rng.random() < 0.3 if field_stop is None else field_stop
    visible = np.ones(shape, bool)
    if stop:
        rad = np.hypot(xx - w / 2, yy - h / 2) / (0.5 * np.hypot(w, h) * rng.uniform(0.8, 0.95))
        img *= np.clip((1.0 - rad) * s * 0.05, 0, 1)[:, :, None]
        visible = rad < 0.98
    img += rng.normal(0, rng.uniform(1.5, 4.0), img.shape).astype(np.float32)
    image = np.clip(img, 0, 255).astype(np.uint8)
    occluded = inst >= 0.5
    pool_masks = tuple(p & ~occluded & visible for p in pools)
    gt = np.zeros(shape, bool)
    for p in pool_masks:
        gt |= p
    return Scene(image_rgb=image, mask_gt=gt, pool_masks=pool_masks, instrument_mask=occluded, seed=seed)
