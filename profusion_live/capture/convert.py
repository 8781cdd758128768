"""Dataset folder -> MCAP recording (frames, calibration and the whole ground-truth trajectory)."""
from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from profusion_live.capture.mcap_io import McapFrameWriter
from profusion_live.capture.replay import DatasetSource

log = logging.getLogger(__name__)


def _s_to_ns(t: float) -> int:
    """Seconds -> ns at µs precision, so that ``ns / 1e9`` gives back the same float."""
    return int(round(float(t) * 1e6)) * 1000


def convert_dataset(path: str | Path, out: str | Path, *, color: str = "jpeg", jpeg_quality: int = 90,
                    chunk_size: int = 2 * 2**20, compression: str = "zstd", config_yaml: str | None = None,
                    progress: bool = False, **open_kw: Any) -> dict[str, Any]:
    """Write the (selected) frames of a dataset folder and its ground truth into ``out``.

    ``open_kw`` are :func:`profusion_live.datasets.open_dataset` arguments (stride, max_frames, ...).
    The ground-truth poses (all of them, not only those of the kept frames) go to ``/groundtruth``
    interleaved by time, so a replay reports the same ATE as the folder.
    """
    from tqdm import tqdm

    from profusion_live.util import progress_enabled

    src = DatasetSource(path, **open_kw)
    src.open()
    ds = src.ds
    meta = src.metadata
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".partial")
    gt = ds.groundtruth()
    gt_ns: list[int] = [] if gt is None else [_s_to_ns(t) for t in gt[0]]
    gi = 0
    w = McapFrameWriter(tmp, meta, color=color, jpeg_quality=jpeg_quality, chunk_size=chunk_size,
                        compression=compression, config_yaml=config_yaml, gt=gt is not None,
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
                if f.T_world_cam_gt is not None:  # per-frame GT is already in /groundtruth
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
    os.replace(tmp, out)
    return {"output": str(out), "frames": n, "groundtruth_poses": gi, "bytes": out.stat().st_size,
            "skipped": list(ds.skipped), "depth_scale": meta.depth_scale, "dataset": ds.name,
            "intrinsics": meta.intrinsics,
            "gt_first_last": None if gt is None else (float(gt[0][0]), float(np.max(gt[0])))}
