"""A named set of hard endoscope-like scenes for segmentation (ground truth included).

Each kind stresses one failure seen on real endoscope images; ``mixed`` stacks several.
- ``vessels``: dark red vessels on the tissue that run into and out of the pool (they are
  tissue, not blood: a colour-only threshold leaks along them);
- ``clot``: dark, almost black clotted cores inside the pool;
- ``instrument``: steel and black shafts over the pool (occluded blood is not ground truth);
- ``glare``: large specular highlights on the blood and on wet tissue;
- ``vignette``: strong falloff plus a circular field stop;
- ``smoke``: a spatially varying grey veil (electrocautery smoke) lowering saturation;
- ``blur``: defocus / motion blur;
- ``jpeg``: heavy JPEG compression (quality 25-40, chroma subsampled);
- ``island``: a pool around a tissue island;
- ``mixed``: vessels + glare + smoke + blur + JPEG;
- ``none``: no blood at all, with vessels, glare, smoke or an instrument (a cleared field must
  read as clear: scored by the falsely found area, not IoU).
"""

from __future__ import annotations

from typing import cast

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .scenes import Scene, _highlights, _instrument, _tissue, blob_polygon, smooth_noise

KINDS = (
    "none",
    "plain",
    "vessels",
    "clot",
    "instrument",
    "glare",
    "vignette",
    "smoke",
    "blur",
    "jpeg",
    "island",
    "mixed",
)


def _pool(rng: np.random.Generator, shape: tuple[int, int], centre: tuple[float, float], radius: float) -> np.ndarray:
    pm = np.zeros(shape, np.uint8)
    cv2.fillPoly(pm, [np.round(blob_polygon(rng, centre, radius) * 16).astype(np.int32)], 255, cv2.LINE_AA, shift=4)
    return pm.astype(np.float32) / 255.0


def _vessels_through(rng: np.random.Generator, shape: tuple[int, int], pools: np.ndarray, n: int) -> np.ndarray:
    """Alpha of ``n`` vessels, each a wiggly curve crossing the blood's bounding box."""
    h, w = shape
    ys, xs = np.nonzero(pools > 0.5)
    out = np.zeros(shape, np.uint8)
    for _ in range(n):
        i = rng.integers(len(xs))
        c = np.array([xs[i], ys[i]], float)
        ang = rng.uniform(0, np.pi)
        d = np.array([np.cos(ang), np.sin(ang)])
        t = np.linspace(-0.6, 0.6, 40)[:, None] * max(h, w)
        pts = c + t * d + np.cumsum(rng.normal(0, 2.0, (40, 2)), axis=0)
        width = int(rng.integers(3, 9))
        cv2.polylines(out, [pts.astype(np.int32)], False, 255, width, cv2.LINE_AA)
    return out.astype(np.float32) / 255.0


