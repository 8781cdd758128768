"""Board corner detection: ChArUco with ``cv2.aruco.CharucoDetector``, checkerboards with
``cv2.findChessboardCornersSB``. A :class:`Detection` holds matched image / object points."""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from profusion_live.calib.board import BoardSpec, make_cv_board

__all__ = ["Detection", "detect_board", "sharpness", "to_gray"]

#: Fewest corners a view must show to be used (OpenCV needs >= 4 non-collinear; more keeps views stable).
MIN_CORNERS = 8


@dataclass
class Detection:
    """Corners of one view: ``ids`` [N] (inner-corner ids, row-major), ``image_points`` [N, 2] float32 pixels,
    ``object_points`` [N, 3] float32 metres (board frame); ``size`` = (width, height) of the image."""

    name: str
    ids: np.ndarray
    image_points: np.ndarray
    object_points: np.ndarray
    size: tuple[int, int]
    sharpness: float = 0.0

    def __len__(self) -> int:
        return len(self.ids)


def to_gray(img: np.ndarray) -> np.ndarray:
    """uint8 grey image from grey / RGB / uint16 (IR) input (uint16 is stretched to its 1..99 % range)."""
    import cv2

    a = np.asarray(img)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2GRAY) if a.shape[2] == 3 else a[..., 0]
    if a.dtype != np.uint8:
        f = a.astype(np.float32)
        lo, hi = np.percentile(f, (1, 99)) if f.size else (0.0, 1.0)
        a = np.clip((f - lo) * (255.0 / max(1e-6, hi - lo)), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a)


def sharpness(gray: np.ndarray, pts: np.ndarray | None = None) -> float:
    """Variance of the Laplacian, inside the bounding box of ``pts`` when given (higher = sharper)."""
    import cv2

    g = gray
    if pts is not None and len(pts):
        x0, y0 = np.floor(pts.min(0)).astype(int)
        x1, y1 = np.ceil(pts.max(0)).astype(int)
        g = gray[max(0, y0):max(y0 + 3, y1 + 1), max(0, x0):max(x0 + 3, x1 + 1)]
    return float(cv2.Laplacian(g, cv2.CV_32F).var())


@lru_cache(maxsize=8)
def _charuco_detector(spec: BoardSpec) -> Any:
    import cv2

    board = make_cv_board(spec)
    cp = cv2.aruco.CharucoParameters()
    cp.minMarkers = 1
    dp = cv2.aruco.DetectorParameters()
    dp.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    return cv2.aruco.CharucoDetector(board, cp, dp), board


def detect_board(image: np.ndarray, spec: BoardSpec, name: str = "", *, min_corners: int = MIN_CORNERS
                 ) -> Detection | None:
    """Corners of ``spec`` in ``image``, or None when fewer than ``min_corners`` (or only collinear ones)."""
    import cv2

    gray = to_gray(image)
    h, w = gray.shape[:2]
    if spec.kind == "charuco":
        det, board = _charuco_detector(spec)
        corners, ids, _, _ = det.detectBoard(gray)
        if ids is None or len(ids) < min_corners:
            return None
        ids = ids.reshape(-1).astype(np.int32)
        img_pts = corners.reshape(-1, 2).astype(np.float32)
        if board.checkCharucoCornersCollinear(ids.reshape(-1, 1)):
            return None
        obj = board.getChessboardCorners()[ids].astype(np.float32)
    else:
        nx, ny = spec.inner_corners
        ok, corners = cv2.findChessboardCornersSB(gray, (nx, ny), flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                                  | cv2.CALIB_CB_ACCURACY)
        if not ok or corners is None:
            return None
        img_pts = corners.reshape(-1, 2).astype(np.float32)
        ids = np.arange(nx * ny, dtype=np.int32)
        obj = spec.object_points().astype(np.float32)
        # SB may return the grid starting from any corner; orient it so that id 0 is the top-left-most.
        if img_pts[0].sum() > img_pts[-1].sum():
            img_pts = img_pts[::-1].copy()
    return Detection(name, ids, img_pts, obj, (int(w), int(h)), sharpness(gray, img_pts))
