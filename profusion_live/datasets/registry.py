"""Layout detection and :func:`open_dataset`, the one entry point the pipeline uses."""
from __future__ import annotations

import os
import re
from collections.abc import Callable
from pathlib import Path

from profusion_live.calib import check_size, load_profile
from profusion_live.datasets.base import (
    Dataset,
    DatasetArgumentError,
    LayoutIndex,
    check_depth_scale,
    check_selection,
    probe_depth_size,
    select_indices,
)
from profusion_live.datasets.folders import FASTCAMO_DEPTH_RE, FEMTO_DEPTH_RE, index_fastcamo, index_femto
from profusion_live.datasets.seven_scenes import index_7scenes
from profusion_live.datasets.tum import index_eth3d, index_tum, index_tum_keyframes
from profusion_live.errors import CalibrationError, DatasetError
from profusion_live.frame import Intrinsics

READERS: dict[str, Callable[[Path], LayoutIndex]] = {
    "tum": index_tum,
    "eth3d": index_eth3d,
    "7scenes": index_7scenes,
    "fastcamo": index_fastcamo,
    "femto": index_femto,
    "tum_keyframes": index_tum_keyframes,
}
LAYOUTS: tuple[str, ...] = tuple(READERS)

_LOOKED_FOR = (
    "tum_keyframes: rgb.txt + depth.txt with frame indices + truth_cam_poses.txt; "
    "eth3d: associated.txt + calibration.txt; "
    "tum: rgb.txt + depth.txt; "
    "7scenes: frame-NNNNNN.depth.png; "
    "femto: depth/depth_NNNNNN.png; "
    "fastcamo: depth/NNNNNN.png"
)


def _check_dir(path: Path) -> None:
    if not path.exists():
        raise DatasetError(f"dataset folder {path} does not exist")
    if not path.is_dir():
        hint = ""
        if re.search(r"\.(tgz|tar|tar\.gz|zip|bag|mcap)$", path.name, re.IGNORECASE):
            hint = " (extract the archive / convert the recording into a folder first)"
        raise DatasetError(f"dataset path {path} is not a directory{hint}")


def _first_entry_is_index(f: Path) -> bool:
    try:
        with open(f, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                s = line.strip()
                if s and not s.startswith("#"):
                    return re.fullmatch(r"\d+", s.split()[0]) is not None
    except OSError:
        return False
    return False


def _any_match(folder: Path, pattern: re.Pattern[str]) -> bool:
    if not folder.is_dir():
        return False
    return any(pattern.match(e.name) for e in os.scandir(folder))


def _detect(path: Path) -> str | None:
    has = lambda name: (path / name).is_file()
    if has("rgb.txt") and has("depth.txt") and has("truth_cam_poses.txt") and _first_entry_is_index(path / "depth.txt"):
        return "tum_keyframes"
    if has("associated.txt") and has("calibration.txt"):
        return "eth3d"
    if has("rgb.txt") and has("depth.txt"):
        return "tum"
    if next(path.glob("frame-*.depth.png"), None) is not None:
        return "7scenes"
    if _any_match(path / "depth", FEMTO_DEPTH_RE):
        return "femto"
    if _any_match(path / "depth", FASTCAMO_DEPTH_RE):
        return "fastcamo"
    return None


def detect_layout(path: str | os.PathLike[str]) -> str:
    """The layout of a dataset folder: one of :data:`LAYOUTS`; DatasetError if none matches."""
    path = Path(path).expanduser()
    _check_dir(path)
    layout = _detect(path)
    if layout is not None:
        return layout
    hints = []
    try:
        subs = sorted(p for p in path.iterdir() if p.is_dir())[:64]
    except OSError:
        subs = []
    for s in subs:
        lay = _detect(s)
        if lay is not None:
            hints.append(f"{s.name} ({lay})")
    hint = f"; these subfolders look like datasets: {', '.join(hints[:8])}" if hints else ""
    raise DatasetError(f"unknown dataset layout in {path}: looked for {_LOOKED_FOR}{hint}")


def open_dataset(path: str | os.PathLike[str], *, stride: int = 1, drop: float = 0.0, seed: int = 0,
                 max_frames: int | None = None, depth_scale: float | None = None,
                 intrinsics: Intrinsics | str | os.PathLike[str] | None = None,
                 layout: str | None = None, intrinsics_scale: float | None = None) -> Dataset:
    """Index a dataset folder (no image is decoded here) and select its frames.

    ``stride``: keep frames 0, N, 2N...; ``drop``: then drop that share at random (never the first,
    ``numpy.random.default_rng(seed)``); ``max_frames``: then cap the count. ``depth_scale`` (raw
    units per metre) overrides the layout's (5000 TUM/ETH3D, 1000 others; femto: the calibration's).
    ``intrinsics``: an :class:`Intrinsics`, or a profile name/path (see :mod:`profusion_live.calib`),
    replacing the dataset's own calibration. ``intrinsics_scale``: scale those intrinsics (images
    resized by that factor, e.g. 0.5 for 320x240 images with 640x480 intrinsics). ``layout`` skips detection.
    The intrinsics must fit the images (size, principal point inside, 10-170 degree field of view).
    """
    check_selection(stride, drop, seed, max_frames)
    scale_override = check_depth_scale(depth_scale)
    if layout is not None and layout not in READERS:
        raise DatasetArgumentError(f"unknown layout {layout!r}; expected one of {', '.join(LAYOUTS)}")
    if intrinsics is not None and not isinstance(intrinsics, (Intrinsics, str, os.PathLike)):
        raise DatasetArgumentError(
            f"intrinsics must be an Intrinsics or a profile name/path, got {type(intrinsics).__name__}")
    path = Path(path).expanduser()
    _check_dir(path)
    lay = layout or detect_layout(path)
    index = READERS[lay](path)
    if not index.records:
        raise DatasetError(f"{path} looks like a {lay} dataset but has no frames (looked for {index.looked_for})")
    size = probe_depth_size(index.records)
    calib_scale: float | None
    if intrinsics is None:
        intr, calib_scale = index.calibrate(size)
    elif isinstance(intrinsics, Intrinsics):
        intr, calib_scale = intrinsics, None
    else:
        intr, calib_scale = load_profile(intrinsics, size=size)
    if not isinstance(intr, Intrinsics):  # pragma: no cover - guards reader bugs
        raise CalibrationError(f"no intrinsics for {path}")
    if intrinsics_scale is not None:
        if not (isinstance(intrinsics_scale, (int, float)) and intrinsics_scale > 0):
            raise DatasetArgumentError(f"intrinsics_scale must be a positive number, got {intrinsics_scale!r}")
        intr = intr.scaled(float(intrinsics_scale))
    check_size(intr, size, str(path))
    intr.check_plausible(f"intrinsics of {path}")
    if scale_override is not None:
        scale = scale_override
    elif index.depth_scale is not None:
        scale = index.depth_scale
    else:
        scale = calib_scale if calib_scale is not None else 1000.0
    positions = select_indices(len(index.records), stride=stride, drop=float(drop), seed=seed, max_frames=max_frames)
    return Dataset(path, lay, index, intr, scale, positions)
