"""Camera profiles: load, validate and save intrinsics.

Profiles are YAML files in the ROS ``camera_info`` style, kept in the repository's top-level
``calib/`` folder (one file per camera model / resolution)::

    camera_name: tum_fr1
    image_width: 640
    image_height: 480
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    depth_scale: 5000.0        # raw uint16 depth units per metre (optional)

Also read: flat ``fx fy cx cy`` keys (optionally under ``intrinsics:``), ROS 2 ``k``/``d`` lists, and
OpenCV / ORB-SLAM files (``%YAML:1.0``, ``Camera.fx``, ``DepthMapFactor``) such as TUM3.yaml.
Text calibrations (``fx fy cx cy`` on one line as in ETH3D, or a 3x3 matrix as in 7-Scenes) are
read by :func:`read_calibration_txt` and :func:`read_matrix_txt`.

Every invalid value (NaN, zero or negative focal length, missing key, unparsable file) raises
:class:`~profusion_live.errors.CalibrationError`, never ValueError.
"""
from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

__all__ = [
    "CALIB_DIR_ENV",
    "CameraInfo",
    "calib_dirs",
    "check_size",
    "distortion_model_for",
    "find_folder_calibration",
    "list_profiles",
    "load_profile",
    "parse_camera_info",
    "parse_profile",
    "profile_path",
    "read_calibration_txt",
    "read_camera_info",
    "read_matrix_txt",
    "save_profile",
    "write_camera_info",
]

#: Environment variable naming an extra folder of profiles, searched first.
CALIB_DIR_ENV = "PROFUSION_CALIB_DIR"

_YAML_SUFFIXES = (".yaml", ".yml")


class _NoIntrinsicsError(CalibrationError):
    """The YAML file parsed but holds no intrinsics (e.g. it is some other config file)."""


def calib_dirs() -> list[Path]:
    """Folders searched for named profiles, in order: ``$PROFUSION_CALIB_DIR``, the repo's ``calib/``.

    The repository folder is found as ``profusion_live/../calib``, which holds for
    the editable install this project uses; ``profusion_live/calib/data/`` is searched last in case
    the profiles are ever shipped as package data.
    """
    here = Path(__file__).resolve().parent.parent  # profusion_live/
    cands: list[Path] = []
    env = os.environ.get(CALIB_DIR_ENV)
    if env:
        cands.append(Path(env).expanduser())
    cands += [here.parent / "calib", here / "calib" / "data"]
    out: list[Path] = []
    for c in cands:
        if c.is_dir() and c not in out:
            out.append(c)
    return out


def list_profiles() -> list[str]:
    """Names of the available profiles (file stems), sorted."""
    names: set[str] = set()
    for d in calib_dirs():
        for p in d.iterdir():
            if p.suffix in _YAML_SUFFIXES and p.is_file():
                names.add(p.stem)
    return sorted(names)


