"""Depth scale / offset check against the board plane seen in colour (``profusion calib depth``).

For every frame with the board detected in the colour image, the board pose (``cv2.solvePnP`` with the
colour camera's calibrated intrinsics) gives the plane; every registered depth pixel inside the board's
corner hull then has a predicted depth ``z_board`` along its (undistorted) ray. A robust least-squares fit
``z_board = scale * z_measured + offset`` over all frames gives the correction stored in the profile
(``depth_correction_scale`` / ``_offset``). Frames at several distances are needed to separate the scale
from the offset; with less than 15 cm of spread only the scale is fitted.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from profusion_live.calib.board import BoardSpec
from profusion_live.calib.detect import detect_board
from profusion_live.calib.profiles import CameraInfo
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

log = logging.getLogger(__name__)

__all__ = ["DepthCalibration", "board_plane_depth", "calibrate_depth", "calibrate_depth_from_source"]

MIN_POINTS_PER_VIEW = 200


@dataclass
class DepthCalibration:
    scale: float
    offset: float
    """metres: true depth = scale * measured + offset."""
    residual_before_mm: float
    residual_after_mm: float
    n_views: int
    n_points: int
    per_view: list[tuple[str, float, float]] = field(default_factory=list)
    """(view, median board distance m, mean error before correction mm)."""

    @property
    def residual_mm(self) -> float:
        return self.residual_after_mm

    def summary(self) -> str:
        lines = [(f"depth vs board plane over {self.n_views} views ({self.n_points} pixels): scale {self.scale:.5f} "
                  f"(error {(self.scale - 1) * 100:+.2f} %), offset {self.offset * 1000:+.2f} mm; RMS "
                  f"{self.residual_before_mm:.2f} mm before, {self.residual_after_mm:.2f} mm after correction")]
        for n, z, e in self.per_view:
            lines.append(f"  {n}: board at {z:.3f} m, depth off by {e:+.2f} mm")
        return "\n".join(lines)


def board_plane_depth(intr: Intrinsics, rvec: np.ndarray, tvec: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """Depth (z, metres) of the board plane along the rays of ``pixels`` [N, 2] (distorted image coordinates)."""
    import cv2

    R, _ = cv2.Rodrigues(rvec)
    n, t = R[:, 2], np.asarray(tvec, np.float64).ravel()
    D = np.asarray(intr.dist or (0.0,) * 5, np.float64)
    xy = cv2.undistortPoints(pixels.reshape(-1, 1, 2).astype(np.float64), intr.K, D).reshape(-1, 2)
    den = n[0] * xy[:, 0] + n[1] * xy[:, 1] + n[2]
    return (n @ t) / den


def calibrate_depth(frames: Iterable[tuple[str, np.ndarray, np.ndarray]], board: BoardSpec, intr: Intrinsics, *,
                    min_views: int = 2) -> DepthCalibration:
    """Fit the depth correction from (name, colour image, registered depth in metres) frames."""
    import cv2

    zm_all, zp_all, views = [], [], []
    n_frames = 0
    D = np.asarray(intr.dist or (0.0,) * 5, np.float64)
    for name, color, depth in frames:
        n_frames += 1
        if depth.shape[:2] != (intr.height, intr.width) or color.shape[:2] != depth.shape[:2]:
            raise CalibrationError(f"{name}: colour {color.shape[1]}x{color.shape[0]} and depth {depth.shape[1]}x"
                                   f"{depth.shape[0]} must both be {intr.width}x{intr.height} (registered depth)")
        det = detect_board(color, board, name)
        if det is None:
            continue
        ok, rvec, tvec = cv2.solvePnP(det.object_points.astype(np.float64), det.image_points.astype(np.float64),
                                      intr.K, D, flags=cv2.SOLVEPNP_ITERATIVE)
        if not ok:
            continue
        hull = cv2.convexHull(det.image_points.reshape(-1, 1, 2)).astype(np.float32)
        c = hull.reshape(-1, 2).mean(0)
        hull = ((hull.reshape(-1, 2) - c) * 0.9 + c).astype(np.int32)  # stay off the hull's edge
        mask = np.zeros(depth.shape[:2], np.uint8)
        cv2.fillConvexPoly(mask, hull, 1)
        v, u = np.nonzero((mask > 0) & (depth > 0) & np.isfinite(depth))
        if len(u) < MIN_POINTS_PER_VIEW:
            continue
        zp = board_plane_depth(intr, rvec, tvec, np.stack([u, v], 1).astype(np.float64))
        zm = depth[v, u].astype(np.float64)
        keep = np.abs(zm - zp) < 0.1 * zp  # not the board (a hand, a hole)
        zm_all.append(zm[keep])
        zp_all.append(zp[keep])
        views.append((name, float(np.median(zp[keep])), float(np.mean(zm[keep] - zp[keep]) * 1000)))
    if n_frames == 0:
        raise CalibrationError("no frames to check the depth against")
    if len(views) < min_views:
        raise CalibrationError(f"too few frames with the board seen in colour and depth: {len(views)} of {n_frames} "
                               f"(need {min_views}); show the board flat at a few distances")
    zm, zp = np.concatenate(zm_all), np.concatenate(zp_all)
    spread = float(np.percentile(zp, 95) - np.percentile(zp, 5))

    def fit(m: np.ndarray, p: np.ndarray) -> tuple[float, float]:
        if spread < 0.15:
            return float(np.dot(m, p) / np.dot(m, m)), 0.0
        A = np.stack([m, np.ones_like(m)], 1)
        s, o = np.linalg.lstsq(A, p, rcond=None)[0]
        return float(s), float(o)

    s, o = fit(zm, zp)
    r = zp - (s * zm + o)
    mad = float(np.median(np.abs(r - np.median(r)))) + 1e-6
    inl = np.abs(r) < 4.0 * 1.4826 * mad + 1e-4
    s, o = fit(zm[inl], zp[inl])
    if spread < 0.15:
        log.warning("the board was seen over %.0f cm of depth only: fitted the scale alone", spread * 100)
    before = float(np.sqrt(np.mean((zm[inl] - zp[inl]) ** 2)) * 1000)
    after = float(np.sqrt(np.mean((s * zm[inl] + o - zp[inl]) ** 2)) * 1000)
    return DepthCalibration(s, o, before, after, len(views), int(inl.sum()), views)


def calibrate_depth_from_source(source: str | os.PathLike[str], board: BoardSpec, info: CameraInfo, *,
                                max_frames: int | None = None, depth_scale: float | None = None,
                                stride: int = 1) -> DepthCalibration:
    """:func:`calibrate_depth` over a recording or dataset folder (colour + registered depth)."""
    from profusion_live.capture.replay import DatasetSource

    kw: dict = {"intrinsics": info.intrinsics}
    if depth_scale is not None:
        kw["depth_scale"] = depth_scale
    if max_frames is not None:
        kw["max_frames"] = max_frames
    src = DatasetSource(str(source), realtime=False, host_clock=False, stride=stride, **kw)

    def frames():
        with src:
            for f in src.frames():
                if f.color is not None:
                    yield f"frame{f.index:06d}", f.color, f.depth

    return calibrate_depth(frames(), board, info.intrinsics)
