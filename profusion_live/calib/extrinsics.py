"""Depth-to-colour extrinsics: stereo calibration of the IR (depth) camera against the colour camera.

The board is shown to both cameras at the same moments (IR images: the depth sensor's infrared stream, with
the projector covered or off for structured-light cameras). Corners seen in both views of a pair are matched
by id; each camera's intrinsics are taken from its profile or calibrated from its own views first, then
``cv2.stereoCalibrate`` with fixed intrinsics gives ``X_color = R X_ir + t``, i.e. ``T_color_depth``.
(For Kinect-style sensors the depth image lies on the IR camera's grid; a residual IR/depth pixel offset, if any,
is not modelled.)
"""
from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from profusion_live.calib.board import BoardSpec
from profusion_live.calib.detect import MIN_CORNERS, Detection, detect_board
from profusion_live.calib.intrinsics import MIN_VIEWS, calibrate_intrinsics, iter_images, select_views
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

log = logging.getLogger(__name__)

__all__ = ["ExtrinsicsResult", "calibrate_extrinsics", "calibrate_extrinsics_from_folders", "rotation_angle_deg"]


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))


@dataclass
class ExtrinsicsResult:
    T_color_depth: np.ndarray
    """4x4 colour-from-depth (IR) transform, metres."""
    rms: float
    """Stereo RMS reprojection error (pixels, both cameras)."""
    n_pairs: int
    ir_intrinsics: Intrinsics
    color_intrinsics: Intrinsics

    def summary(self) -> str:
        t = self.T_color_depth[:3, 3] * 1000.0
        return (f"T_color_depth from {self.n_pairs} view pairs, stereo RMS {self.rms:.3f} px: translation "
                f"[{t[0]:.2f}, {t[1]:.2f}, {t[2]:.2f}] mm (baseline {np.linalg.norm(t):.2f} mm), rotation "
                f"{rotation_angle_deg(self.T_color_depth[:3, :3]):.3f} deg")


def _pairs(ir: list[Detection | None], color: list[Detection | None], min_common: int
           ) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    out = []
    for a, b in zip(ir, color):
        if a is None or b is None:
            continue
        common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
        if len(common) >= min_common:
            out.append((a.object_points[ia], a.image_points[ia], b.image_points[ib]))
    return out


def calibrate_extrinsics(pairs: Iterable[tuple[str, np.ndarray, np.ndarray]], board: BoardSpec, *,
                         ir_intrinsics: Intrinsics | None = None, color_intrinsics: Intrinsics | None = None,
                         min_pairs: int = 3) -> ExtrinsicsResult:
    """Stereo-calibrate from (name, IR image, colour image) pairs taken at the same moments."""
    import cv2

    ir_d: list[Detection | None] = []
    co_d: list[Detection | None] = []
    sizes: dict[str, tuple[int, int]] = {}
    for name, ir, co in pairs:
        for key, img in (("ir", ir), ("color", co)):
            s = (int(img.shape[1]), int(img.shape[0]))
            if sizes.setdefault(key, s) != s:
                raise CalibrationError(f"inconsistent {key} image sizes: {sizes[key]} and {s} ({name})")
        ir_d.append(detect_board(ir, board, f"{name} (ir)"))
        co_d.append(detect_board(co, board, f"{name} (color)"))
    if not ir_d:
        raise CalibrationError("no image pairs to calibrate from")
    if not any(d is not None for d in ir_d):
        raise CalibrationError(f"board not found in any of the {len(ir_d)} IR images (cover the IR projector, "
                               "light the board with an IR lamp or daylight)")
    if not any(d is not None for d in co_d):
        raise CalibrationError(f"board not found in any of the {len(co_d)} colour images")

    def intr_of(dets: list[Detection | None], given: Intrinsics | None, key: str) -> Intrinsics:
        if given is not None:
            if (given.width, given.height) != sizes[key]:
                raise CalibrationError(f"the {key} profile is for {given.width}x{given.height} images but the {key} "
                                       f"images are {sizes[key][0]}x{sizes[key][1]}")
            return given
        views, rej = select_views([d for d in dets if d is not None])
        if len(views) < MIN_VIEWS:
            raise CalibrationError(f"too few {key} views to calibrate its intrinsics ({len(views)}, need "
                                   f"{MIN_VIEWS}); give --{key}-intrinsics or more views")
        return calibrate_intrinsics(views, sizes[key], rejected=rej).intrinsics

    Ki, Kc = intr_of(ir_d, ir_intrinsics, "ir"), intr_of(co_d, color_intrinsics, "color")
    pr = _pairs(ir_d, co_d, MIN_CORNERS)
    if len(pr) < min_pairs:
        raise CalibrationError(f"too few view pairs with the board in both cameras: {len(pr)} (need {min_pairs})")
    obj = [p[0].astype(np.float32).reshape(-1, 1, 3) for p in pr]
    pi = [p[1].astype(np.float32).reshape(-1, 1, 2) for p in pr]
    pc = [p[2].astype(np.float32).reshape(-1, 1, 2) for p in pr]

    def dist(k: Intrinsics) -> np.ndarray:
        return np.asarray(k.dist or (0.0,) * 5, dtype=np.float64)

    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    rms, _, _, _, _, R, t, _, _ = cv2.stereoCalibrate(obj, pi, pc, Ki.K, dist(Ki), Kc.K, dist(Kc), sizes["color"],
                                                      flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, np.asarray(t).ravel()
    if not np.isfinite(T).all():
        raise CalibrationError("stereo calibration diverged; use more varied view pairs")
    return ExtrinsicsResult(T, float(rms), len(pr), Ki, Kc)


def calibrate_extrinsics_from_folders(ir_dir: str | os.PathLike[str], color_dir: str | os.PathLike[str],
                                      board: BoardSpec, **kw) -> ExtrinsicsResult:
    """Pairs from two image folders, matched by sorted order (the same number of images in each)."""
    ir = list(iter_images(Path(ir_dir)))
    co = list(iter_images(Path(color_dir)))
    if len(ir) != len(co):
        raise CalibrationError(f"{ir_dir} has {len(ir)} images but {color_dir} has {len(co)}; the IR and colour "
                               "images must be taken in pairs")
    return calibrate_extrinsics(((f"{a[0]}|{b[0]}", a[1], b[1]) for a, b in zip(ir, co)), board, **kw)
