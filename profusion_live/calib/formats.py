"""Calibration in the formats other tools use, both directions, and the camera's own factory calibration.

| format | file | convention |
|---|---|---|
| profile | ``*.yaml`` | ROS ``camera_info`` (see :mod:`profusion_live.calib.profiles`); OpenCV pixel centres |
| Open3D | ``*.json`` ``{"width", "height", "intrinsic_matrix"}`` | ``PinholeCameraIntrinsic``: column-major K, OpenCV pixel centres, no distortion |
| COLMAP | ``cameras.txt`` | ``ID MODEL W H PARAMS``; PINHOLE / OPENCV / FULL_OPENCV (and SIMPLE_* / RADIAL read); the image origin is the corner of the top-left pixel, so ``cx_colmap = cx + 0.5`` |
| nerfstudio | ``transforms.json`` | ``fl_x fl_y cx cy w h k1 k2 p1 p2 [k3 k4]``, ``camera_model`` OPENCV; pixel-corner origin like COLMAP; writing updates the intrinsics block of an existing file and keeps its frames |

Formats without distortion (Open3D, PINHOLE) refuse to drop non-zero coefficients silently: they raise
unless ``allow_drop_distortion`` (undistort the images first, then the pinhole K is right).
"""
from __future__ import annotations

import json
import logging
import math
import os
from pathlib import Path
from typing import Any

from profusion_live.calib.profiles import CameraInfo, read_calibration_txt, read_camera_info, write_camera_info
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

log = logging.getLogger(__name__)

__all__ = [
    "FORMATS",
    "factory_calibration",
    "read_any",
    "read_colmap",
    "read_nerfstudio",
    "read_open3d",
    "write_any",
    "write_colmap",
    "write_nerfstudio",
    "write_open3d",
]

FORMATS = ("profile", "open3d", "colmap", "nerfstudio")


def _num(d: dict, k: str, src: str) -> float:
    try:
        v = float(d[k])
    except (KeyError, TypeError, ValueError):
        raise CalibrationError(f"{src}: missing or non-numeric {k!r}") from None
    if not math.isfinite(v):
        raise CalibrationError(f"{src}: {k} must be finite, got {d[k]!r}")
    return v


def _load_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except OSError as e:
        raise CalibrationError(f"cannot read {path}: {e}") from e
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{path} is not valid JSON: {e}") from e


def _write_text(path: Path, text: str) -> Path:
    from profusion_live.util import atomic_write

    atomic_write(path, text)
    return path


def _refuse_dist(intr: Intrinsics, what: str, allow: bool) -> None:
    if any(intr.dist) and not allow:
        raise CalibrationError(f"{what} has no distortion model but the camera has distortion {intr.dist}; "
                               "undistort the images first and pass allow_drop_distortion (CLI: --drop-distortion), "
                               "or use COLMAP / nerfstudio, which keep it")


# -- Open3D ---------------------------------------------------------------------------------------------

def write_open3d(path: str | os.PathLike[str], intr: Intrinsics, *, allow_drop_distortion: bool = False) -> Path:
    """Open3D ``PinholeCameraIntrinsic`` JSON (``o3d.io.read_pinhole_camera_intrinsic`` reads it)."""
    _refuse_dist(intr, "Open3D PinholeCameraIntrinsic", allow_drop_distortion)
    K = [intr.fx, 0.0, 0.0, 0.0, intr.fy, 0.0, intr.cx, intr.cy, 1.0]  # column-major
    return _write_text(Path(path), json.dumps({"width": int(intr.width), "height": int(intr.height),
                                               "intrinsic_matrix": [float(x) for x in K]}, indent=4) + "\n")


def read_open3d(path: str | os.PathLike[str]) -> Intrinsics:
    p = Path(path)
    d = _load_json(p)
    K = d.get("intrinsic_matrix") if isinstance(d, dict) else None
    if not isinstance(K, list) or len(K) != 9:
        raise CalibrationError(f"{p}: not an Open3D PinholeCameraIntrinsic (needs intrinsic_matrix with 9 values)")
    fx, fy, cx, cy = (float(K[i]) for i in (0, 4, 6, 7))
    return Intrinsics(fx, fy, cx, cy, int(_num(d, "width", str(p))), int(_num(d, "height", str(p))))


# -- COLMAP ---------------------------------------------------------------------------------------------

