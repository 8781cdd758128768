"""Frames and intrinsics: the data every stage exchanges.

Conventions: depth in metres (float32, 0 = invalid), color uint8 RGB HxWx3,
poses ``T_world_cam`` (4x4 camera-to-world, OpenCV axes), timestamps in seconds (float)
as given by the dataset, or the frame index where the dataset has none.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from profusion_live.errors import CalibrationError

INVALID_RAW_DEPTH = (0, 65535)
"""Raw uint16 depth values treated as invalid (0 m) everywhere: no reading, and the saturated 16-bit value
that 7-Scenes and several sensors (Orbbec among them) use for "no depth"."""


def depth_to_metres(raw: np.ndarray, units_per_m: float) -> np.ndarray:
    """Raw uint16 depth -> float32 metres (``raw / units_per_m``), 0 where the raw value is invalid
    (:data:`INVALID_RAW_DEPTH`). The one conversion of datasets, replays and cameras."""
    d = raw.astype(np.float32) / np.float32(units_per_m)
    invalid = raw == INVALID_RAW_DEPTH[0]
    for v in INVALID_RAW_DEPTH[1:]:
        invalid |= raw == v
    d[invalid] = 0.0
    return d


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

    def scaled(self, s: float) -> Intrinsics:
        """Intrinsics of the image resized by factor ``s`` (pixel-centre convention)."""
        return Intrinsics(
            self.fx * s, self.fy * s, (self.cx + 0.5) * s - 0.5, (self.cy + 0.5) * s - 0.5,
            round(self.width * s), round(self.height * s), self.dist,
        )

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.fx, self.fy, self.cx, self.cy)

    def camera_info(self) -> dict[str, Any]:
        """The ROS ``CameraInfo`` / Foxglove ``CameraCalibration`` fields of these intrinsics (row-major lists):
        ``width``, ``height``, ``distortion_model`` (``plumb_bob`` for up to 5 coefficients, else
        ``rational_polynomial``), ``D`` (zeros when undistorted), ``K`` (3x3), ``R`` (identity), ``P`` (3x4).
        The one builder of these lists (recordings and the live view)."""
        d = [float(x) for x in self.dist]
        return {"width": int(self.width), "height": int(self.height),
                "distortion_model": "rational_polynomial" if len(d) > 5 else "plumb_bob",
                "D": d or [0.0] * 5,
                "K": [self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0],
                "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "P": [self.fx, 0.0, self.cx, 0.0, 0.0, self.fy, self.cy, 0.0, 0.0, 0.0, 1.0, 0.0]}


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


@dataclass(frozen=True)
class ImuSample:
    """One IMU reading: the single IMU type from capture to tracker (``frame.meta["imu"]`` is a list of these).

    ``gyro`` is the angular rate in rad/s, ``accel`` the specific force in m/s^2 (either may be None when the
    device delivered only one of them at this time), both in the axes named by ``frame``: ``"imu"`` (the
    device's IMU axes; ``frame.meta["imu_R_cam_imu"]``, a 3x3 rotation of IMU axes into the camera's, maps
    them to the camera) or ``"camera"`` (already in the OpenCV camera axes of the frame).
    """

    t_ns: int
    """Device timestamp in nanoseconds (the clock of the frames' ``device_ts_ns``)."""
    gyro: tuple[float, float, float] | None = None
    accel: tuple[float, float, float] | None = None
    frame: str = "imu"

    def __post_init__(self) -> None:
        if self.frame not in IMU_FRAMES:
            raise ValueError(f"ImuSample.frame must be one of {IMU_FRAMES}, got {self.frame!r}")
        for name in ("gyro", "accel"):
            v = getattr(self, name)
            if v is not None:
                t = tuple(float(x) for x in v)
                if len(t) != 3:
                    raise ValueError(f"ImuSample.{name} needs 3 values, got {len(t)}")
                object.__setattr__(self, name, t)
        object.__setattr__(self, "t_ns", int(self.t_ns))


#: Axes an :class:`ImuSample` can be expressed in.
IMU_FRAMES = ("imu", "camera")
