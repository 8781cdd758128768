"""The dataset object every reader returns: a lazy index of frames plus decoding and iteration.

Layout readers (tum.py, seven_scenes.py, folders.py) only build a :class:`LayoutIndex` (file paths,
timestamps, ground truth); images are decoded here, during iteration.
"""
from __future__ import annotations

import logging
import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from profusion_live.errors import DatasetError
from profusion_live.frame import INVALID_RAW_DEPTH, Intrinsics, RGBDFrame, depth_to_metres  # noqa: F401
from profusion_live.util import prefetch as prefetch_items
from profusion_live.util import read_image

logger = logging.getLogger(__name__)

GroundTruth = tuple[np.ndarray, np.ndarray]


class DatasetArgumentError(DatasetError, ValueError):
    """An argument of :func:`open_dataset` is invalid (a DatasetError that is also a ValueError)."""


@dataclass(frozen=True)
class FrameRecord:
    """One frame of the index: where its files are, when it was taken, its GT pose if known."""

    index: int
    timestamp: float
    depth_path: Path
    color_path: Path | None = None
    pose: np.ndarray | None = None
    pose_path: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class LayoutIndex:
    """What a layout reader finds in a folder (before calibration and frame selection)."""

    records: list[FrameRecord]
    has_timestamps: bool
    #: raw units per metre fixed by the dataset's format, or None where the device decides (femto).
    depth_scale: float | None
    #: ``calibrate(size)`` -> (Intrinsics, depth_scale | None) from the dataset's own files;
    #: ``size`` = (width, height) of the depth images where it could be read, else None.
    calibrate: Callable[[tuple[int, int] | None], tuple[Intrinsics, float | None]]
    groundtruth: Callable[[], GroundTruth | None] = lambda: None
    #: what was looked for, for the "no frames" error message.
    looked_for: str = ""


