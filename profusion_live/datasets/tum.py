"""TUM RGB-D, ETH3D SLAM and TUM keyframe folders (timestamped, TUM trajectory files).

Frame timestamps are those of the depth images (the geometry every stage works on); the colour
timestamp is kept in ``frame.meta["timestamp_rgb"]``. Per-frame ground truth is the nearest
ground-truth pose within 0.02 s.
"""
from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from profusion_live.calib import find_folder_calibration, load_profile, read_calibration_txt
from profusion_live.datasets.base import FrameRecord, GroundTruth, LayoutIndex
from profusion_live.errors import CalibrationError, DatasetError
from profusion_live.frame import Intrinsics
from profusion_live.geometry.se3 import quat_to_rot

#: Maximum rgb/depth (and frame/ground-truth) time difference, as in TUM's associate.py.
log = logging.getLogger(__name__)

MAX_DT = 0.02
TUM_DEPTH_SCALE = 5000.0


def read_list(path: Path, min_cols: int) -> list[tuple[int, list[str]]]:
    """Non-comment lines of a whitespace-separated text file as ``(line number, tokens)``."""
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as e:
        raise DatasetError(f"cannot read {path}: {e}") from e
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        toks = s.replace(",", " ").split()
        if len(toks) < min_cols:
            raise DatasetError(f"{path}:{n}: expected at least {min_cols} columns, got {line!r}")
        out.append((n, toks))
    return out


def _stamp(tok: str, path: Path, n: int) -> float:
    try:
        return float(tok)
    except ValueError:
        raise DatasetError(f"{path}:{n}: {tok!r} is not a timestamp") from None


def drop_repeated(rows: list[tuple[int, list[str]]], path: Path, col: int = 0) -> list[tuple[int, list[str]]]:
    """``rows`` without those whose timestamp (token ``col``) repeats an earlier row's, with one warning.

    A duplicated line would otherwise be fused twice and written twice to the trajectory.
    """
    seen: dict[str, int] = {}
    out = []
    dropped: list[tuple[int, int]] = []
    for n, toks in rows:
        key = toks[col]
        if key in seen:
            dropped.append((n, seen[key]))
            continue
        seen[key] = n
        out.append((n, toks))
    if dropped:
        n, first = dropped[0]
        more = f" (and {len(dropped) - 1} more)" if len(dropped) > 1 else ""
        log.warning("%s: line %d repeats the timestamp of line %d%s; repeated lines dropped", path, n, first, more)
    return out


def read_stamped_files(path: Path) -> tuple[np.ndarray, list[str]]:
    """``rgb.txt`` / ``depth.txt``: (timestamps, relative file names); repeated timestamps dropped (warned)."""
    rows = drop_repeated(read_list(path, 2), path)
    return np.array([_stamp(t[0], path, n) for n, t in rows], dtype=np.float64), [t[1] for _, t in rows]


def read_tum_trajectory(path: Path) -> GroundTruth:
    """TUM trajectory ``t tx ty tz qx qy qz qw``: (timestamps [M], poses [M,4,4]) sorted by time.

    Rows with non-finite values are dropped.
    """
    rows = read_list(path, 8)
    try:
        a = np.array([[float(x) for x in t[:8]] for _, t in rows], dtype=np.float64).reshape(-1, 8)
    except ValueError as e:
        raise DatasetError(f"{path}: trajectory rows must be 't tx ty tz qx qy qz qw' numbers: {e}") from None
    return rows_to_trajectory(a)


def rows_to_trajectory(a: np.ndarray) -> GroundTruth:
    """(times, 4x4 poses) from rows ``t tx ty tz qx qy qz qw``: non-finite rows dropped, sorted by time."""
    a = a[np.isfinite(a).all(axis=1)]
    a = a[np.argsort(a[:, 0], kind="stable")]
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    if len(a):
        poses[:, :3, :3] = quat_to_rot(a[:, 4:8])
        poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0].copy(), poses


