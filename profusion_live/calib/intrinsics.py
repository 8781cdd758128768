"""Intrinsic calibration from board views: detection, frame selection, ``cv2.calibrateCamera``, reports.

Frame selection (``select_views``), in order:

1. *sharpness*: views whose Laplacian variance inside the board is below ``min_sharpness_ratio`` x the
   median of all views are dropped (motion blur);
2. *near-duplicates*: a view whose corners lie within ``dup_px`` (mean, over the shared corner ids) of an
   already kept, sharper view is dropped (a camera held still gives many copies of one view);
3. *coverage and pose diversity*: when more than ``max_views`` remain, views are picked greedily, each time
   the one adding the most uncovered cells of a 8x6 image grid plus the largest distance in pose space
   (board centre, apparent size, tilt from the homography) to the views picked so far.

The camera model is OpenCV's ``plumb_bob`` (k1, k2, p1, p2, k3) with k3 fixed at 0 by default (ROS
``camera_calibration`` does the same: k3 is poorly determined from a hand-held board), ``rational``
adds k3..k6. Views whose error exceeds 3x the median (and 1 px) are removed once and the camera re-fitted.
"""
from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.calib.board import BoardSpec
from profusion_live.calib.detect import MIN_CORNERS, Detection, detect_board, to_gray
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

log = logging.getLogger(__name__)

__all__ = [
    "CalibrationResult",
    "calibrate_from_images",
    "calibrate_intrinsics",
    "collect_detections",
    "coverage_heatmap",
    "iter_images",
    "select_views",
    "undistortion_preview",
    "write_outputs",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
MIN_VIEWS = 5


@dataclass
class CalibrationResult:
    """A fitted camera and how well it fits."""

    intrinsics: Intrinsics
    rms: float
    """Overall RMS reprojection error (pixels)."""
    per_view: list[tuple[str, float]]
    """(view name, RMS error in pixels) of every view used."""
    views: list[Detection]
    rejected: dict[str, str] = field(default_factory=dict)
    """view name -> why it was not used."""
    rvecs: list[np.ndarray] = field(default_factory=list)
    tvecs: list[np.ndarray] = field(default_factory=list)
    images_seen: int = 0

    def summary(self) -> str:
        k = self.intrinsics
        errs = np.array([e for _, e in self.per_view])
        d = ", ".join(f"{x:.4f}" for x in k.dist) or "none"
        return (f"RMS reprojection error {self.rms:.3f} px over {len(self.views)} views "
                f"(per view: median {np.median(errs):.3f}, max {errs.max():.3f} px; {self.images_seen} images read, "
                f"{len(self.rejected)} not used)\n"
                f"fx {k.fx:.2f}  fy {k.fy:.2f}  cx {k.cx:.2f}  cy {k.cy:.2f}  ({k.width}x{k.height})\n"
                f"distortion (k1 k2 p1 p2 k3...): {d}")


def iter_images(source: str | os.PathLike[str], *, max_frames: int | None = None, stride: int = 1,
                stream: str = "color") -> Iterator[tuple[str, np.ndarray]]:
    """(name, image) pairs from an image folder, a dataset folder or an MCAP recording.

    Image folders are read in sorted order; recordings and dataset folders through the replay source
    (colour images, or the depth images when ``stream='depth'``).
    """
    import cv2

    p = Path(source).expanduser()
    if not p.exists():
        raise CalibrationError(f"calibration input {p} does not exist")
    if p.is_dir():
        files = sorted(f for f in p.iterdir() if f.suffix.lower() in IMAGE_SUFFIXES and f.is_file())
        if files and not any(c.is_dir() for c in p.iterdir() if c.name in ("rgb", "color", "depth")):
            n = 0
            for f in files[::stride]:
                img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
                if img is None:
                    log.warning("cannot read %s; skipped", f)
                    continue
                if img.ndim == 3:
                    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB if img.shape[2] == 3 else cv2.COLOR_BGRA2RGB)
                yield f.name, img
                n += 1
                if max_frames is not None and n >= max_frames:
                    return
            return
    from profusion_live.capture.replay import DatasetSource

    src = DatasetSource(str(p), realtime=False, host_clock=False)
    n = 0
    with src:
        for i, fr in enumerate(src.frames()):
            if i % stride:
                continue
            img = fr.color if stream == "color" else fr.depth
            if img is None:
                continue
            yield f"frame{fr.index:06d}", img
            n += 1
            if max_frames is not None and n >= max_frames:
                return


