"""Dataset folder -> MCAP recording or ROS 2 bag (frames, calibration and the whole ground-truth trajectory)."""
from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.mcap_io import (
    FRAME_COLOR,
    FRAME_COLOR_GT,
    FRAME_DEPTH,
    FRAME_WORLD,
    McapFrameWriter,
    check_new_recording,
    color_time_ns,
    depth_to_raw,
    publish_recording,
)
from profusion_live.capture.replay import DatasetSource
from profusion_live.capture.rosbag import (
    CAMERA_INFO,
    IMAGE,
    IMU,
    ORBBEC_TOPICS,
    TF,
    _camera_info,
    _image,
    _imu,
    _rosbags,
    _tf,
)
from profusion_live.errors import RecordingError

log = logging.getLogger(__name__)


def _s_to_ns(t: float) -> int:
    """Seconds -> ns at µs precision, so that ``ns / 1e9`` gives back the same float."""
    return round(float(t) * 1e6) * 1000


def convert_dataset(path: str | Path, out: str | Path, *, color: str = "jpeg", jpeg_quality: int = 90,
                    chunk_size: int = 2 * 2**20, compression: str = "zstd", config_yaml: str | None = None,
                    progress: bool = False, depth_format: str = "mm", force: bool = False,
                    **open_kw: Any) -> dict[str, Any]:
    """Write the (selected) frames of a dataset folder and its ground truth into ``out``.

    ``open_kw`` are :func:`profusion_live.datasets.open_dataset` arguments (stride, max_frames, ...).
    The ground-truth poses within the images' time range (plus 1 s on each side; not only those of the
    kept frames) go to ``/groundtruth`` (``world`` -> ``camera_color_gt``) interleaved by time, so a replay
    reports the same ATE as the folder; each frame's own ground-truth pose also places ``camera_color`` in
    ``world`` on ``/tf``. ``depth_format="mm"`` (default, REP 118 16UC1) quantises depth to 1 mm (TUM's
    units are 0.2 mm); ``"float"`` (32FC1 metres) keeps it exactly. An existing ``out`` is never
    replaced unless ``force`` (checked before anything is converted).
    """
    from tqdm import tqdm

    from profusion_live.util import progress_enabled

    check_new_recording(out, force=force)

    src = DatasetSource(path, **open_kw)
    src.open()
    ds = src.ds
    meta = src.metadata
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    gt = ds.groundtruth()
    if gt is not None:  # only within the images' time range (+ 1 s): no timeline stretched by unused poses
        stamps = [_s_to_ns(t) for t in ds.timestamps]
        lo, hi = min(stamps) - 1_000_000_000, max(stamps) + 1_000_000_000
        keep = [i for i, t in enumerate(gt[0]) if lo <= _s_to_ns(t) <= hi]
        gt = (gt[0][keep], gt[1][keep]) if keep else None
    gt_ns: list[int] = [] if gt is None else [_s_to_ns(t) for t in gt[0]]
    gi = 0
    w = McapFrameWriter(tmp, meta, color=color, jpeg_quality=jpeg_quality, chunk_size=chunk_size,
                        compression=compression, config_yaml=config_yaml, gt=gt is not None,
                        depth_format=depth_format, poses="frames" if gt is not None else "static",
                        extra_metadata={"source_dataset": {"path": str(Path(path).resolve()), "layout": ds.layout,
                                                           "name": ds.name, "frames": str(len(ds))}})
    w.add_metadata("profusion_dataset", {"has_timestamps": str(bool(ds.has_timestamps))})
    n = 0
    try:
        with src:
            for f in tqdm(src.frames(), total=len(ds), unit="frame", disable=not progress_enabled(progress)):
                t = int(f.meta["device_ts_ns"])
                while gt is not None and gi < len(gt_ns) and gt_ns[gi] <= t:
                    w.write_groundtruth(gt_ns[gi], gt[1][gi])
                    gi += 1
                if f.T_world_cam_gt is not None:  # per-frame GT is already in /groundtruth; it places the camera
                    w.write_pose(t, f.T_world_cam_gt)
                    f = type(f)(f.index, f.timestamp, f.depth, f.color, f.intrinsics, None, f.meta)
                w.write_frame(f)
                n += 1
            while gt is not None and gi < len(gt_ns):
                w.write_groundtruth(gt_ns[gi], gt[1][gi])
                gi += 1
        w.add_metadata("recording_stats", {"written": str(n), "dropped": "0", "groundtruth_poses": str(gi)})
        w.close(fsync=True)
    except BaseException:
        w.close(fsync=False)
        tmp.unlink(missing_ok=True)
        raise
    publish_recording(tmp, out, force=force)
    return {"output": str(out), "frames": n, "groundtruth_poses": gi, "bytes": out.stat().st_size,
            "skipped": list(ds.skipped), "depth_scale": w.depth_scale, "depth_format": depth_format,
            "dataset": ds.name,
            "intrinsics": meta.intrinsics,
            "gt_first_last": None if gt is None else (float(gt[0][0]), float(np.max(gt[0])))}


