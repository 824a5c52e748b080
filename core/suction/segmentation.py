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

from dataclasses import dataclass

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
    highlight_grow_frac: float = 0.012
    max_highlight_frac: float = 0.012
    open_frac: float = 0.006
    close_frac: float = 0.012
    max_hole_frac: float = 0.02  # holes up to this fraction of the image are filled
    min_area_frac: float = 0.0015  # components below this fraction of the image are dropped


DEFAULT_PARAMS = SegmentParams()


def _disk(radius_px: float) -> np.ndarray:
    r = max(1, int(round(radius_px)))
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def _wide_blur(x: np.ndarray, sigma_px: float) -> np.ndarray:
    """Large-sigma Gaussian blur done at 1/8 resolution (same result to a few grey levels)."""
    h, w = x.shape[:2]
    f = 8
    small = cv2.resize(x, (max(1, w // f), max(1, h // f)), interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), max(0.5, sigma_px / f))
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def segment_paper(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> np.ndarray:
    """Algorithm 2, lines 2-3: gray - k*R, Otsu binarise (blood = low), dilate."""
    img = as_rgb_uint8(rgb)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32)
    c_r = gray - params.red_damping * img[:, :, 0].astype(np.float32)
    c8 = np.clip(c_r - c_r.min(), 0, 255).astype(np.uint8)
    t, _ = cv2.threshold(c8, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    mask = (c8 <= t).astype(np.uint8)  # Otsu: > t is the bright class
    mask = cv2.dilate(mask, _disk(params.paper_dilate_frac * min(img.shape[:2])))
    return mask.astype(bool)


def blood_score(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> tuple[np.ndarray, np.ndarray]:
    """(score, unreliable): red chromaticity after inpainting highlights and dark pixels."""
    img = as_rgb_uint8(rgb)
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    s, v = hsv[:, :, 1], hsv[:, :, 2]
    v_local = _wide_blur(v.astype(np.float32), 0.05 * min(img.shape[:2]))
    spec = ((v >= params.highlight_value) & (v >= params.highlight_contrast * v_local)
            & (s <= params.highlight_saturation * 255))
    # Highlights are small; big unsaturated components are instruments and must not be
    # inpainted with the blood around them.
    n, lab, stats, _ = cv2.connectedComponentsWithStats(spec.astype(np.uint8), connectivity=8)
    small = stats[:, 4] <= params.max_highlight_frac * spec.size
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
    return mask | fill[lab]


def remove_small(mask: np.ndarray, min_px: int) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = stats[:, 4] >= min_px
    keep[0] = False
    return keep[lab]


def segment_robust(rgb: np.ndarray, params: SegmentParams = DEFAULT_PARAMS) -> np.ndarray:
    img = as_rgb_uint8(rgb)
    h, w = img.shape[:2]
    side, npx = min(h, w), h * w
    score, dark = blood_score(img, params)
    s8 = np.clip((score - 0.3) * 400.0, 0, 255).astype(np.uint8)  # r in [0.3, 0.94] -> 0..255
    valid = ~dark
    t8, _ = cv2.threshold(s8[valid].reshape(-1, 1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU) \
        if valid.sum() > 16 else (255.0, None)
    t = float(np.clip(t8 / 400.0 + 0.3, params.score_floor, params.score_ceiling))
    mask = ((score > t) & valid).astype(np.uint8)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, _disk(params.open_frac * side))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, _disk(params.close_frac * side))
    out = fill_holes(mask.astype(bool), int(params.max_hole_frac * npx))
    return remove_small(out, max(4, int(params.min_area_frac * npx)))


def segment_blood(image_rgb: np.ndarray, *, method: str = "robust",
                  params: SegmentParams = DEFAULT_PARAMS) -> np.ndarray:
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
