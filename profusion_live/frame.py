"""Frames and intrinsics: the data every stage exchanges.

Conventions: depth in metres (float32, 0 = invalid), color uint8 RGB HxWx3,
poses ``T_world_cam`` (4x4 camera-to-world, OpenCV axes), timestamps in seconds (float)
as given by the dataset, or the frame index where the dataset has none.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from profusion_live.errors import CalibrationError


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of ``width`` x ``height`` pixels."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    dist: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals):
            raise CalibrationError(f"intrinsics must be finite numbers, got fx={self.fx} fy={self.fy} cx={self.cx} cy={self.cy}")
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(f"focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"image size must be positive, got {self.width}x{self.height}")

    def check_plausible(self, source: str = "intrinsics") -> None:
        """Raise CalibrationError unless the principal point lies inside the image and both fields of view
        are 10-170 degrees (catches intrinsics of another image size, or typos such as fx = 1e-6)."""
        w, h = int(self.width), int(self.height)
        if not (0.0 <= self.cx <= w and 0.0 <= self.cy <= h):
            raise CalibrationError(f"{source}: principal point ({self.cx:g}, {self.cy:g}) lies outside the "
                                   f"{w}x{h} image; are these intrinsics for this image size?")
        for axis, f, n in (("x", self.fx, w), ("y", self.fy, h)):
            fov = math.degrees(2.0 * math.atan(n / (2.0 * f)))
            if not 10.0 <= fov <= 170.0:
                raise CalibrationError(f"{source}: f{axis} = {f:g} gives a {fov:.3g} degree field of view over "
                                       f"{n} pixels (plausible: 10-170 degrees); are these intrinsics for this "
                                       f"image size?")

    @property
    def K(self) -> np.ndarray:
        """3x3 camera matrix (float64)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, s: float) -> "Intrinsics":
        """Intrinsics of the image resized by factor ``s`` (pixel-centre convention)."""
        return Intrinsics(
            self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
            int(round(self.width * s)), int(round(self.height * s)), self.dist,
        )

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)


@dataclass(frozen=True)
class RGBDFrame:
    """One registered RGB-D frame.

    ``depth`` is float32 metres (HxW, 0 where invalid), ``color`` uint8 RGB (HxWx3) or None.
    ``T_world_cam_gt`` is the ground-truth pose when the dataset has one.
    """

    index: int
    timestamp: float
    depth: np.ndarray
    color: np.ndarray | None
    intrinsics: Intrinsics
    T_world_cam_gt: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    @property
    def valid_ratio(self) -> float:
        """Share of pixels with valid (finite, > 0) depth."""
        d = self.depth
        return float(np.count_nonzero((d > 0) & (d < np.inf))) / max(1, d.size)  # NaN compares False
