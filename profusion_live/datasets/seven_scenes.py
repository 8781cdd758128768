"""Microsoft 7-Scenes sequence folders: ``frame-NNNNNN.{color.png|color.jpg, depth.png, pose.txt}``.

No timestamps: a frame's timestamp is its frame number, and so are the ground-truth timestamps.
Depth is in millimetres, 65535 = invalid; pose files are 4x4 camera-to-world matrices.
"""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from profusion_live.calib import check_size, load_profile, read_matrix_txt
from profusion_live.datasets.base import FrameRecord, GroundTruth, LayoutIndex, read_pose_txt
from profusion_live.frame import Intrinsics

_DEPTH_RE = re.compile(r"frame-(\d+)\.depth\.png$")


def index_7scenes(path: Path) -> LayoutIndex:
    found = sorted((int(m.group(1)), p) for p in path.glob("frame-*.depth.png") if (m := _DEPTH_RE.search(p.name)))
    records = []
    for k, (num, dp) in enumerate(found):
        stem = dp.name[: -len(".depth.png")]
        color = next((c for c in (path / f"{stem}.color.png", path / f"{stem}.color.jpg") if c.is_file()), None)
        pose = path / f"{stem}.pose.txt"
        records.append(FrameRecord(index=k, timestamp=float(num), depth_path=dp, color_path=color,
                                   pose_path=pose if pose.is_file() else None, meta={"frame_number": num}))

    def calibrate(size: tuple[int, int] | None) -> tuple[Intrinsics, float | None]:
        f = path / "camera-intrinsics.txt"
        if f.is_file():
            return read_matrix_txt(f, size or (640, 480)), None
        intr, _ = load_profile("7scenes")
        check_size(intr, size, str(path))
        return intr, None

    def groundtruth() -> GroundTruth | None:
        ts, poses = [], []
        for r in records:
            T = read_pose_txt(r.pose_path) if r.pose_path is not None else None
            if T is not None:
                ts.append(r.timestamp)
                poses.append(T)
        if not ts:
            return None
        return np.asarray(ts, dtype=np.float64), np.stack(poses)

    return LayoutIndex(records=records, has_timestamps=False, depth_scale=1000.0, calibrate=calibrate,
                       groundtruth=groundtruth, looked_for=f"frame-NNNNNN.depth.png files in {path}")
