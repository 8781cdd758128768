"""Software depth -> colour registration of live frames, for sources whose depth is not hardware-aligned.

A source delivers unregistered frames as depth on the depth sensor's grid with the colour image in
``frame.meta["color_raw"]``. With a calibration that has the depth sensor's intrinsics and ``T_color_depth``
(a profile written by ``profusion calib extrinsics``, or the camera's factory values), :class:`Registrar`
turns each into a registered, pinhole frame: depth undistorted (nearest) when its lens model has
distortion, warped into the colour camera (``profusion_live.ops.register``: z-buffered forward projection),
colour undistorted; the frame's intrinsics are the colour camera's pinhole intrinsics.
"""
from __future__ import annotations

import dataclasses
import logging

import numpy as np

from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

__all__ = ["Registrar"]


class Registrar:
    """Registers frames of one depth sensor to one colour camera (remap tables cached)."""

    def __init__(self, depth_intr: Intrinsics, color_intr: Intrinsics, T_color_depth: np.ndarray, *,
                 max_rel_jump: float = 0.05) -> None:
        from profusion_live.calib.undistort import Undistorter, has_distortion

        T = np.asarray(T_color_depth, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise CalibrationError(f"T_color_depth must be a finite 4x4 matrix, got shape {T.shape}")
        self.depth_intr, self.color_intr, self.T = depth_intr, color_intr, T
        self.max_rel_jump = float(max_rel_jump)
        self._und_d = Undistorter(depth_intr) if has_distortion(depth_intr) else None
        self._und_c = Undistorter(color_intr) if has_distortion(color_intr) else None
        self.pinhole = dataclasses.replace(color_intr, dist=())
        self._depth_pin = dataclasses.replace(depth_intr, dist=())

    def __call__(self, frame: RGBDFrame) -> RGBDFrame:
        """The registered frame; a frame without ``meta['color_raw']`` gets depth only (colour None)."""
        from profusion_live.ops.register import register_depth

        depth = frame.depth
        if depth.shape != (self.depth_intr.height, self.depth_intr.width):
            intr = self.depth_intr
            raise CalibrationError(f"depth frame is {depth.shape[1]}x{depth.shape[0]} but the depth calibration is "
                                   f"for {intr.width}x{intr.height}")
        if self._und_d is not None:
            depth = self._und_d.depth(depth)
        reg = register_depth(depth, self._depth_pin, self.T, self.pinhole, max_rel_jump=self.max_rel_jump)
        meta = dict(frame.meta)
        color = meta.pop("color_raw", None)
        if color is not None:
            if color.shape[:2] != (self.color_intr.height, self.color_intr.width):
                log.warning("colour frame is %dx%d, the calibration is for %dx%d; frame without colour",
                            color.shape[1], color.shape[0], self.color_intr.width, self.color_intr.height)
                color = None
            elif self._und_c is not None:
                color = self._und_c.color(color)
        meta["registered_by"] = "software"
        return dataclasses.replace(frame, depth=reg, color=color, intrinsics=self.pinhole, meta=meta)