def write_colmap(path: str | os.PathLike[str], intr: Intrinsics, *, camera_id: int = 1) -> Path:
    """COLMAP ``cameras.txt`` with one camera: PINHOLE, OPENCV (k1 k2 p1 p2) or FULL_OPENCV (8 coefficients)."""
    d = list(intr.dist)
    f = [intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5]
    if not any(d):
        model, params = "PINHOLE", f
    elif len(d) <= 4 or (len(d) == 5 and d[4] == 0.0):
        model, params = "OPENCV", f + (d + [0.0] * 4)[:4]
    else:
        model, params = "FULL_OPENCV", f + (d + [0.0] * 8)[:8]
    text = ("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n"
            f"# Number of cameras: 1\n{camera_id} {model} {int(intr.width)} {int(intr.height)} "
            + " ".join(repr(float(x)) for x in params) + "\n")
    return _write_text(Path(path), text)


def read_colmap(path: str | os.PathLike[str], camera_id: int | None = None) -> Intrinsics:
    """The first camera (or ``camera_id``) of a COLMAP ``cameras.txt``."""
    p = Path(path)
    try:
        lines = [ln.split() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip() and ln[0] != "#"]
    except OSError as e:
        raise CalibrationError(f"cannot read {p}: {e}") from e
    for t in lines:
        if len(t) < 5 or (camera_id is not None and t[0] != str(camera_id)):
            continue
        model, w, h = t[1], int(t[2]), int(t[3])
        try:
            v = [float(x) for x in t[4:]]
        except ValueError:
            raise CalibrationError(f"{p}: camera {t[0]} has non-numeric parameters") from None
        dist: list[float]
        if model == "SIMPLE_PINHOLE" and len(v) >= 3:
            fx = fy = v[0]; cx, cy, dist = v[1], v[2], []
        elif model == "PINHOLE" and len(v) >= 4:
            fx, fy, cx, cy, dist = v[0], v[1], v[2], v[3], []
        elif model in ("SIMPLE_RADIAL", "RADIAL") and len(v) >= 4:
            fx = fy = v[0]
            cx, cy = v[1], v[2]
            dist = [v[3], v[4] if model == "RADIAL" and len(v) > 4 else 0.0, 0.0, 0.0, 0.0]
        elif model == "OPENCV" and len(v) >= 8:
            fx, fy, cx, cy, dist = v[0], v[1], v[2], v[3], v[4:8] + [0.0]
        elif model == "FULL_OPENCV" and len(v) >= 12:
            fx, fy, cx, cy, dist = v[0], v[1], v[2], v[3], v[4:12]
        else:
            raise CalibrationError(f"{p}: COLMAP camera model {model} with {len(v)} parameters is not supported "
                                   "(PINHOLE, SIMPLE_PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV)")
        dist_t = tuple(dist) if any(dist) else ()
        return Intrinsics(fx, fy, cx - 0.5, cy - 0.5, w, h, dist_t)
    raise CalibrationError(f"{p}: no camera{'' if camera_id is None else f' {camera_id}'} in this COLMAP cameras.txt")


# -- nerfstudio -----------------------------------------------------------------------------------------

_NS_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "k1", "k2", "k3", "k4", "p1", "p2", "camera_model")


def write_nerfstudio(path: str | os.PathLike[str], intr: Intrinsics) -> Path:
    """The intrinsics block of a nerfstudio ``transforms.json`` (an existing file keeps its frames)."""
    p = Path(path)
    d: dict[str, Any] = {}
    if p.is_file():
        old = _load_json(p)
        if isinstance(old, dict):
            d = {k: v for k, v in old.items() if k not in _NS_KEYS}
    dist = (list(intr.dist) + [0.0] * 8)[:8]
    k1, k2, p1, p2, k3, k4 = dist[0], dist[1], dist[2], dist[3], dist[4], dist[5]
    if any(dist[6:]):
        raise CalibrationError("nerfstudio's OPENCV model has no k5/k6; this camera's rational model cannot be exported")
    block = {"camera_model": "OPENCV", "fl_x": float(intr.fx), "fl_y": float(intr.fy), "cx": float(intr.cx) + 0.5,
             "cy": float(intr.cy) + 0.5, "w": int(intr.width), "h": int(intr.height), "k1": float(k1),
             "k2": float(k2), "p1": float(p1), "p2": float(p2)}
    if k3 or k4:
        block.update(k3=float(k3), k4=float(k4))
    return _write_text(p, json.dumps({**block, **d}, indent=2) + "\n")


def read_nerfstudio(path: str | os.PathLike[str]) -> Intrinsics:
    """Intrinsics of a nerfstudio ``transforms.json`` (top level, else its first frame)."""
    p = Path(path)
    d = _load_json(p)
    if not isinstance(d, dict):
        raise CalibrationError(f"{p}: not a nerfstudio transforms.json")
    src = d if "fl_x" in d else next((f for f in d.get("frames", []) if isinstance(f, dict) and "fl_x" in f), None)
    if src is None:
        raise CalibrationError(f"{p}: no fl_x / fl_y / cx / cy intrinsics in this transforms.json")
    model = src.get("camera_model", d.get("camera_model", "OPENCV"))
    if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE"):
        raise CalibrationError(f"{p}: camera_model {model} is not supported (OPENCV, PINHOLE)")
    g = {**d, **src}
    dist = [float(g.get(k, 0.0)) for k in ("k1", "k2", "p1", "p2", "k3")]
    return Intrinsics(_num(g, "fl_x", str(p)), float(g.get("fl_y", g["fl_x"])), _num(g, "cx", str(p)) - 0.5,
                      _num(g, "cy", str(p)) - 0.5, int(_num(g, "w", str(p))), int(_num(g, "h", str(p))),
                      tuple(dist) if any(dist) else ())