def profile_path(name_or_path: str | os.PathLike[str]) -> Path:
    """Path of a profile given by file path or by name (``tum_fr1`` or ``tum_fr1.yaml``)."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return p
    looks_like_path = isinstance(name_or_path, os.PathLike) or os.sep in str(name_or_path) or "/" in str(name_or_path)
    if not looks_like_path:
        stem = p.stem if p.suffix in _YAML_SUFFIXES else p.name
        for d in calib_dirs():
            for suf in _YAML_SUFFIXES:
                c = d / f"{stem}{suf}"
                if c.is_file():
                    return c
    if p.exists():
        raise CalibrationError(f"calibration {p} is not a file")
    raise CalibrationError(
        f"calibration profile {str(name_or_path)!r} not found: not an existing file and not one of the "
        f"profiles {list_profiles()} in {[str(d) for d in calib_dirs()]}"
    )


def _read_yaml(path: Path) -> Mapping[str, Any]:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CalibrationError(f"cannot read calibration {path}: {e}") from e
    # OpenCV FileStorage writes '%YAML:1.0' (not valid YAML 1.1) and '!!opencv-matrix' tags.
    text = "\n".join(line for line in text.splitlines() if not line.startswith("%YAML"))
    text = text.replace("!!opencv-matrix", "")
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise CalibrationError(f"calibration {path} is not valid YAML: {e}") from e
    if not isinstance(data, Mapping):
        raise _NoIntrinsicsError(f"calibration {path} is not a YAML mapping (got {type(data).__name__})")
    return data


def _num(v: Any, what: str, source: str) -> float:
    try:
        return float(v)
    except (TypeError, ValueError) as e:
        raise CalibrationError(f"{source}: {what} must be a number, got {v!r}") from e


def _matrix_data(v: Any) -> list[Any]:
    if isinstance(v, Mapping):
        v = v.get("data", [])
    if isinstance(v, Sequence) and not isinstance(v, str):
        flat: list[Any] = []
        for x in v:
            if isinstance(x, Sequence) and not isinstance(x, str):
                flat.extend(x)
            else:
                flat.append(x)
        return flat
    return []


def _get(data: Mapping[str, Any], *keys: str) -> Any:
    for k in keys:
        if k in data and data[k] is not None:
            return data[k]
    return None


def parse_profile(data: Mapping[str, Any], source: str = "<profile>", *,
                  size: tuple[int, int] | None = None) -> tuple[Intrinsics, float | None]:
    """Intrinsics and depth scale (or None) from a parsed profile mapping.

    ``size`` = (width, height) is used when the profile gives no image size.
    """
    K: list[Any] | None = None
    cm = _get(data, "camera_matrix", "K", "k")
    if cm is not None:
        K = _matrix_data(cm)
        if len(K) != 9:
            raise CalibrationError(f"{source}: camera_matrix must have 9 entries, got {len(K)}")
        fx, cx, fy, cy = (_num(K[i], n, source) for i, n in ((0, "fx"), (2, "cx"), (4, "fy"), (5, "cy")))
    else:
        flat: Mapping[str, Any] = data
        if isinstance(data.get("intrinsics"), Mapping):
            flat = data["intrinsics"]
        prefix = next((p for p in ("", "Camera.", "Camera1.") if f"{p}fx" in flat), None)
        if prefix is None:
            raise _NoIntrinsicsError(
                f"{source}: no intrinsics found (expected camera_matrix.data, fx/fy/cx/cy, or Camera.fx...)")
        data = {**data, **{k[len(prefix):]: v for k, v in flat.items() if isinstance(k, str) and k.startswith(prefix)}}
        missing = [k for k in ("fx", "fy", "cx", "cy") if data.get(k) is None]
        if missing:
            raise CalibrationError(f"{source}: missing {', '.join(prefix + m for m in missing)}")
        fx, fy, cx, cy = (_num(data[k], k, source) for k in ("fx", "fy", "cx", "cy"))

    w = _get(data, "image_width", "width")
    h = _get(data, "image_height", "height")
    if w is None or h is None:
        if size is None:
            raise CalibrationError(f"{source}: no image_width/image_height given")
        width, height = int(size[0]), int(size[1])
    else:
        wf, hf = _num(w, "image_width", source), _num(h, "image_height", source)
        if not (math.isfinite(wf) and math.isfinite(hf) and wf == int(wf) and hf == int(hf)):
            raise CalibrationError(f"{source}: image size must be integers, got {w}x{h}")
        width, height = int(wf), int(hf)

    dist_v = _get(data, "distortion_coefficients", "D", "d", "dist", "distortion")
    dist: list[float] = []
    if dist_v is not None:
        dist = [_num(x, "distortion coefficient", source) for x in _matrix_data(dist_v)]
    elif "k1" in data:
        dist = [_num(data.get(k, 0.0), k, source) for k in ("k1", "k2", "p1", "p2", "k3")]
    if not all(math.isfinite(x) for x in dist):
        raise CalibrationError(f"{source}: distortion coefficients must be finite, got {dist}")
    if all(x == 0.0 for x in dist):
        dist = []

    scale_v = _get(data, "depth_scale", "DepthMapFactor", "depth_factor")
    depth_scale: float | None = None
    if scale_v is not None:
        depth_scale = _num(scale_v, "depth_scale", source)
        if not (math.isfinite(depth_scale) and depth_scale > 0):
            raise CalibrationError(f"{source}: depth_scale must be a positive number, got {scale_v!r}")
    try:
        intr = Intrinsics(fx, fy, cx, cy, width, height, tuple(dist))
    except CalibrationError as e:
        raise CalibrationError(f"{source}: {e}") from e
    return intr, depth_scale


def load_profile(name_or_path: str | os.PathLike[str], *,
                 size: tuple[int, int] | None = None) -> tuple[Intrinsics, float | None]:
    """Load a profile by name (see :func:`list_profiles`) or path: ``(Intrinsics, depth_scale | None)``.

    ``size`` = (width, height) fills in the image size for files that have none (e.g. TUM3.yaml).
    """
    path = profile_path(name_or_path)
    return parse_profile(_read_yaml(path), str(path), size=size)


def save_profile(path: str | os.PathLike[str], intr: Intrinsics, *, camera_name: str,
                 depth_scale: float | None = None, note: str | None = None) -> Path:
    """Write ``intr`` as a complete ROS ``camera_info`` YAML profile; returns the path.

    See :func:`write_camera_info` for the format (this is its short form for a registered camera).
    """
    return write_camera_info(path, CameraInfo(intr, camera_name=camera_name, depth_scale=depth_scale), note=note)


def _floats(path: Path) -> list[float]:
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise CalibrationError(f"cannot read calibration {path}: {e}") from e
    lines = [line for line in text.splitlines() if not line.lstrip().startswith("#")]
    toks = [t for line in lines for t in re.split(r"[\s,]+", line) if t]
    try:
        return [float(t) for t in toks]
    except ValueError as e:
        raise CalibrationError(f"calibration {path} must hold only numbers: {e}") from e


def _need_size(size: tuple[int, int] | None, path: Path) -> tuple[int, int]:
    if size is None:
        raise CalibrationError(f"{path} gives no image size and none could be read from the depth images")
    return int(size[0]), int(size[1])


def read_calibration_txt(path: str | os.PathLike[str], size: tuple[int, int] | None) -> Intrinsics:
    """Intrinsics from a one-line ``fx fy cx cy [d0 d1 ...]`` file (ETH3D / TUM ``calibration.txt``)."""
    path = Path(path)
    v = _floats(path)
    if len(v) < 4:
        raise CalibrationError(f"{path} must hold 'fx fy cx cy' (got {len(v)} numbers)")
    w, h = _need_size(size, path)
    dist = tuple(v[4:]) if any(x != 0.0 for x in v[4:]) else ()
    if not all(math.isfinite(x) for x in dist):
        raise CalibrationError(f"{path}: distortion coefficients must be finite, got {dist}")
    try:
        return Intrinsics(v[0], v[1], v[2], v[3], w, h, dist)
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from e


def read_matrix_txt(path: str | os.PathLike[str], size: tuple[int, int] | None) -> Intrinsics:
    """Intrinsics from a 3x3 camera matrix text file (7-Scenes / 3DMatch ``camera-intrinsics.txt``)."""
    path = Path(path)
    v = _floats(path)
    if len(v) != 9:
        raise CalibrationError(f"{path} must hold a 3x3 camera matrix (got {len(v)} numbers)")
    w, h = _need_size(size, path)
    try:
        return Intrinsics(v[0], v[4], v[2], v[5], w, h)
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from e


def find_folder_calibration(folder: str | os.PathLike[str], *, size: tuple[int, int] | None = None
                            ) -> tuple[Intrinsics, float | None, Path] | None:
    """First YAML file in ``folder`` that holds intrinsics: ``(Intrinsics, depth_scale, path)``, or None.

    Files whose names mention calib/camera/intrinsic are tried first; YAML files without intrinsics
    are ignored, but a calibration with invalid values (NaN, zero focal length) raises.
    """
    folder = Path(folder)
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in _YAML_SUFFIXES and p.is_file())
    files.sort(key=lambda p: 0 if re.search(r"calib|camera|intrinsic", p.name, re.IGNORECASE) else 1)
    for p in files:
        try:
            intr, scale = parse_profile(_read_yaml(p), str(p), size=size)
        except _NoIntrinsicsError:
            continue
        return intr, scale, p
    return None


def check_size(intr: Intrinsics, size: tuple[int, int] | None, source: str) -> None:
    """Raise CalibrationError when the intrinsics' image size differs from the images' ``size``."""
    if size is None:
        return
    if (int(intr.width), int(intr.height)) != (int(size[0]), int(size[1])):
        s = size[0] / intr.width
        hint = (f"; pass --intrinsics-scale {s:g} if the images were resized, or --intrinsics FILE with a "
                f"calibration for {size[0]}x{size[1]}" if abs(size[1] / intr.height - s) < 1e-9 else
                f"; pass --intrinsics FILE with a calibration for {size[0]}x{size[1]}")
        raise CalibrationError(
            f"intrinsics are for {intr.width}x{intr.height} images but the depth images of {source} are "
            f"{size[0]}x{size[1]}{hint}")


# -- complete ROS camera_info profiles ----------------------------------------------------------------

def distortion_model_for(dist: Sequence[float]) -> str:
    """ROS ``distortion_model`` for OpenCV coefficients: ``plumb_bob`` (<= 5) or ``rational_polynomial`` (8)."""
    return "plumb_bob" if len(dist) <= 5 else "rational_polynomial"


@dataclass(frozen=True)
class CameraInfo:
    """Everything a profile holds: the camera whose images the engine sees, and optionally its depth sensor.

    ``intrinsics`` is the colour camera (= the depth image's grid when ``registered``). For a camera whose
    depth is not registered to colour, ``depth_intrinsics`` and ``T_color_depth`` (4x4, colour-from-depth,
    metres) describe the depth sensor. ``depth_correction`` = (scale, offset): true depth in metres =
    scale * measured + offset (from ``profusion calib depth``). ``extra`` carries plain scalar notes
    (e.g. the reprojection RMS) written as additional keys.
    """

    intrinsics: Intrinsics
    camera_name: str = "camera"
    depth_scale: float | None = None
    depth_intrinsics: Intrinsics | None = None
    T_color_depth: np.ndarray | None = None
    depth_correction: tuple[float, float] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def registered(self) -> bool:
        """Depth already lies on the colour grid (no depth sensor model given)."""
        return self.depth_intrinsics is None

    def with_(self, **kw: Any) -> CameraInfo:
        return replace(self, **kw)


def _fmt(x: float) -> str:
    r = repr(float(x))
    return r if ("e" in r or "." in r or "n" in r) else r + ".0"


def _mat_lines(key: str, rows: int, cols: int, data: Sequence[float]) -> list[str]:
    return [f"{key}:", f"  rows: {rows}", f"  cols: {cols}", "  data: [" + ", ".join(_fmt(v) for v in data) + "]"]


def _yaml_str(s: str) -> str:
    return '"' + str(s).replace("\\", "\\\\").replace('"', '\\"') + '"'


def _camera_lines(prefix: str, intr: Intrinsics) -> list[str]:
    dist = [float(x) for x in intr.dist] or [0.0] * 5
    if len(dist) not in (4, 5, 8, 12, 14):
        dist = (dist + [0.0] * 8)[: 5 if len(dist) < 5 else 8]
    fx, fy, cx, cy = (float(v) for v in intr.as_tuple())
    out = [f"{prefix}image_width: {int(intr.width)}", f"{prefix}image_height: {int(intr.height)}"]
    out += _mat_lines(f"{prefix}camera_matrix", 3, 3, [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    out.append(f"{prefix}distortion_model: {distortion_model_for(dist)}")
    out += _mat_lines(f"{prefix}distortion_coefficients", 1, len(dist), dist)
    return out


def write_camera_info(path: str | os.PathLike[str], info: CameraInfo, *, note: str | None = None) -> Path:
    """Write a complete ROS ``camera_info`` YAML (also readable by OpenCV's ``cv2.FileStorage``).

    Keys: ``image_width``, ``image_height``, ``camera_name`` (always quoted), ``camera_matrix``,
    ``distortion_model``, ``distortion_coefficients``, ``rectification_matrix`` (identity: a monocular
    camera), ``projection_matrix`` ([K | 0]), then ``depth_scale`` where known and, for an unregistered
    depth sensor, ``depth_image_width`` ... ``depth_distortion_coefficients`` and ``T_color_depth`` (4x4);
    ``depth_correction_scale`` / ``depth_correction_offset`` where calibrated. ``note`` becomes comment lines.
    Written atomically (temporary file + rename).
    """
    path = Path(path)
    intr = info.intrinsics
    lines: list[str] = []
    for ln in (note or "").splitlines():
        lines.append("# " + ln)
    lines.append(f"camera_name: {_yaml_str(info.camera_name)}")
    lines += _camera_lines("", intr)
    lines += _mat_lines("rectification_matrix", 3, 3, [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0])
    fx, fy, cx, cy = (float(v) for v in intr.as_tuple())
    lines += _mat_lines("projection_matrix", 3, 4, [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    if info.depth_scale is not None:
        lines.append(f"depth_scale: {_fmt(info.depth_scale)}")
    if info.depth_intrinsics is not None:
        lines += _camera_lines("depth_", info.depth_intrinsics)
    if info.T_color_depth is not None:
        T = np.asarray(info.T_color_depth, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise CalibrationError(f"T_color_depth must be a finite 4x4 matrix, got {T.shape}")
        lines += _mat_lines("T_color_depth", 4, 4, T.reshape(-1).tolist())
    if info.depth_correction is not None:
        a, b = info.depth_correction
        lines += [f"depth_correction_scale: {_fmt(a)}", f"depth_correction_offset: {_fmt(b)}"]
    for k, v in info.extra.items():
        if v is None:
            continue
        if isinstance(v, bool):
            lines.append(f"{k}: {'true' if v else 'false'}")
        elif isinstance(v, (int, float)):
            lines.append(f"{k}: {_fmt(v) if isinstance(v, float) else int(v)}")
        else:
            lines.append(f"{k}: {_yaml_str(str(v))}")
    from profusion_live.util import atomic_write

    atomic_write(path, "\n".join(lines) + "\n")
    return path


def parse_camera_info(data: Mapping[str, Any], source: str = "<profile>", *,
                      size: tuple[int, int] | None = None) -> CameraInfo:
    """A :class:`CameraInfo` from a parsed profile mapping (any format :func:`parse_profile` reads)."""
    intr, scale = parse_profile(data, source, size=size)
    d_intr = None
    if data.get("depth_camera_matrix") is not None:
        sub = {k[len("depth_"):]: v for k, v in data.items() if isinstance(k, str) and k.startswith("depth_")
               and k not in ("depth_scale",)}
        d_intr, _ = parse_profile(sub, f"{source} (depth camera)", size=(intr.width, intr.height))
    T = None
    if data.get("T_color_depth") is not None:
        v = _matrix_data(data["T_color_depth"])
        if len(v) != 16:
            raise CalibrationError(f"{source}: T_color_depth must have 16 entries, got {len(v)}")
        T = np.asarray([_num(x, "T_color_depth", source) for x in v], dtype=np.float64).reshape(4, 4)
        if not np.isfinite(T).all() or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-3:
            raise CalibrationError(f"{source}: T_color_depth must be a finite rigid transform")
    corr = None
    if data.get("depth_correction_scale") is not None:
        a = _num(data["depth_correction_scale"], "depth_correction_scale", source)
        b = _num(data.get("depth_correction_offset", 0.0), "depth_correction_offset", source)
        if not (math.isfinite(a) and math.isfinite(b) and a > 0):
            raise CalibrationError(f"{source}: depth correction must be finite with a positive scale")
        corr = (a, b)
    name = data.get("camera_name")
    known = {"camera_name", "image_width", "image_height", "camera_matrix", "distortion_model",
             "distortion_coefficients", "rectification_matrix", "projection_matrix", "depth_scale", "T_color_depth",
             "depth_correction_scale", "depth_correction_offset"}
    extra = {k: v for k, v in data.items() if isinstance(k, str) and k not in known and not k.startswith("depth_")
             and isinstance(v, (int, float, str, bool))}
    return CameraInfo(intr, camera_name="camera" if name is None else str(name), depth_scale=scale,
                      depth_intrinsics=d_intr, T_color_depth=T, depth_correction=corr, extra=extra)


def read_camera_info(name_or_path: str | os.PathLike[str], *, size: tuple[int, int] | None = None) -> CameraInfo:
    """Read a profile (name in ``calib/`` or path) as a :class:`CameraInfo`."""
    path = profile_path(name_or_path)
    return parse_camera_info(_read_yaml(path), str(path), size=size)