def png_header(path: Path) -> tuple[int, int, int, int] | None:
    """(width, height, bit depth, colour type) from a PNG's IHDR chunk, or None if not a readable PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(26)
    except OSError:
        return None
    if len(head) < 26 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    if w == 0 or h == 0:
        return None
    return int(w), int(h), head[24], head[25]


def probe_depth_size(records: list[FrameRecord], n: int = 5) -> tuple[int, int] | None:
    """Depth image size (width, height) read from the PNG headers of the first ``n`` frames.

    Raises DatasetError when the readable headers are all of a non-depth format (8-bit, RGB...).
    Returns None when no header could be read (the frames are then checked while decoding).
    """
    good: list[tuple[int, int]] = []
    bad: list[tuple[Path, int, int]] = []
    for rec in records[:n]:
        hdr = png_header(rec.depth_path)
        if hdr is None:
            continue
        w, h, bits, ctype = hdr
        if bits == 16 and ctype == 0:
            good.append((w, h))
        else:
            bad.append((rec.depth_path, bits, ctype))
    if good:
        return max(set(good), key=good.count)
    if bad:
        p, bits, ctype = bad[0]
        kind = {0: "grey", 2: "RGB", 3: "palette", 4: "grey+alpha", 6: "RGBA"}.get(ctype, f"type {ctype}")
        raise DatasetError(f"depth images must be 16-bit single-channel PNGs; {p} is {bits}-bit {kind}")
    return None


def read_pose_txt(path: Path) -> np.ndarray | None:
    """4x4 pose from a text file of 16 numbers (7-Scenes ``frame-*.pose.txt``); None if absent/invalid."""
    try:
        vals = [float(t) for t in path.read_text().split()]
    except (OSError, ValueError):
        return None
    if len(vals) != 16:
        return None
    T = np.asarray(vals, dtype=np.float64).reshape(4, 4)
    return T if np.isfinite(T).all() else None


def select_indices(n: int, *, stride: int = 1, drop: float = 0.0, seed: int = 0,
                   max_frames: int | None = None) -> list[int]:
    """Positions kept out of ``n`` frames: every ``stride``-th, minus a random ``drop`` share, capped.

    The dropped frames (``round(drop * m)`` of the ``m`` strided ones, never the first) are drawn
    with ``numpy.random.default_rng(seed)``, so the selection is deterministic for a seed.
    """
    kept = list(range(0, n, stride))
    if drop > 0 and len(kept) > 1:
        k = min(round(drop * len(kept)), len(kept) - 1)
        if k > 0:
            rng = np.random.default_rng(seed)
            gone = set(rng.choice(np.arange(1, len(kept)), size=k, replace=False).tolist())
            kept = [p for i, p in enumerate(kept) if i not in gone]
    if max_frames is not None:
        kept = kept[:max_frames]
    return kept


def check_selection(stride: int, drop: float, seed: int, max_frames: int | None) -> None:
    """The frame-selection arguments of every reader (folders, recordings, bags): DatasetArgumentError if bad."""
    if isinstance(stride, bool) or not isinstance(stride, int) or stride < 1:
        raise DatasetArgumentError(f"stride must be an integer >= 1, got {stride!r}")
    if isinstance(drop, bool) or not isinstance(drop, (int, float)) or not (math.isfinite(drop) and 0 <= drop < 1):
        raise DatasetArgumentError(f"drop must be a fraction in [0, 1), got {drop!r}")
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise DatasetArgumentError(f"seed must be an integer, got {seed!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise DatasetArgumentError(f"max_frames must be None or an integer >= 1, got {max_frames!r}")


def select_frames(n: int, *, stride: int = 1, drop: float = 0.0, seed: int = 0,
                  max_frames: int | None = None) -> list[int]:
    """:func:`check_selection`, then :func:`select_indices`: the kept positions out of ``n`` frames."""
    check_selection(stride, drop, seed, max_frames)
    return select_indices(n, stride=stride, drop=float(drop), seed=seed, max_frames=max_frames)


class Dataset:
    """A lazily read RGB-D sequence; iterate it (or :meth:`iter_frames`) to get :class:`RGBDFrame` s.

    Attributes: ``name`` (folder name), ``path``, ``layout``, ``intrinsics`` (depth camera; colour
    is registered to depth), ``depth_scale`` (raw units per metre), ``has_timestamps``, ``indices``
    (original indices of the kept frames), ``skipped`` (``(index, reason)`` of the frames skipped
    by the latest iteration).
    """

    def __init__(self, path: Path, layout: str, index: LayoutIndex, intrinsics: Intrinsics,
                 depth_scale: float, positions: list[int]) -> None:
        self.path = path
        self.name = path.resolve().name
        self.layout = layout
        self.intrinsics = intrinsics
        self.depth_scale = float(depth_scale)
        self.has_timestamps = index.has_timestamps
        self._index = index
        self._records = [index.records[p] for p in positions]
        self.indices: list[int] = [r.index for r in self._records]
        self.skipped: list[tuple[int, str]] = []
        self._gt: GroundTruth | None = None
        self._gt_loaded = False

    def __repr__(self) -> str:
        return (f"Dataset({self.name!r}, layout={self.layout!r}, frames={len(self)}, "
                f"depth_scale={self.depth_scale:g}, intrinsics={self.intrinsics})")

    def __len__(self) -> int:
        return len(self._records)

    @property
    def timestamps(self) -> np.ndarray:
        """Timestamps of the kept frames (seconds, or frame indices without timestamps)."""
        return np.array([r.timestamp for r in self._records], dtype=np.float64)

    def groundtruth(self) -> GroundTruth | None:
        """``(timestamps [M], poses [M,4,4])`` camera-to-world of the whole sequence, or None.

        Timestamps share the frames' time base (frame indices for datasets without timestamps).
        """
        if not self._gt_loaded:
            self._gt = self._index.groundtruth()
            self._gt_loaded = True
        if self._gt is None:
            return None
        return self._gt[0].copy(), self._gt[1].copy()

    # -- decoding ---------------------------------------------------------------------------------

    def _decode(self, rec: FrameRecord) -> tuple[RGBDFrame | None, str | None]:
        """The frame, or (None, reason) when it cannot be read."""
        raw = read_image(rec.depth_path, cv2.IMREAD_UNCHANGED)  # bytes + imdecode: any path, even non-UTF-8
        if raw is None:
            what = "missing" if not rec.depth_path.exists() else "unreadable"
            return None, f"{what} depth image {rec.depth_path}"
        if raw.dtype != np.uint16 or raw.ndim != 2:
            return None, f"depth {rec.depth_path} is {raw.dtype} {raw.shape}, expected uint16 HxW"
        h, w = raw.shape
        intr = self.intrinsics
        if (w, h) != (int(intr.width), int(intr.height)):
            return None, f"depth {rec.depth_path} is {w}x{h}, intrinsics are for {intr.width}x{intr.height}"
        color = None
        if rec.color_path is not None:
            bgr = read_image(rec.color_path, cv2.IMREAD_COLOR)
            if bgr is None:
                what = "missing" if not rec.color_path.exists() else "unreadable"
                return None, f"{what} colour image {rec.color_path}"
            if bgr.shape[:2] != raw.shape:
                return None, (f"colour {rec.color_path} is {bgr.shape[1]}x{bgr.shape[0]} but depth is {w}x{h} "
                              "(colour must be registered to depth)")
            color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        depth = depth_to_metres(raw, self.depth_scale)
        pose = rec.pose
        if pose is None and rec.pose_path is not None:
            pose = read_pose_txt(rec.pose_path)
        meta = {"depth_path": str(rec.depth_path),
                "color_path": None if rec.color_path is None else str(rec.color_path), **rec.meta}
        frame = RGBDFrame(index=rec.index, timestamp=float(rec.timestamp), depth=depth, color=color,
                          intrinsics=intr, T_world_cam_gt=None if pose is None else pose.copy(), meta=meta)
        return frame, None

    def __getitem__(self, i: int) -> RGBDFrame:
        """The ``i``-th kept frame (position, not original index); DatasetError if it is unreadable."""
        frame, reason = self._decode(self._records[i])
        if frame is None:
            raise DatasetError(f"{self.name}: frame {self._records[i].index}: {reason}")
        return frame

    # -- iteration --------------------------------------------------------------------------------

    def _accept(self, rec: FrameRecord, frame: RGBDFrame | None, reason: str | None) -> RGBDFrame | None:
        if frame is None:
            logger.warning("%s: skipping frame %d: %s", self.name, rec.index, reason)
            self.skipped.append((rec.index, str(reason)))
        return frame

    def _finish(self, yielded: int) -> None:
        if yielded == 0 and self.skipped:
            raise DatasetError(f"{self.name}: all {len(self.skipped)} frames were unreadable; "
                               f"first: frame {self.skipped[0][0]}: {self.skipped[0][1]}")

    def __iter__(self) -> Iterator[RGBDFrame]:
        self.skipped = []
        yielded = 0
        for rec in self._records:
            frame = self._accept(rec, *self._decode(rec))
            if frame is not None:
                yielded += 1
                yield frame
        self._finish(yielded)

    def iter_frames(self, prefetch: int = 4) -> Iterator[RGBDFrame]:
        """The same frames as ``iter(ds)``, decoded ``prefetch`` ahead in a background thread.

        The queue is bounded by ``prefetch``; closing the generator early (``break``, ``close()``)
        stops and joins the thread. Errors in the thread are raised here.
        """
        if isinstance(prefetch, bool) or not isinstance(prefetch, int) or prefetch < 1:
            raise DatasetArgumentError(f"prefetch must be an integer >= 1, got {prefetch!r}")
        self.skipped = []
        records = list(self._records)
        decoded = ((rec, *self._decode(rec)) for rec in records)
        yielded = 0
        gen = prefetch_items(decoded, prefetch, f"profusion-prefetch-{self.name}", DatasetError)
        try:
            for payload in gen:
                frame = self._accept(*payload)
                if frame is not None:
                    yielded += 1
                    yield frame
        finally:
            gen.close()  # stops and joins the decoding thread, also when the consumer stops early
        self._finish(yielded)


def check_depth_scale(v: float | None, what: str = "depth_scale") -> float | None:
    """Validate a user-given depth scale (raw units per metre)."""
    if v is None:
        return None
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise DatasetArgumentError(f"{what} must be a positive number (raw units per metre), got {v!r}") from None
    if not (math.isfinite(f) and f > 0):
        raise DatasetArgumentError(f"{what} must be a positive number (raw units per metre), got {v!r}")
    return f