def convert_to_ros2(path: str | Path, out: str | Path, *, depth_format: str = "mm", progress: bool = False,
                    **open_kw: Any) -> dict[str, Any]:
    """Write a dataset folder (or recording) as a rosbag2 folder ``out`` (MCAP storage, CDR, ROS 2 Humble types).

    Depth is 16UC1 millimetres (``depth_format="mm"``) or 32FC1 metres (``"float"``, lossless). The bag is
    written to ``out.partial`` and renamed when complete; an existing ``out`` is refused.
    """
    from rosbags.rosbag2 import StoragePlugin, Writer
    from tqdm import tqdm

    from profusion_live.util import progress_enabled

    if depth_format not in ("mm", "float"):
        raise RecordingError(f"depth format must be mm or float, got {depth_format!r}")
    ts = _rosbags()
    out = Path(out)
    if out.exists():
        raise RecordingError(f"{out} exists: a rosbag2 is a folder and is never overwritten (remove it first)")
    tmp = out.with_name(out.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    src = DatasetSource(path, **open_kw)
    src.open()
    meta = src.metadata
    ds = src.ds
    gt = ds.groundtruth()
    n = g = 0
    try:
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as w:
            c = {k: w.add_connection(v, IMAGE if "image" in v else CAMERA_INFO, typestore=ts)
                 for k, v in ORBBEC_TOPICS.items()}
            tf_static = w.add_connection("/tf_static", TF, typestore=ts)
            tf = w.add_connection("/tf", TF, typestore=ts)
            gtc = w.add_connection("/groundtruth", TF, typestore=ts) if gt is not None else None
            imuc = w.add_connection("/camera/imu", IMU, typestore=ts) if meta.has_imu else None
            depth_frame = FRAME_COLOR if meta.registered else FRAME_DEPTH

            def put(conn: Any, t: int, msg: Any) -> None:
                w.write(conn, t, ts.serialize_cdr(msg, conn.msgtype))

            with src:
                for f in tqdm(src.frames(), total=len(ds), unit="frame", disable=not progress_enabled(progress)):
                    t = int(f.meta["device_ts_ns"])
                    if n == 0:
                        put(tf_static, t, _tf(ts, t, FRAME_COLOR, FRAME_DEPTH, np.eye(4)))
                    if depth_format == "mm":
                        put(c["depth"], t, _image(ts, t, depth_frame, depth_to_raw(f.depth, 1000.0), "16UC1"))
                    else:
                        put(c["depth"], t, _image(ts, t, depth_frame, f.depth.astype(np.float32), "32FC1"))
                    put(c["depth_info"], t, _camera_info(ts, f.intrinsics, t, depth_frame))
                    if f.color is not None:
                        tc = color_time_ns(f, t)
                        put(c["color"], tc, _image(ts, tc, FRAME_COLOR, f.color, "rgb8"))
                        put(c["color_info"], tc, _camera_info(ts, f.intrinsics, tc, FRAME_COLOR))
                    if f.T_world_cam_gt is not None:
                        put(tf, t, _tf(ts, t, FRAME_WORLD, FRAME_COLOR, f.T_world_cam_gt))
                    for smp in (f.meta.get("imu") or []) if imuc is not None else []:
                        put(imuc, smp.t_ns, _imu(ts, smp))
                    n += 1
            if gt is not None and gtc is not None:
                stamps = [round(x * 1e6) * 1000 for x in ds.timestamps]
                lo, hi = min(stamps) - 1_000_000_000, max(stamps) + 1_000_000_000
                for t_s, T in zip(*gt):
                    t = round(float(t_s) * 1e6) * 1000
                    if lo <= t <= hi:
                        put(gtc, t, _tf(ts, t, FRAME_WORLD, FRAME_COLOR_GT, T))
                        g += 1
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    os.replace(tmp, out)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    return {"output": str(out), "frames": n, "groundtruth_poses": g, "bytes": size, "depth_format": depth_format}
