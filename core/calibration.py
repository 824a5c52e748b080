"""Camera-to-RCM calibration from images of a ChArUco board at a known pose in the RCM frame.

The board is fixed to the frame at a surveyed pose ``board_to_rcm`` (4x4, p_rcm = H p_board).
For an eye-to-hand camera the scene is static, so the ChArUco corners of every image are pooled
into one PnP problem (more images = less corner noise). Result:
camera_to_rcm = board_to_rcm @ inv(cam_from_board), with the reprojection error per image.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from .errors import InvalidInputError
from .types import Intrinsics


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco calibration board: squares (columns, rows), square and marker sizes (mm), ArUco dictionary."""

    squares: tuple[int, int] = (5, 7)  # (columns, rows)
    square_mm: float = 20.0
    marker_mm: float = 15.0
    dictionary: int = cv2.aruco.DICT_4X4_50

    def board(self) -> cv2.aruco.CharucoBoard:
        """The OpenCV ChArUco board of this spec (square and marker sizes in mm)."""
        return cv2.aruco.CharucoBoard(
            self.squares, self.square_mm, self.marker_mm, cv2.aruco.getPredefinedDictionary(self.dictionary)
        )


DEFAULT_BOARD = BoardSpec()


@dataclass(frozen=True)
class CalibrationResult:
    """Eye-to-hand calibration: camera -> RCM and camera <- board poses (4x4, mm) and the reprojection error (px)."""

    camera_to_rcm: np.ndarray  # (4, 4)
    cam_from_board: np.ndarray  # (4, 4)
    reprojection_rms_px: float
    per_image_rms_px: tuple[float, ...]
    n_images: int
    n_corners: int

    def report(self) -> dict[str, Any]:
        """JSON-ready summary: reprojection RMS in px (overall and per image) and the camera -> RCM pose."""
        return {
            "reprojection_rms_px": self.reprojection_rms_px,
            "per_image_rms_px": list(self.per_image_rms_px),
            "n_images": self.n_images,
            "n_corners": self.n_corners,
            "camera_position_rcm_mm": self.camera_to_rcm[:3, 3].tolist(),
        }


def detect_corners(image_rgb: np.ndarray, spec: BoardSpec = DEFAULT_BOARD) -> tuple[np.ndarray, np.ndarray]:
    """ChArUco corners (n, 2) px and their ids (n,) in one RGB image (empty arrays if none)."""
    img = np.asarray(image_rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise InvalidInputError("image must be (H, W, 3) uint8 RGB")
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    det = cv2.aruco.CharucoDetector(spec.board())
    corners, ids, _, _ = det.detectBoard(gray)
    if ids is None or len(ids) == 0:
        return np.zeros((0, 2)), np.zeros(0, int)
    return corners.reshape(-1, 2).astype(float), ids.reshape(-1).astype(int)


def _h_from(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    h = np.eye(4)
    h[:3, :3] = cv2.Rodrigues(rvec)[0]
    h[:3, 3] = np.asarray(tvec).reshape(3)
    return h


def calibrate_camera_to_rcm(
    images_rgb: Sequence[np.ndarray],
    intrinsics: Intrinsics,
    board_to_rcm: np.ndarray,
    *,
    spec: BoardSpec = DEFAULT_BOARD,
    dist_coeffs: np.ndarray | None = None,
    min_corners: int = 8,
) -> CalibrationResult:
    """Pool the ChArUco corners of all images (static camera and board) and solve one PnP."""
    board_to_rcm = np.asarray(board_to_rcm, float)
    if board_to_rcm.shape != (4, 4) or not np.all(np.isfinite(board_to_rcm)):
        raise InvalidInputError("board_to_rcm must be a finite 4x4 matrix")
    obj_all = spec.board().getChessboardCorners()
    k = intrinsics.matrix()
    dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, float)
    per = []
    for img in images_rgb:
        c, ids = detect_corners(img, spec)
        if len(ids) >= 4:
            per.append((np.asarray(obj_all)[ids].astype(np.float64), c))
    n = sum(len(c) for _, c in per)
    if n < min_corners:
        raise InvalidInputError(f"only {n} ChArUco corners found in {len(per)} usable image(s); need {min_corners}")
    obj = np.concatenate([o for o, _ in per])
    img_pts = np.concatenate([c for _, c in per])
    ok, rvec, tvec = cv2.solvePnP(obj, img_pts, k, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise InvalidInputError("PnP failed on the detected board corners")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img_pts, k, dist, rvec, tvec)
    rms_each = []
    for o, c in per:
        proj, _ = cv2.projectPoints(o, rvec, tvec, k, dist)
        rms_each.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, axis=1)))))
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img_pts) ** 2, axis=1))))
    cam_from_board = _h_from(rvec, tvec)
    cam_to_rcm = board_to_rcm @ np.linalg.inv(cam_from_board)
    return CalibrationResult(
        camera_to_rcm=cam_to_rcm,
        cam_from_board=cam_from_board,
        reprojection_rms_px=rms,
        per_image_rms_px=tuple(rms_each),
        n_images=len(per),
        n_corners=int(n),
    )


def pose_error(h_a: np.ndarray, h_b: np.ndarray) -> tuple[float, float]:
    """(translation mm, rotation deg) between two 4x4 poses."""
    d = np.linalg.inv(h_a) @ h_b
    ang = float(np.degrees(np.arccos(np.clip((np.trace(d[:3, :3]) - 1) / 2, -1.0, 1.0))))
    return float(np.linalg.norm(h_a[:3, 3] - h_b[:3, 3])), ang
