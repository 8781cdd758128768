"""Distortion removed on input, so that the volume and RO always see pinhole images.

An :class:`Undistorter` holds the remap tables of one camera (``cv2.initUndistortRectifyMap``, computed once
and cached per :class:`Intrinsics`). The output keeps the camera matrix (fx, fy, cx, cy) and image size and
drops the distortion: ``undistorter.pinhole``. Colour is resampled bilinearly; depth by nearest neighbour
(interpolating across a depth edge would invent surfaces), so every output depth is a measured value.
"""
from __future__ import annotations

import dataclasses
import logging
from functools import lru_cache

import numpy as np

from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

__all__ = ["Undistorter", "get_undistorter", "has_distortion", "undistort_frame"]


def has_distortion(intr: Intrinsics | None) -> bool:
    """The intrinsics carry a non-zero distortion coefficient."""
    return intr is not None and any(float(x) != 0.0 for x in intr.dist)


class Undistorter:
    """Remap tables of one distorted camera to its pinhole twin (same K, same size, no distortion)."""

    def __init__(self, intr: Intrinsics) -> None:
        import cv2

        self.intrinsics = intr
        self.pinhole = dataclasses.replace(intr, dist=())
        size = (int(intr.width), int(intr.height))
        D = np.asarray(intr.dist, dtype=np.float64)
        K = intr.K
        # float maps for colour (bilinear), and integer nearest maps for depth
        self.map_x, self.map_y = cv2.initUndistortRectifyMap(K, D, None, K, size, cv2.CV_32FC1)
        self._nn_x = np.rint(self.map_x).astype(np.float32)
        self._nn_y = np.rint(self.map_y).astype(np.float32)

    def _check(self, img: np.ndarray) -> None:
        if img.shape[:2] != (self.intrinsics.height, self.intrinsics.width):
            from profusion_live.errors import CalibrationError

            raise CalibrationError(f"image is {img.shape[1]}x{img.shape[0]} but the calibration is for "
                                   f"{self.intrinsics.width}x{self.intrinsics.height}")

    def color(self, img: np.ndarray) -> np.ndarray:
        """The colour (or grey) image resampled onto the pinhole grid (bilinear, black outside)."""
        import cv2

        self._check(img)
        return cv2.remap(img, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)

    def depth(self, depth: np.ndarray) -> np.ndarray:
        """The depth image on the pinhole grid (nearest measured value; 0 outside the sensor)."""
        import cv2

        self._check(depth)
        return cv2.remap(depth, self._nn_x, self._nn_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=0)


@lru_cache(maxsize=16)
def get_undistorter(intr: Intrinsics) -> Undistorter:
    """The cached :class:`Undistorter` of ``intr`` (tables are built once per camera)."""
    log.info("undistorting input on the fly (dist %s)", ", ".join(f"{x:.4g}" for x in intr.dist))
    return Undistorter(intr)


def undistort_frame(frame: RGBDFrame) -> RGBDFrame:
    """``frame`` with colour and depth undistorted and pinhole intrinsics; unchanged without distortion.

    Colour and depth share the grid of ``frame.intrinsics`` (a registered frame), so both are remapped.
    """
    if not has_distortion(frame.intrinsics):
        return frame
    u = get_undistorter(frame.intrinsics)
    color = None if frame.color is None else u.color(frame.color)
    return dataclasses.replace(frame, depth=u.depth(frame.depth), color=color, intrinsics=u.pinhole,
                               meta={**frame.meta, "undistorted": True})