def make_hard_scene(kind: str, seed: int = 0, size: tuple[int, int] = (640, 480)) -> Scene:
    """Scene of ``kind`` (see KINDS) under ``seed``; ground truth = visible blood."""
    if kind not in KINDS:
        raise InvalidInputError(f"unknown scene kind {kind!r}; choose one of {KINDS}")
    w, h = int(size[0]), int(size[1])
    rng = np.random.default_rng([seed, KINDS.index(kind)])
    shape, s = (h, w), min(h, w)
    img = _tissue(rng, shape)
    has = {k: kind == k or (kind == "mixed" and k in ("vessels", "glare", "smoke", "blur", "jpeg")) for k in KINDS}
    if kind == "none":
        for k in ("vessels", "glare", "smoke", "instrument", "jpeg"):
            has[k] = bool(rng.random() < 0.5)
    n_pools = 1 if kind in ("island", "vessels") else int(rng.integers(1, 3))
    blood = np.zeros(shape, np.float32)
    for _ in range(n_pools):
        blood = np.maximum(
            blood,
            _pool(rng, shape, (rng.uniform(0.3, 0.7) * w, rng.uniform(0.3, 0.7) * h), s * rng.uniform(0.14, 0.24)),
        )
    if has["island"]:
        ys, xs = np.nonzero(blood > 0.99)
        dist = cv2.distanceTransform((blood > 0.5).astype(np.uint8), cv2.DIST_L2, 5)
        i = int(np.argmax(dist))
        cy, cx = divmod(i, w)
        blood *= 1.0 - _pool(rng, shape, (cx, cy), 0.45 * float(dist.max()))
    if kind == "none":
        ghost, blood = blood, np.zeros(shape, np.float32)  # vessels still run where a pool would be
    if has["vessels"]:  # on the tissue; under the blood they are hidden
        v = _vessels_through(rng, shape, blood if kind != "none" else ghost, int(rng.integers(2, 4)))
        col = np.array([rng.uniform(95, 130), rng.uniform(25, 40), rng.uniform(30, 45)], np.float32)
        img = img * (1 - v[:, :, None]) + col * v[:, :, None]
    depth = cv2.GaussianBlur(blood, (0, 0), s * 0.05) + 1e-6
    col = np.array([rng.uniform(100, 170), rng.uniform(8, 30), rng.uniform(10, 35)], np.float32)
    shade = (1.0 - 0.35 * depth / max(float(depth.max()), 1e-6))[:, :, None]
    bl = col * shade * (1.0 + 0.03 * smooth_noise(rng, shape, 20))[:, :, None]
    if has["clot"]:
        core = np.clip((smooth_noise(rng, shape, 8) - 0.3) * 3, 0, 1) * (depth > 0.5 * depth.max())
        core = cv2.GaussianBlur(core.astype(np.float32), (0, 0), 3)[:, :, None]
        bl = bl * (1 - core) + np.array([45, 6, 8], np.float32) * core
    img = img * (1 - blood[:, :, None]) + bl * blood[:, :, None]
    pool = blood >= 0.5
    big = has["glare"]
    spec = (
        _highlights(
            rng,
            shape,
            pool if pool.any() else None,
            int(rng.integers(3, 7)) if big else int(rng.integers(1, 3)),
            s * (0.07 if big else 0.03),
        )
        * pool
    )
    spec = np.maximum(spec, _highlights(rng, shape, None, int(rng.integers(4, 10)) if big else 2, s * 0.025))
    img = img * (1 - spec[:, :, None]) + np.array([252, 248, 245], np.float32) * spec[:, :, None]
    inst = np.zeros(shape, np.float32)
    for _ in range(int(rng.integers(1, 3)) if has["instrument"] else 0):
        a, c = _instrument(rng, shape)
        img = img * (1 - a[:, :, None]) + c * a[:, :, None]
        inst = np.maximum(inst, a)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    rr = np.hypot((xx - w / 2) / (w / 2), (yy - h / 2) / (h / 2)) / np.sqrt(2)
    img *= (1 - (rng.uniform(0.6, 0.75) if has["vignette"] else rng.uniform(0.2, 0.4)) * rr**2)[:, :, None]
    visible = np.ones(shape, bool)
    if has["vignette"]:
        rad = np.hypot(xx - w / 2, yy - h / 2) / (0.5 * np.hypot(w, h) * rng.uniform(0.75, 0.85))
        img *= np.clip((1.0 - rad) * s * 0.05, 0, 1)[:, :, None]
        visible = rad < 0.98
    if has["smoke"]:
        veil = np.clip(rng.uniform(0.12, 0.2) + 0.04 * smooth_noise(rng, shape, 3), 0.05, 0.25)[:, :, None]
        img = img * (1 - veil) + np.array([205, 200, 198], np.float32) * veil
    img += rng.normal(0, 2.5, img.shape).astype(np.float32)
    image = np.clip(img, 0, 255).astype(np.uint8)
    if has["blur"]:
        if rng.random() < 0.5:
            image = cv2.GaussianBlur(image, (0, 0), rng.uniform(2.0, 3.5))
        else:
            kern = np.zeros((15, 15), np.float32)
            cv2.line(kern, (0, int(rng.integers(0, 15))), (14, int(rng.integers(0, 15))), 1.0, 1)
            image = cv2.filter2D(image, -1, kern / kern.sum())
    if has["jpeg"]:
        ok, enc = cv2.imencode(".jpg", image[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(25, 41))])
        image = np.ascontiguousarray(cast(np.ndarray, cv2.imdecode(enc, cv2.IMREAD_COLOR))[:, :, ::-1])
    occluded = inst >= 0.5
    gt = pool & ~occluded & visible
    return Scene(image_rgb=image, mask_gt=gt, pool_masks=(gt,), instrument_mask=occluded, seed=seed)


def scene_set(seeds: int = 3, size: tuple[int, int] = (640, 480)) -> list[tuple[str, Scene]]:
    """[(name, Scene)] over every kind x ``seeds`` seeds."""
    return [(f"{k}-{i}", make_hard_scene(k, i, size)) for k in KINDS for i in range(seeds)]
