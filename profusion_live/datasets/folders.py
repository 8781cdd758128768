"""Image-folder layouts without timestamps: FastCaMo-Synth and Orbbec Femto Bolt recordings.

- FastCaMo-Synth: ``color/NNNNNN.png``, ``depth/NNNNNN.png`` (mm), a ground-truth text file with
  lines ``id x y z qx qy qz qw`` (camera-to-world), intrinsics 320 320 319.5 239.5.
- Femto Bolt: ``color/color_NNNNNN.jpg``, ``depth/depth_NNNNNN.png`` (mm); intrinsics from a
  calibration YAML in the folder (or ``intrinsics=``), never guessed.

A frame's timestamp is its file number; ground-truth timestamps are the ids of the GT file.
A missing colour image gives ``frame.color = None``.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from profusion_live.calib import check_size, find_folder_calibration, load_profile
from profusion_live.datasets.base import FrameRecord, GroundTruth, LayoutIndex
from profusion_live.datasets.tum import rows_to_trajectory
from profusion_live.errors import CalibrationError
from profusion_live.frame import Intrinsics

FASTCAMO_DEPTH_RE = re.compile(r"^(\d+)\.png$")
FEMTO_DEPTH_RE = re.compile(r"^depth_(\d+)\.png$")


def numbered_files(folder: Path, pattern: re.Pattern[str]) -> list[tuple[int, Path]]:
    """``(number, path)`` of the files in ``folder`` whose name matches ``pattern``, by number."""
    if not folder.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in folder.iterdir() if (m := pattern.match(p.name)))


def _id_trajectory_shape(path: Path) -> bool:
    """Whether a text file's first data line is ``id x y z qx qy qz qw`` (integer id, 8 columns)."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for _ in range(20):
                line = f.readline()
                if not line:
                    return False
                toks = line.split()
                if not toks or toks[0].startswith("#"):
                    continue
                if len(toks) != 8 or not re.fullmatch(r"\d+", toks[0]):
                    return False
                [float(t) for t in toks[1:]]
                return True
    except (OSError, ValueError):
        return False
    return False


def find_id_trajectory(folder: Path) -> Path | None:
    """A ``*.txt`` in ``folder`` shaped ``id x y z qx qy qz qw`` (groundtruth/traj/pose names first)."""
    files = sorted(p for p in folder.glob("*.txt") if p.is_file())
    files.sort(key=lambda p: 0 if re.search(r"gt|ground|traj|pose", p.name, re.IGNORECASE) else 1)
    return next((p for p in files if _id_trajectory_shape(p)), None)


def read_id_trajectory(path: Path) -> GroundTruth:
    """(ids as float [M], poses [M,4,4]) from ``id x y z qx qy qz qw`` lines, sorted by id."""
    rows = []
    for line in path.read_text(encoding="utf-8", errors="replace").splitlines():
        toks = line.split()
        if len(toks) == 8 and not toks[0].startswith("#"):
            try:
                rows.append([float(t) for t in toks])
            except ValueError:
                continue
    return rows_to_trajectory(np.asarray(rows, dtype=np.float64).reshape(-1, 8))


def index_fastcamo(path: Path) -> LayoutIndex:
    gt_file = find_id_trajectory(path)
    gt = read_id_trajectory(gt_file) if gt_file is not None else None
    by_id = {int(t): i for i, t in enumerate(gt[0])} if gt is not None else {}
    records = []
    for k, (num, dp) in enumerate(numbered_files(path / "depth", FASTCAMO_DEPTH_RE)):
        c = path / "color" / dp.name
        pose = gt[1][by_id[num]].copy() if gt is not None and num in by_id else None
        records.append(FrameRecord(index=k, timestamp=float(num), depth_path=dp,
                                   color_path=c if c.is_file() else None, pose=pose, meta={"frame_number": num}))

    def calibrate(size: tuple[int, int] | None) -> tuple[Intrinsics, float | None]:
        found = find_folder_calibration(path, size=size)
        if found is not None:
            return found[0], found[1]
        intr, _ = load_profile("fastcamo_synth")
        check_size(intr, size, str(path))
        return intr, None

    return LayoutIndex(records=records, has_timestamps=False, depth_scale=1000.0, calibrate=calibrate,
                       groundtruth=lambda: gt, looked_for=f"NNNNNN.png files in {path / 'depth'}")


def index_femto(path: Path) -> LayoutIndex:
    colors: dict[int, Path] = {}
    if (path / "color").is_dir():
        for p in (path / "color").iterdir():
            m = re.match(r"^color_(\d+)\.(jpg|jpeg|png)$", p.name, re.IGNORECASE)
            if m:
                colors.setdefault(int(m.group(1)), p)
    records = [FrameRecord(index=k, timestamp=float(num), depth_path=dp, color_path=colors.get(num),
                           meta={"frame_number": num})
               for k, (num, dp) in enumerate(numbered_files(path / "depth", FEMTO_DEPTH_RE))]

    def calibrate(size: tuple[int, int] | None) -> tuple[Intrinsics, float | None]:
        for folder in (path, path / "calib"):
            found = find_folder_calibration(folder, size=size) if folder.is_dir() else None
            if found is not None:
                return found[0], found[1]
        raise CalibrationError(
            f"no calibration YAML (camera_matrix or fx/fy/cx/cy) in the Femto Bolt folder {path}; pass the "
            "device's intrinsics (e.g. --intrinsics calib/orbbec_femto_bolt_640x576_nfov.yaml for nominal "
            "values, better the camera's own factory calibration)")

    return LayoutIndex(records=records, has_timestamps=False, depth_scale=None, calibrate=calibrate,
                       looked_for=f"depth_NNNNNN.png files in {path / 'depth'}")