# -- dispatch -------------------------------------------------------------------------------------------

def _detect(path: Path, fmt: str | None, reading: bool) -> str:
    if fmt:
        if fmt not in FORMATS:
            raise CalibrationError(f"unknown calibration format {fmt!r}; use one of {', '.join(FORMATS)}")
        return fmt
    name = path.name.lower()
    if name.endswith((".yaml", ".yml")) or (reading and not path.exists() and not path.suffix):
        return "profile"  # a file, or a profile name in calib/
    if name == "transforms.json":
        return "nerfstudio"
    if name.endswith(".json"):
        if reading and path.is_file():
            d = _load_json(path)
            if isinstance(d, dict) and ("fl_x" in d or "frames" in d):
                return "nerfstudio"
        return "open3d"
    if name == "cameras.txt":
        return "colmap"
    if name.endswith(".txt") and reading:
        return "txt"
    raise CalibrationError(f"cannot tell the format of {path} from its name; pass --format "
                           f"({', '.join(FORMATS)})")


def read_any(path: str | os.PathLike[str], *, fmt: str | None = None, size: tuple[int, int] | None = None
             ) -> CameraInfo:
    """A profile, Open3D JSON, COLMAP cameras.txt, nerfstudio transforms.json or ``fx fy cx cy`` text file."""
    p = Path(path)
    kind = _detect(p, fmt, reading=True)
    if kind == "profile":
        return read_camera_info(str(path), size=size)
    if not p.is_file():
        raise CalibrationError(f"calibration file {p} not found")
    reader = {"open3d": read_open3d, "colmap": read_colmap, "nerfstudio": read_nerfstudio}.get(kind)
    intr = reader(p) if reader is not None else read_calibration_txt(p, size)
    return CameraInfo(intr, camera_name=p.parent.name if p.stem in ("cameras", "transforms") else p.stem)


def write_any(path: str | os.PathLike[str], info: CameraInfo, *, fmt: str | None = None,
              allow_drop_distortion: bool = False) -> Path:
    """Write ``info`` in the format given by ``fmt`` or the file name (see the module table)."""
    p = Path(path)
    kind = _detect(p, fmt, reading=False)
    if kind == "profile":
        return write_camera_info(p, info)
    if not info.registered:
        log.warning("%s holds only the colour camera; the depth sensor and T_color_depth stay in the profile", kind)
    if kind == "open3d":
        return write_open3d(p, info.intrinsics, allow_drop_distortion=allow_drop_distortion)
    if kind == "colmap":
        return write_colmap(p, info.intrinsics)
    return write_nerfstudio(p, info.intrinsics)


# -- factory calibration --------------------------------------------------------------------------------

def factory_calibration(spec: str, *, openni2_redist: str | None = None, align: str = "none") -> CameraInfo:
    """The calibration a camera reports (Orbbec SDK camera params / OpenNI2 property 14) as a profile.

    ``align='none'`` (default): the colour camera, the raw depth sensor and their ``T_color_depth``;
    ``sw``/``hw``: the registered stream (depth on the colour grid, one camera)."""
    from profusion_live.capture.backends import open_source

    src = open_source(spec, openni2_redist=openni2_redist, align=align)
    try:
        src.open()
        m = src.metadata
    finally:
        src.stop()
    name = " ".join(x for x in (m.model, m.serial) if x and x != "unknown").strip() or m.backend
    if m.registered or m.color_intrinsics is None:
        intr = m.intrinsics
        if intr is None:
            raise CalibrationError(f"{spec}: the camera reports no intrinsics")
        return CameraInfo(intr, camera_name=name, depth_scale=m.depth_scale,
                          extra={"source": f"factory calibration ({m.backend})"})
    T = m.T_color_depth
    if T is None:
        raw = m.extra.get("T_color_depth_raw")
        if raw is not None:
            import numpy as np

            T = np.asarray(raw, dtype=float)
    return CameraInfo(m.color_intrinsics, camera_name=name, depth_scale=m.depth_scale,
                      depth_intrinsics=m.depth_intrinsics, T_color_depth=T,
                      extra={"source": f"factory calibration ({m.backend})"})
