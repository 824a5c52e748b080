"""Blood segmentation: the paper's method ("paper") and a more robust default ("robust").

"paper" (Algorithm 2, lines 2-3): C_r = rgb2gray(C) - k*R with the red channel "damped" by
k < 1 (we read "damped red" as the red channel scaled by k = 0.5); blood is dark in C_r
(gray falls faster than k*R on saturated red), so C_br = C_r <= Otsu threshold, then a dilation.
No highlight handling, no hole filling, no minimum area, no dark-pixel rejection.

"robust": works on the chromaticity r = R/(R+G+B) and HSV saturation, which are insensitive to
the vignetting's multiplicative falloff; specular highlights (bright, unsaturated) and very
dark pixels (field stop, black shafts) are inpainted from their surroundings before scoring;
threshold = Otsu on the score clamped to a plausible band; then open/close, fill holes up to a
size, drop components under a minimum area. Chosen by IoU on `scenes.make_scene` (see
`vertip bench suction`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from vertip.core.errors import InvalidInputError

from .image import as_rgb_uint8

METHODS = ("paper", "robust")


@dataclass(frozen=True)
class SegmentParams:
    """Tuning of the "robust" method; sizes are fractions of min(H, W) so they scale."""

    red_damping: float = 0.5  # paper: k in C_r = gray - k*R
    paper_dilate_frac: float = 0.01
    score_floor: float = 0.52  # chromaticity r never below this counts as blood
    score_ceiling: float = 0.56  # Otsu threshold clamped into [floor, ceiling]
    min_saturation: float = 0.55
    dark_value: int = 12  # V below this is unreliable (field stop, black shafts)
    highlight_value: int = 110
    highlight_contrast: float = 1.15  # V above this multiple of the local mean brightness
    highlight_saturation: float = 0.25
    highlight_grow_frac: float = 0.03
    max_highlight_frac: float = 0.012
    open_frac: float = 0.006
    close_frac: float = 0.012
    max_hole_frac: float = 0.0008  # holes up to this fraction of the image are filled (noise; glare: above)
    min_area_frac: float = 0.0015  # components below this fraction of the image are dropped
    vessel_open_frac: float = 0.014  # opening radius: structures narrower than ~2x this are cut off pools
    smoke_compensation: bool = True  # see segment_robust; misfires on views with only thin films left
    haze_min_level: float = 35.0  # darkest-channel level (2nd percentile) above which a view counts as smoky
    veil_grey: float = 205.0  # grey level of the smoke veil
    hazy_dark_ratio: float = 0.8  # ... and its median brightness below this x the tissue's
    hazy_score_floor: float = 0.6  # chromaticity floor on the veil-removed view
    max_hazy_blood: float = 0.4  # haze compensation is trusted only if it finds at most this much blood
    max_glare_frac: float = 0.025  # ... and inner ones (not touching the image edge as shafts do) up to this


DEFAULT_PARAMS = SegmentParams()


def _disk(radius_px: float) -> np.ndarray:
    r = max(1, int(round(radius_px)))
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)))


def _wide_blur(x: np.ndarray, sigma_px: float) -> np.ndarray:
    """Large-sigma Gaussian blur done at 1/8 resolution (same result to a few grey levels)."""
    h, w = x.shape[:2]
    f = 8
    small = cv2.resize(x, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), max(0.5, sigma_px / f))
    return np.asarray(cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR))


def segment_paper(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> np.ndarray:
    """Algorithm 2, lines 2-3: gray - k*R, Otsu binarise (blood = low), dilate."""
    img = as_rgb_uint8(rgb)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    c_r = gray - params.red_damping * img[:, :, 0].astype(np.float32)
    c8 = np.clip(c_r - c_r.min(), 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(c8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    mask = (c8 <= t).astype(np.uint8)  # Otsu: > t is the bright class
    mask = cv2.dilate(mask, _disk(params.paper_dilate_frac * min(img.shape[:2])))
    return np.asarray(mask.astype(bool))


def blood_score(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """(score, unreliable): red chromaticity after inpainting highlights and dark pixels."""
    img = as_rgb_uint8(rgb)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    s, v = hsv[:, :, 1], hsv[:, :, 2]
    v_local = _wide_blur(v.astype(np.float32), 0.05 * min(img.shape[:2]))
    spec = (
        (v >= params.highlight_value)
        & (v >= params.highlight_contrast * v_local)
        & (s <= params.highlight_saturation * 255)
    )
    # Highlights are small; big unsaturated components are instruments and must not be
    # inpainted with the blood around them.
    n, lab, stats, _ = cv2.connectedComponentsWithStats(spec.astype(np.uint8), connectivity=8)
    hh, ww = spec.shape
    x, y, bw, bh = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3]
    inner = (x > 0) & (y > 0) & (x + bw < ww) & (y + bh < hh)  # shafts enter from the image edge
    small = (stats[:, 4] <= params.max_highlight_frac * spec.size) | (
        inner & (stats[:, 4] <= params.max_glare_frac * spec.size)
    )
    small[0] = False
    spec = small[lab]
    dark = v < params.dark_value
    if spec.any():
        # The soft rim of a highlight (white blended into red) is neither: inpaint it too.
        # Dark pixels are not inpainted (the field stop is large); they are just not blood.
        bad8 = cv2.dilate(spec.astype(np.uint8), _disk(params.highlight_grow_frac * min(img.shape[:2])))
        img = cv2.inpaint(img, bad8, 3, cv2.INPAINT_TELEA)
    img = cv2.GaussianBlur(img, (0, 0), max(0.8, min(img.shape[:2]) * 0.002))
    f = img.astype(np.float32)
    r = (f[:, :, 0] + 1.0) / (f.sum(axis=2) + 3.0)
    sat = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)[:, :, 1].astype(np.float32) / 255.0
    score = np.where(sat >= params.min_saturation, r, np.minimum(r, params.score_floor - 0.01))
    return score, dark


def fill_holes(mask: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill background components not touching the border and not larger than ``max_hole_px``."""
    inv = (~mask).astype(np.uint8)
    n, lab, stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    h, w = mask.shape
    x, y, bw, bh, area = stats[:, 0], stats[:, 1], stats[:, 2], stats[:, 3], stats[:, 4]
    border = (x == 0) | (y == 0) | (x + bw == w) | (y + bh == h)
    fill = (~border) & (area <= max_hole_px)
    fill[0] = False
    return np.asarray(mask | fill[lab])