def collect_detections(images: Iterable[tuple[str, np.ndarray]], board: BoardSpec, *,
                       min_corners: int = MIN_CORNERS) -> tuple[list[Detection], dict[str, str], int,
                                                                tuple[int, int] | None, np.ndarray | None]:
    """Detect the board in every image. Returns (detections, rejected name -> reason, images read, image size,
    the first image (for previews)). Raises CalibrationError on images of different sizes."""
    dets: list[Detection] = []
    rejected: dict[str, str] = {}
    size: tuple[int, int] | None = None
    first_name = ""
    first: np.ndarray | None = None
    n = 0
    for name, img in images:
        n += 1
        h, w = img.shape[:2]
        if size is None:
            size, first_name, first = (int(w), int(h)), name, img
        elif (w, h) != size:
            raise CalibrationError(f"inconsistent image sizes: {first_name} is {size[0]}x{size[1]} but {name} is "
                                   f"{w}x{h}; calibrate one resolution at a time")
        d = detect_board(img, board, name, min_corners=min_corners)
        if d is None:
            rejected[name] = f"board not found (or fewer than {min_corners} corners)"
        else:
            dets.append(d)
    return dets, rejected, n, size, first


def _pose_features(d: Detection) -> np.ndarray:
    """Board centre (normalised), apparent size and the two tilt terms of the board->image homography."""
    import cv2

    w, h = d.size
    c = d.image_points.mean(0)
    feat = [c[0] / w, c[1] / h]
    area = cv2.contourArea(cv2.convexHull(d.image_points.reshape(-1, 1, 2)))
    feat.append(math.sqrt(max(area, 1.0) / (w * h)))
    if len(d) >= 4:
        H, _ = cv2.findHomography(d.object_points[:, :2], d.image_points, 0)
        if H is not None:
            Hn = H / H[2, 2]
            scale = math.sqrt(abs(np.linalg.det(Hn[:2, :2]))) + 1e-9
            feat += [Hn[2, 0] * scale * 40.0 / max(w, h) * 100, Hn[2, 1] * scale * 40.0 / max(w, h) * 100]
        else:
            feat += [0.0, 0.0]
    else:
        feat += [0.0, 0.0]
    return np.asarray(feat, dtype=np.float64)


