"""Dataset folder -> MCAP recording (frames, calibration and the whole ground-truth trajectory)."""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.mcap_io import McapFrameWriter, check_new_recording, publish_recording
from profusion_live.capture.replay import DatasetSource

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