def remove_small(mask: np.ndarray, min_px: int) -> np.ndarray:
    """``mask`` without its 8-connected components smaller than ``min_px`` pixels."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, 4] >= min_px
    keep[0] = False
    return np.asarray(keep[lab])


def haze_veil(img: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> float:
    """Grey veil (smoke) level in [0, 1): the darkest channel of the darkest non-black pixels.
    Clear views have near-black channels (blood's green and blue); a veil lifts them all."""
    sub = img[::3, ::3]  # a percentile needs no full-resolution sample
    lo = sub.min(axis=2)
    valid = sub.max(axis=2) >= params.dark_value * 4
    if valid.sum() < 64:
        return 0.0
    p = float(np.percentile(lo[valid], 2))
    return p / params.veil_grey if p >= params.haze_min_level else 0.0


def segment_robust(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> np.ndarray:
    """Blood mask; a smoky view (``haze_veil``) is also segmented with the veil removed, and
    that mask is used when it finds more blood yet no more than ``max_hazy_blood`` of the view
    (a blood-free smoky view would otherwise turn red everywhere)."""
    img = as_rgb_uint8(rgb)
    mask = _segment_once(img, params)
    a = haze_veil(img, params) if params.smoke_compensation else 0.0
    if a > 0:
        clear = np.clip((img.astype(np.float32) - a * params.veil_grey) / (1.0 - a), 0, 255).astype(np.uint8)
        # removing the veil also reddens tissue: demand a clearly red score there
        alt = _segment_once(
            clear,
            replace(
                params,
                score_floor=params.hazy_score_floor,
                score_ceiling=max(params.score_ceiling, params.hazy_score_floor),
            ),
        )
        # blood under smoke is still darker than the tissue around it; reddened tissue is not
        v = img.max(axis=2)
        dark_enough = (
            alt.any() and (~alt).any() and float(np.median(v[alt])) < params.hazy_dark_ratio * float(np.median(v[~alt]))
        )
        if dark_enough and mask.mean() < alt.mean() <= params.max_hazy_blood:
            return alt
    return mask


def _segment_once(img: np.ndarray, params: SegmentParams) -> np.ndarray:
    h, w = img.shape[:2]
    side, npx = min(h, w), h * w
    score, dark = blood_score(img, params)
    s8 = np.clip((score - 0.3) * 400.0, 0, 255).astype(np.uint8)  # r in [0.3, 0.94] -> 0..255
    valid = ~dark
    t8, _ = (
        cv2.threshold(s8[valid].reshape(-1, 1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
        if valid.sum() > 16
        else (255.0, None)
    )
    t = float(np.clip(t8 / 400.0 + 0.3, params.score_floor, params.score_ceiling))
    raw = ((score > t) & valid).astype(np.uint8)
    # Vessels crossing a pool have the blood's colour: an opening wider than a vessel cuts them
    # off, then a geodesic dilation within the raw mask gives the pool back its shaved rim.
    r_v = params.vessel_open_frac * side
    mask = cv2.morphologyEx(raw, cv2.MORPH_OPEN, _disk(r_v))
    k3 = np.ones((3, 3), np.uint8)
    for _ in range(int(np.ceil(r_v))):
        mask = cv2.dilate(mask, k3) & raw
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(params.close_frac * side)).astype(bool)
    out = fill_holes(mask, int(params.max_hole_frac * npx))
    return remove_small(out, max(4, int(params.min_area_frac * npx)))


def segment_blood(
    image_rgb: np.ndarray, *, method: str = "robust", params: SegmentParams = DEFAULT_PARAMS
) -> np.ndarray:
    """Boolean (H, W) blood mask of ``image_rgb`` by ``method`` ("robust" or "paper")."""
    if method == "robust":
        return segment_robust(image_rgb, params)
    if method == "paper":
        return segment_paper(image_rgb, params)
    raise InvalidInputError(f"unknown segmentation method {method!r}; choose one of {METHODS}")


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