def associate(first: Sequence[float] | np.ndarray, second: Sequence[float] | np.ndarray,
              max_difference: float = MAX_DT, offset: float = 0.0) -> list[tuple[int, int]]:
    """TUM ``associate.py`` matching: ``(i, j)`` index pairs, one-to-one, sorted by ``first[i]``.

    Candidate pairs with ``|first[i] - (second[j] + offset)| < max_difference`` are taken greedily
    by increasing difference.
    """
    a = np.asarray(first, dtype=np.float64)
    b = np.asarray(second, dtype=np.float64) + offset
    order = np.argsort(b, kind="stable")
    bs = b[order]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    cands: list[tuple[float, float, float, int, int]] = []
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            j = int(order[k])
            d = abs(a[i] - b[j])
            if d < max_difference:
                cands.append((d, a[i], b[j], i, j))
    cands.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    out = []
    for _, _, _, i, j in cands:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            out.append((i, j))
    out.sort(key=lambda ij: (a[ij[0]], ij[0]))
    return out


def nearest_pose(gt: GroundTruth | None, t: float, max_dt: float = MAX_DT) -> np.ndarray | None:
    """Ground-truth pose nearest to time ``t`` if within ``max_dt``, else None."""
    if gt is None or len(gt[0]) == 0:
        return None
    ts, poses = gt
    k = int(np.searchsorted(ts, t))
    best = None
    for c in (k - 1, k):
        if 0 <= c < len(ts) and abs(ts[c] - t) <= max_dt and (best is None or abs(ts[c] - t) < abs(ts[best] - t)):
            best = c
    return None if best is None else poses[best].copy()


_FR_RE = re.compile(r"(?:freiburg|(?<![a-z0-9])fr)_?([123])(?![0-9])", re.IGNORECASE)


def tum_camera_number(path: Path) -> int | None:
    """1, 2 or 3 for freiburg1/2/3: from the ``# file: '...freiburgN...'`` headers, else the folder name."""
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        f = path / name
        if not f.is_file():
            continue
        try:
            with open(f, encoding="utf-8", errors="replace") as fh:
                head = [fh.readline() for _ in range(3)]
        except OSError:
            continue
        for line in head:
            if line.startswith("#"):
                m = re.search(r"freiburg_?([123])(?![0-9])", line, re.IGNORECASE)
                if m:
                    return int(m.group(1))
    m = _FR_RE.search(path.resolve().name)
    return int(m.group(1)) if m else None


def _tum_calibrate(path: Path, size: tuple[int, int] | None, *, yaml_first: bool = False
                   ) -> tuple[Intrinsics, float | None]:
    """TUM-like intrinsics: calibration.txt, a calibration YAML in the folder, or freiburg1/2/3."""
    def from_txt() -> tuple[Intrinsics, float | None] | None:
        f = path / "calibration.txt"
        return (read_calibration_txt(f, size or (640, 480)), None) if f.is_file() else None

    def from_yaml() -> tuple[Intrinsics, float | None] | None:
        found = find_folder_calibration(path, size=size or (640, 480))
        return (found[0], found[1]) if found else None

    for src in ((from_yaml, from_txt) if yaml_first else (from_txt, from_yaml)):
        r = src()
        if r is not None:
            return r
    n = tum_camera_number(path)
    if n is None:
        raise CalibrationError(
            f"cannot tell which TUM camera (freiburg1/2/3) recorded {path}: no calibration.txt or calibration "
            "YAML in the folder and no 'freiburgN'/'frN' in the folder name or the rgb.txt header; pass the "
            "intrinsics (e.g. --intrinsics calib/tum_fr1.yaml)")
    return load_profile(f"tum_fr{n}")