def _cells(d: Detection, grid: tuple[int, int] = (8, 6)) -> set[int]:
    w, h = d.size
    gx = np.clip((d.image_points[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
    gy = np.clip((d.image_points[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
    return set((gy * grid[0] + gx).tolist())


def _near_duplicate(a: Detection, b: Detection, dup_px: float) -> bool:
    common, ia, ib = np.intersect1d(a.ids, b.ids, return_indices=True)
    if len(common) < 0.6 * min(len(a), len(b)):
        return False
    return float(np.linalg.norm(a.image_points[ia] - b.image_points[ib], axis=1).mean()) < dup_px


def select_views(dets: list[Detection], *, max_views: int = 40, min_sharpness_ratio: float = 0.3,
                 dup_px: float | None = None) -> tuple[list[Detection], dict[str, str]]:
    """Pick the views to calibrate with (see the module docstring). Returns (kept, rejected name -> reason)."""
    rejected: dict[str, str] = {}
    if not dets:
        return [], rejected
    med = float(np.median([d.sharpness for d in dets]))
    pool = []
    for d in dets:
        if d.sharpness < min_sharpness_ratio * med:
            rejected[d.name] = f"blurred (sharpness {d.sharpness:.0f} < {min_sharpness_ratio:g} x median {med:.0f})"
        else:
            pool.append(d)
    diag = math.hypot(*dets[0].size)
    thr = 0.01 * diag if dup_px is None else dup_px
    kept: list[Detection] = []
    for d in sorted(pool, key=lambda x: (-len(x), -x.sharpness)):
        twin = next((k for k in kept if _near_duplicate(d, k, thr)), None)
        if twin is not None:
            rejected[d.name] = f"near-duplicate of {twin.name}"
        else:
            kept.append(d)
    if len(kept) <= max_views:
        return sorted(kept, key=lambda x: x.name), rejected
    feats = np.stack([_pose_features(d) for d in kept])
    feats = (feats - feats.mean(0)) / (feats.std(0) + 1e-9)
    cells = [_cells(d) for d in kept]
    chosen: list[int] = [int(np.argmax([len(c) for c in cells]))]
    covered = set(cells[chosen[0]])
    while len(chosen) < max_views:
        dist = np.min(np.linalg.norm(feats[:, None, :] - feats[None, chosen, :], axis=2), axis=1)
        gain = np.array([len(c - covered) for c in cells], dtype=np.float64)
        score = gain + dist
        score[chosen] = -np.inf
        j = int(np.argmax(score))
        chosen.append(j)
        covered |= cells[j]
    for i, d in enumerate(kept):
        if i not in chosen:
            rejected[d.name] = "not needed (enough views cover the same image area and poses)"
    return sorted((kept[i] for i in chosen), key=lambda x: x.name), rejected


def _flags(model: str, fix_principal_point: bool = False) -> int:
    import cv2

    if model == "plumb_bob":
        f = cv2.CALIB_FIX_K3
    elif model == "plumb_bob_k3":
        f = 0
    elif model == "rational":
        f = cv2.CALIB_RATIONAL_MODEL
    elif model == "none":
        f = (cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST)
    else:
        raise CalibrationError(f"unknown distortion model {model!r}: use plumb_bob, plumb_bob_k3, rational or none")
    if fix_principal_point:
        f |= cv2.CALIB_FIX_PRINCIPAL_POINT
    return f


def _view_errors(views: list[Detection], K: np.ndarray, D: np.ndarray, rvecs: Any, tvecs: Any) -> list[float]:
    import cv2

    out = []
    for d, r, t in zip(views, rvecs, tvecs):
        p, _ = cv2.projectPoints(d.object_points.astype(np.float64), r, t, K, D)
        out.append(float(np.sqrt(np.mean(np.sum((p.reshape(-1, 2) - d.image_points) ** 2, axis=1)))))
    return out


def calibrate_intrinsics(views: list[Detection], size: tuple[int, int], *, model: str = "plumb_bob",
                         min_views: int = MIN_VIEWS, reject_outliers: bool = True,
                         rejected: dict[str, str] | None = None, images_seen: int = 0) -> CalibrationResult:
    """Fit K and distortion to ``views`` (``cv2.calibrateCamera``); CalibrationError when there are too few."""
    import cv2

    rejected = dict(rejected or {})
    if len(views) < min_views:
        raise CalibrationError(f"too few usable board views: {len(views)} (need at least {min_views}); show the "
                               "board in more positions and tilts")
    flags = _flags(model)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-10)

    def fit(vs: list[Detection]):
        obj = [v.object_points.astype(np.float32).reshape(-1, 1, 3) for v in vs]
        img = [v.image_points.astype(np.float32).reshape(-1, 1, 2) for v in vs]
        try:
            return cv2.calibrateCamera(obj, img, size, None, None, flags=flags, criteria=crit)
        except cv2.error as e:
            raise CalibrationError(f"OpenCV calibration failed: {e.err if hasattr(e, 'err') else e}") from None

    rms, K, D, rv, tv = fit(views)
    errs = _view_errors(views, K, D, rv, tv)
    if reject_outliers and len(views) > min_views:
        med = float(np.median(errs))
        bad = [i for i, e in enumerate(errs) if e > max(3.0 * med, 1.0)]
        if bad and len(views) - len(bad) >= min_views:
            for i in bad:
                rejected[views[i].name] = f"outlier (reprojection error {errs[i]:.2f} px, median {med:.2f})"
            views = [v for i, v in enumerate(views) if i not in set(bad)]
            rms, K, D, rv, tv = fit(views)
            errs = _view_errors(views, K, D, rv, tv)
    d = tuple(float(x) for x in np.asarray(D).ravel())
    n_coef = 8 if model == "rational" else 5
    d = (d + (0.0,) * n_coef)[:n_coef]
    if not any(d):
        d = ()
    if not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"calibration diverged (K = {K.tolist()}); use more varied views")
    intr = Intrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(size[0]), int(size[1]), d)
    return CalibrationResult(intr, float(rms), [(v.name, e) for v, e in zip(views, errs)], views, rejected,
                             list(rv), list(tv), images_seen)


def calibrate_from_images(images: Iterable[tuple[str, np.ndarray]], board: BoardSpec, *, model: str = "plumb_bob",
                          max_views: int = 40, min_views: int = MIN_VIEWS) -> tuple[CalibrationResult, np.ndarray]:
    """Detect, select and calibrate. Returns (result, the first image, for previews)."""
    dets, rejected, n, size, first = collect_detections(images, board)
    if n == 0:
        raise CalibrationError("no images to calibrate from (the folder or recording holds none)")
    if not dets:
        raise CalibrationError(f"board not found in any of the {n} images: check that --board matches the printed "
                               f"board ({board.describe()}) and that it is well lit and in focus")
    views, rej2 = select_views(dets, max_views=max_views)
    rejected.update(rej2)
    if len(views) < min_views:
        raise CalibrationError(f"too few detections: the board was found in {len(dets)} of {n} images and "
                               f"{len(views)} distinct sharp views remain (need at least {min_views}); move the "
                               "board (or camera) to more positions and tilts")
    assert size is not None and first is not None
    res = calibrate_intrinsics(views, size, model=model, min_views=min_views, rejected=rejected, images_seen=n)
    return res, first


def coverage_heatmap(res: CalibrationResult, path: str | os.PathLike[str], *, background: np.ndarray | None = None
                     ) -> Path:
    """PNG of where the used corners fall in the image (a blurred corner density over the first frame)."""
    import cv2

    w, h = res.intrinsics.width, res.intrinsics.height
    acc = np.zeros((h, w), np.float32)
    for d in res.views:
        p = np.round(d.image_points).astype(int)
        ok = (p[:, 0] >= 0) & (p[:, 0] < w) & (p[:, 1] >= 0) & (p[:, 1] < h)
        np.add.at(acc, (p[ok, 1], p[ok, 0]), 1.0)
    blur = cv2.GaussianBlur(acc, (0, 0), max(w, h) / 40.0)
    level = blur / max(float(blur.max()), 1e-9)
    heat = cv2.applyColorMap((level * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    if background is not None:
        g = cv2.cvtColor(to_gray(background), cv2.COLOR_GRAY2BGR)
        heat = cv2.addWeighted(heat, 0.75, g, 0.25, 0)
    for d in res.views:
        for x, y in d.image_points:
            cv2.circle(heat, (round(x), round(y)), 1, (255, 255, 255), -1)
    cells = np.zeros((6, 8), bool)
    for d in res.views:
        gx = np.clip((d.image_points[:, 0] / w * 8).astype(int), 0, 7)
        gy = np.clip((d.image_points[:, 1] / h * 6).astype(int), 0, 5)
        cells[gy, gx] = True
    txt = f"{len(res.views)} views, RMS {res.rms:.3f} px, {cells.mean() * 100:.0f}% of 8x6 cells covered"
    cv2.putText(heat, txt, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    path = Path(path)
    from profusion_live.util import atomic_write

    atomic_write(path, cv2.imencode(".png", heat)[1].tobytes())
    return path


def undistortion_preview(intr: Intrinsics, image: np.ndarray, path: str | os.PathLike[str]) -> Path:
    """PNG: the image as captured (left) and undistorted to the pinhole model the engine uses (right)."""
    import cv2

    from profusion_live.calib.undistort import Undistorter

    img = image if image.ndim == 3 else cv2.cvtColor(to_gray(image), cv2.COLOR_GRAY2RGB)
    und = Undistorter(intr).color(img) if intr.dist else img.copy()
    both = np.concatenate([img, und], axis=1).copy()
    h, w = img.shape[:2]
    for x in range(0, 2 * w, max(1, w // 8)):
        cv2.line(both, (x, 0), (x, h - 1), (0, 200, 0), 1)
    for y in range(0, h, max(1, h // 6)):
        cv2.line(both, (0, y), (2 * w - 1, y), (0, 200, 0), 1)
    cv2.putText(both, "captured", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 40, 40), 2, cv2.LINE_AA)
    cv2.putText(both, "undistorted (pinhole)", (w + 8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 40, 40), 2,
                cv2.LINE_AA)
    from profusion_live.util import atomic_write

    path = Path(path)
    atomic_write(path, cv2.imencode(".png", cv2.cvtColor(both, cv2.COLOR_RGB2BGR))[1].tobytes())
    return path


def write_outputs(res: CalibrationResult, out: str | os.PathLike[str], *, camera_name: str = "camera",
                  depth_scale: float | None = None, first_image: np.ndarray | None = None,
                  board: BoardSpec | None = None) -> dict[str, Path]:
    """``camera_info.yaml``, ``coverage.png``, ``undistortion.png`` and ``report.json`` in folder ``out``."""
    import json

    from profusion_live.calib.profiles import CameraInfo, write_camera_info
    from profusion_live.util import atomic_write

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    note = (f"Calibrated by `profusion calib intrinsics` from {len(res.views)} views"
            + (f" of a {board.describe()}" if board else "") + f"; RMS reprojection error {res.rms:.3f} px.")
    paths = {"camera_info": write_camera_info(out / "camera_info.yaml",
                                              CameraInfo(res.intrinsics, camera_name=camera_name,
                                                         depth_scale=depth_scale,
                                                         extra={"reprojection_rms_px": round(res.rms, 5)}),
                                              note=note)}
    paths["coverage"] = coverage_heatmap(res, out / "coverage.png", background=first_image)
    if first_image is not None:
        paths["undistortion"] = undistortion_preview(res.intrinsics, first_image, out / "undistortion.png")
    rep = {"rms_px": res.rms, "views_used": len(res.views), "images_read": res.images_seen,
           "intrinsics": {"fx": res.intrinsics.fx, "fy": res.intrinsics.fy, "cx": res.intrinsics.cx,
                          "cy": res.intrinsics.cy, "width": res.intrinsics.width, "height": res.intrinsics.height,
                          "dist": list(res.intrinsics.dist)},
           "per_view_rms_px": dict(res.per_view), "not_used": res.rejected,
           "board": None if board is None else board.describe()}
    paths["report"] = out / "report.json"
    atomic_write(paths["report"], json.dumps(rep, indent=2))
    return paths