def index_tum(path: Path) -> LayoutIndex:
    """TUM RGB-D: rgb.txt + depth.txt associated by nearest timestamp (< 0.02 s), groundtruth.txt."""
    t_rgb, f_rgb = read_stamped_files(path / "rgb.txt")
    t_dep, f_dep = read_stamped_files(path / "depth.txt")
    gt_file = path / "groundtruth.txt"
    gt = read_tum_trajectory(gt_file) if gt_file.is_file() else None
    records = []
    for k, (i, j) in enumerate(associate(t_rgb, t_dep)):
        ts = float(t_dep[j])
        records.append(FrameRecord(
            index=k, timestamp=ts, depth_path=path / f_dep[j], color_path=path / f_rgb[i],
            pose=nearest_pose(gt, ts), meta={"timestamp_rgb": float(t_rgb[i]), "timestamp_depth": ts}))
    return LayoutIndex(
        records=records, has_timestamps=True, depth_scale=TUM_DEPTH_SCALE,
        calibrate=lambda size: _tum_calibrate(path, size), groundtruth=lambda: gt,
        looked_for=f"rgb/depth pairs within {MAX_DT} s in rgb.txt ({len(t_rgb)} entries) and depth.txt "
                   f"({len(t_dep)} entries)")


def index_eth3d(path: Path) -> LayoutIndex:
    """ETH3D SLAM: associated.txt (t_rgb rgb t_depth depth), calibration.txt (fx fy cx cy), groundtruth.txt."""
    f = path / "associated.txt"
    rows = drop_repeated(read_list(f, 4), f, col=2)
    gt_file = path / "groundtruth.txt"
    gt = read_tum_trajectory(gt_file) if gt_file.is_file() else None
    records = []
    for k, (n, t) in enumerate(rows):
        t_rgb, t_dep = _stamp(t[0], f, n), _stamp(t[2], f, n)
        records.append(FrameRecord(
            index=k, timestamp=t_dep, depth_path=path / t[3], color_path=path / t[1],
            pose=nearest_pose(gt, t_dep), meta={"timestamp_rgb": t_rgb, "timestamp_depth": t_dep}))

    def calibrate(size: tuple[int, int] | None) -> tuple[Intrinsics, float | None]:
        return read_calibration_txt(path / "calibration.txt", size), None

    return LayoutIndex(records=records, has_timestamps=True, depth_scale=TUM_DEPTH_SCALE,
                       calibrate=calibrate, groundtruth=lambda: gt, looked_for=f"rows in {f}")


def index_tum_keyframes(path: Path) -> LayoutIndex:
    """TUM keyframe folder: rgb.txt / depth.txt keyed by index i, truth_cam_poses.txt row i = frame i."""
    truth_file = path / "truth_cam_poses.txt"
    rows = read_list(truth_file, 8)
    try:
        a = np.array([[float(x) for x in t[:8]] for _, t in rows], dtype=np.float64).reshape(-1, 8)
    except ValueError as e:
        raise DatasetError(f"{truth_file}: rows must be 'timestamp tx ty tz qx qy qz qw': {e}") from None
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    if len(a):
        poses[:, :3, :3] = quat_to_rot(a[:, 4:8])
        poses[:, :3, 3] = a[:, 1:4]

    def keyed(name: str) -> dict[int, str]:
        f = path / name
        out: dict[int, str] = {}
        for n, t in read_list(f, 2):
            if not re.fullmatch(r"\d+", t[0]):
                raise DatasetError(f"{f}:{n}: expected a frame index, got {t[0]!r}")
            out[int(t[0])] = t[1]
        return out

    rgb, dep = keyed("rgb.txt"), keyed("depth.txt")
    records = []
    for k, i in enumerate(sorted(dep)):
        if i >= len(a):
            raise DatasetError(f"{path / 'depth.txt'} lists frame {i} but {truth_file} has only {len(a)} rows")
        T = poses[i] if np.isfinite(a[i]).all() else None
        records.append(FrameRecord(
            index=k, timestamp=float(a[i, 0]), depth_path=path / dep[i],
            color_path=path / rgb[i] if i in rgb else None, pose=None if T is None else T.copy(),
            meta={"keyframe_id": i}))
    ok = np.isfinite(a).all(axis=1)
    gt = (a[ok, 0].copy(), poses[ok].copy())
    return LayoutIndex(records=records, has_timestamps=True, depth_scale=TUM_DEPTH_SCALE,
                       calibrate=lambda size: _tum_calibrate(path, size, yaml_first=True),
                       groundtruth=lambda: gt, looked_for=f"indexed rows in {path / 'depth.txt'}")
