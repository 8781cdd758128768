"""Replays: an MCAP recording as a Dataset (:class:`McapDataset`) and any dataset as an RGBDSource.

:class:`McapDataset` has the interface of :class:`profusion_live.datasets.Dataset` (``name``,
``layout`` = "mcap", ``intrinsics``, ``depth_scale``, ``has_timestamps``, ``len()``, ``indices``,
``iter_frames(prefetch)``, ``groundtruth()``, ``skipped``), so
:func:`profusion_live.pipeline.reconstruct.reconstruct_dataset` runs on recordings unchanged.
A recording without footer (crash) or with corrupt chunks replays every readable chunk and logs a
warning saying how much was lost.

:class:`DatasetSource` turns a dataset folder or a recording into an :class:`RGBDSource`, with
optional real-time pacing and looping: the fake camera that drives the recorder's tests.
"""
from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from profusion_live.capture import mcap_io as mio
from profusion_live.capture.source import RGBDSource, SourceMetadata, depth_to_metres, make_frame, now_ns
from profusion_live.errors import DatasetError, RecordingError
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.util import prefetch as prefetch_items

log = logging.getLogger(__name__)


class McapDataset:
    """A profusion MCAP recording read as a dataset (two passes: index at open, decode while iterating)."""

    layout = "mcap"

    def __init__(self, path: str | Path, *, stride: int = 1, drop: float = 0.0, seed: int = 0,
                 max_frames: int | None = None, depth_scale: float | None = None,
                 intrinsics: str | Intrinsics | None = None, intrinsics_scale: float | None = None) -> None:
        self.path = Path(path)
        nm = self.path.name
        for suf in (".partial", ".mcap"):
            nm = nm.removesuffix(suf)
        self.name = nm
        self.skipped: list[tuple[int, str]] = []
        self.walk = mio.WalkReport(str(self.path), 0)
        self.metadata: dict[str, dict[str, str]] = {}
        self._scan()
        prof = self.metadata.get("profusion", {})
        ch_scale = self._depth_channel_scale
        # 16UC1 raw units per metre: the channel's (older files keep the dataset's, e.g. 5000), else REP 118 mm.
        # 32FC1 depth is metres and ignores it.
        recorded = float(ch_scale or prof.get("depth_scale", 1000.0))
        self.depth_scale = float(depth_scale) if depth_scale is not None else recorded
        if intrinsics is not None:
            if isinstance(intrinsics, Intrinsics):
                self.intrinsics = intrinsics
            else:
                from profusion_live.calib import check_size, load_profile

                intr, _ = load_profile(intrinsics, size=self._calib_size())
                check_size(intr, self._calib_size(), str(self.path))
                self.intrinsics = intr
        elif self._calib is not None:
            self.intrinsics = self._calib
        else:
            dev = self.device_metadata
            if dev is None or dev.intrinsics is None:
                raise RecordingError(f"{self.path}: no camera calibration in the recording (pass --intrinsics)")
            self.intrinsics = dev.intrinsics
        if intrinsics_scale is not None:
            self.intrinsics = self.intrinsics.scaled(float(intrinsics_scale))
        self.intrinsics.check_plausible(f"intrinsics of {self.path}")
        hts = self.metadata.get("profusion_dataset", {}).get("has_timestamps")
        if hts is None:
            dev = self.device_metadata
            hts = str(dev.extra.get("has_timestamps", True)) if dev is not None else "True"
        self.has_timestamps = hts == "True"
        from profusion_live.datasets.base import select_frames

        pos = select_frames(len(self._frames), stride=stride, drop=drop or 0.0, seed=seed or 0, max_frames=max_frames)
        self._kept = [self._frames[p] for p in pos]
        self.indices = [f[0] for f in self._kept]
        if not self.walk.complete or self.walk.bad_chunks:
            log.warning("%s: %s; replaying the %d complete frames that could be read", self.path,
                        self.walk.describe(), len(self._frames))

    # -- pass 1 -----------------------------------------------------------------------------------
    def _scan(self) -> None:
        from mcap.records import Channel, Message, Metadata, Schema

        pb = mio._pb()
        schemas: dict[int, str] = {}
        self._topics: dict[int, tuple[str, str]] = {}
        self._depth_channel_scale: float | None = None
        self._calib: Intrinsics | None = None
        frames: dict[int, list[int]] = {}
        order: list[int] = []
        gt: list[tuple[int, np.ndarray]] = []
        self._has_color_channel = False
        for r in mio.walk_records(self.path, self.walk):
            if isinstance(r, Schema):
                schemas[r.id] = r.name
            elif isinstance(r, Channel):
                self._topics[r.id] = (r.topic, schemas.get(r.schema_id, ""))
                if r.topic == mio.TOPIC_DEPTH and "depth_scale" in r.metadata:
                    self._depth_channel_scale = float(r.metadata["depth_scale"])
                if r.topic in (mio.TOPIC_COLOR_JPEG, mio.TOPIC_COLOR_RAW):
                    self._has_color_channel = True
            elif isinstance(r, Metadata):
                self.metadata[r.name] = dict(r.metadata)
            elif isinstance(r, Message):
                topic, _ = self._topics.get(r.channel_id, ("", ""))
                if topic == mio.TOPIC_DEPTH:
                    if r.sequence not in frames:
                        order.append(r.sequence)
                    frames[r.sequence] = [r.sequence, r.publish_time, r.log_time]
                elif topic == mio.TOPIC_DEPTH_CALIB and self._calib is None:
                    m = pb["foxglove.CameraCalibration"]()
                    m.ParseFromString(r.data)
                    self._calib = mio.intrinsics_from_calibration(m)
                elif topic == mio.TOPIC_GT:
                    m = pb["foxglove.FrameTransform"]()
                    m.ParseFromString(r.data)
                    T = np.eye(4)
                    T[:3, :3] = mio._quat_to_rot(m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w)
                    T[:3, 3] = (m.translation.x, m.translation.y, m.translation.z)
                    gt.append((mio._get_ts(m), T))
        if not self._topics and self.walk.messages == 0:
            raise RecordingError(f"{self.path}: no readable data ({self.walk.describe()})")
        self._frames = [tuple(frames[s]) for s in order]
        if not self._frames:
            raise RecordingError(f"{self.path}: the recording holds no complete depth frame ({self.walk.describe()})")
        self._gt = None
        if gt:
            gt.sort(key=lambda x: x[0])
            self._gt = (np.array([t for t, _ in gt], dtype=np.int64), np.stack([T for _, T in gt]))

    def _calib_size(self) -> tuple[int, int] | None:
        return None if self._calib is None else (self._calib.width, self._calib.height)

    # -- interface ---------------------------------------------------------------------------------
    @property
    def device_metadata(self) -> SourceMetadata | None:
        d = self.metadata.get("device")
        return None if d is None else SourceMetadata.from_strings(d)

    @property
    def config_yaml(self) -> str | None:
        return self.metadata.get("config", {}).get("yaml")

    @property
    def frames_total(self) -> int:
        """Complete frames in the file (before stride / max_frames)."""
        return len(self._frames)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([int(f[1]) / 1_000_000_000 for f in self._kept], dtype=np.float64)

    def __len__(self) -> int:
        return len(self._kept)

    def __repr__(self) -> str:
        return (f"McapDataset({self.name!r}, frames={len(self)}, depth_scale={self.depth_scale:g}, "
                f"intrinsics={self.intrinsics})")

    def groundtruth(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._gt is None:
            return None
        return _ns_to_s(self._gt[0]), self._gt[1].copy()

    def _decode(self, seq: int, parts: dict[str, Any]) -> RGBDFrame:
        pb = mio._pb()
        dm = pb["foxglove.RawImage"]()
        dm.ParseFromString(parts["depth"].data)
        if dm.encoding in ("16UC1", "mono16"):
            raw = np.frombuffer(dm.data, dtype="<u2").reshape(dm.height, dm.step // 2)[:, : dm.width]
            depth = depth_to_metres(raw, self.depth_scale)
        elif dm.encoding == "32FC1":
            d = np.frombuffer(dm.data, dtype="<f4").reshape(dm.height, dm.step // 4)[:, : dm.width]
            depth = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float32)
            depth[depth < 0] = 0.0
        else:
            raise RecordingError(f"depth encoding {dm.encoding!r} is not supported (expected 16UC1 or 32FC1)")
        color = None
        c = parts.get("color")
        if c is not None:
            topic = self._topics[c.channel_id][0]
            if topic == mio.TOPIC_COLOR_JPEG:
                cm = pb["foxglove.CompressedImage"]()
                cm.ParseFromString(c.data)
                bgr = cv2.imdecode(np.frombuffer(cm.data, np.uint8), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise RecordingError(f"frame {seq}: colour image could not be decoded")
                color = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            else:
                cm = pb["foxglove.RawImage"]()
                cm.ParseFromString(c.data)
                arr = np.frombuffer(cm.data, np.uint8).reshape(cm.height, cm.step)[:, : 3 * cm.width]
                color = arr.reshape(cm.height, cm.width, 3).copy()
                if cm.encoding == "bgr8":
                    color = color[..., ::-1].copy()
            if color.shape[:2] != depth.shape:
                color = None
        intr = self.intrinsics
        if (depth.shape[1], depth.shape[0]) != (intr.width, intr.height):
            raise RecordingError(f"frame {seq}: depth is {depth.shape[1]}x{depth.shape[0]}, intrinsics are for "
                                 f"{intr.width}x{intr.height}")
        dev = int(parts["depth"].publish_time)
        host = int(parts["depth"].log_time)
        f = make_frame(seq, depth, color, intr, device_ts_ns=dev, host_ts_ns=host, source=str(self.path))
        if parts.get("imu"):
            f.meta["imu"] = [mio.imu_sample_from_message(m) for m in parts["imu"]]
            R = self.imu_R_cam_imu
            if R is not None:
                f.meta["imu_R_cam_imu"] = R
        return f

    @property
    def imu_R_cam_imu(self) -> np.ndarray | None:
        """IMU-to-camera rotation recorded with the device metadata (``extra['imu_R_cam_imu']``), or None."""
        dev = self.device_metadata
        R = dev.extra.get("imu_R_cam_imu") if dev is not None else None
        return None if R is None else np.asarray(R, dtype=np.float64).reshape(3, 3)

    def _iter_parts(self) -> Iterator[tuple[int, dict[str, Any]]]:
        from mcap.records import Channel, Message, Schema

        wanted = set(self.indices)
        last = max(wanted) if wanted else -1
        cur: int | None = None
        parts: dict[str, Any] = {}
        topics = dict(self._topics)
        for r in mio.walk_records(self.path, mio.WalkReport(str(self.path), 0)):
            if isinstance(r, Channel):
                topics[r.id] = (r.topic, "")
                continue
            if isinstance(r, Schema) or not isinstance(r, Message):
                continue
            topic = topics.get(r.channel_id, ("", ""))[0]
            if topic == mio.TOPIC_DEPTH:
                carry: list = []
                if cur is not None and "depth" in parts and cur in wanted:
                    yield cur, parts
                elif parts.get("imu"):
                    carry = parts["imu"]  # IMU of a skipped frame (stride, drop) belongs to the next kept one
                if cur is not None and cur == last:
                    return
                cur, parts = r.sequence, {"depth": r}
                if carry:
                    parts["imu"] = carry
            elif topic in (mio.TOPIC_COLOR_JPEG, mio.TOPIC_COLOR_RAW) and r.sequence == cur:
                parts["color"] = r
            elif topic == mio.TOPIC_IMU:
                parts.setdefault("imu", []).append(json.loads(r.data))
        if cur is not None and "depth" in parts and cur in wanted:
            yield cur, parts

    def __iter__(self) -> Iterator[RGBDFrame]:
        self.skipped = []
        for seq, parts in self._iter_parts():
            try:
                yield self._decode(seq, parts)
            except RecordingError as e:
                log.warning("%s: skipping frame %d: %s", self.name, seq, e)
                self.skipped.append((seq, str(e)))

    def iter_frames(self, prefetch: int = 4) -> Iterator[RGBDFrame]:
        """The same frames as ``iter(self)``, decoded ``prefetch`` ahead in a background thread."""
        if isinstance(prefetch, bool) or not isinstance(prefetch, int) or prefetch < 1:
            raise DatasetError(f"prefetch must be an integer >= 1, got {prefetch!r}")
        return prefetch_items(iter(self), prefetch, f"profusion-mcap-{self.name}", RecordingError)


def _ns_to_s(t: np.ndarray) -> np.ndarray:
    return np.array([int(v) / 1_000_000_000 for v in t], dtype=np.float64)


def open_recording(path: str | Path, **kw: Any) -> Any:
    """Open an MCAP recording (also a ``.partial`` left by a crash) or a ROS 2 bag folder as a dataset."""
    from profusion_live.capture.rosbag import RosbagDataset, is_rosbag

    if is_rosbag(path):
        return RosbagDataset(path, **kw)
    return McapDataset(path, **kw)


def is_recording(path: str | Path) -> bool:
    p = Path(path)
    if not p.is_file():
        return False
    with open(p, "rb") as f:
        return f.read(8) == mio.MAGIC


# ------------------------------------------------------------------------------------ as a source
class DatasetSource(RGBDSource):
    """Any dataset (folder or recording) as an :class:`RGBDSource`.

    ``realtime``: deliver frames at the pace of their timestamps (divided by ``speed``), or at
    ``fps`` when given; ``loop``: start again at the end (indices and timestamps keep increasing).
    Frames get ``device_ts_ns`` from the dataset's timestamp (µs precision, so the seconds round-trip
    exactly) and ``host_ts_ns`` = ``device_ts_ns`` unless ``host_clock`` (then the arrival time).
    Data without timestamps (frame indices, e.g. 7-Scenes) runs on a synthetic clock at the declared fps
    (the recording's, else 30): ``meta["stamp_ns"]`` = index / fps, which also paces ``realtime`` replays;
    ``frame.timestamp`` stays the index, the time base of such data's ground truth.
    """

    def __init__(self, path_or_ds: str | Path | Any, *, realtime: bool = False, speed: float = 1.0,
                 fps: float | None = None, loop: bool = False, host_clock: bool = False, **open_kw: Any) -> None:
        super().__init__()
        self._arg = path_or_ds
        self._open_kw = open_kw
        self.realtime = realtime or fps is not None
        self.speed = float(speed)
        self._fps_req = fps
        self.loop = loop
        self.host_clock = host_clock
        self.ds: Any = None
        self._it: Iterator[RGBDFrame] | None = None
        self._count = 0
        self._lap = 0
        self.first_lap_last_index: int | None = None
        """With ``loop``: index of the last frame of the first lap, once a second lap has begun (else None)."""
        self._lap_offset_ns = 0
        self._lap_index_offset = 0
        self._t0_wall: float | None = None
        self._t0_data: int | None = None
        self._last_ns = 0
        self._max_index = -1
        self._period_ns = round(1e9 / 30.0)
        self._synthetic = False

    def _open(self) -> SourceMetadata:
        a = self._arg
        if isinstance(a, (str, Path)):
            p = Path(a)
            from profusion_live.capture.rosbag import RosbagDataset, is_rosbag

            if is_recording(p):
                self.ds = McapDataset(p, **self._open_kw)
                backend = "replay-mcap"
            elif is_rosbag(p):
                self.ds = RosbagDataset(p, **self._open_kw)
                backend = "replay-rosbag2"
            else:
                from profusion_live.datasets import open_dataset

                self.ds = open_dataset(p, **self._open_kw)
                backend = "replay-folder"
        else:
            self.ds = a
            backend = "replay-mcap" if isinstance(a, McapDataset) else "replay-folder"
        ds = self.ds
        if len(ds) == 0:
            raise DatasetError(f"{ds.name}: no frames to replay")
        ts = np.asarray(getattr(ds, "timestamps", []), dtype=np.float64)
        dev = getattr(ds, "device_metadata", None)
        fps = self._fps_req
        if fps is None:
            fps = 30.0
            if ds.has_timestamps and ts.size > 1 and np.all(np.diff(ts) > 0):
                fps = float(1.0 / np.median(np.diff(ts)))
            elif not ds.has_timestamps and dev is not None and dev.fps and np.isfinite(dev.fps) and dev.fps > 0:
                fps = float(dev.fps)  # the recording's declared rate (30 unless the camera said otherwise)
        self._period_ns = round(1e9 / fps)
        # data without timestamps (frame indices): a synthetic clock at that rate paces replays and stamps
        # the viewer's messages (frame.meta["stamp_ns"]); frame.timestamp stays the index (the ground truth's)
        self._synthetic = not ds.has_timestamps
        base = dict(model=ds.layout, serial=str(getattr(ds, "path", ds.name)))
        if dev is not None:
            base = dict(model=dev.model, serial=dev.serial, firmware=dev.firmware)
        return SourceMetadata(backend=backend, depth_intrinsics=ds.intrinsics, color_intrinsics=ds.intrinsics,
                              T_color_depth=np.eye(4), registered=True, depth_scale=float(ds.depth_scale), fps=fps,
                              has_imu=bool(dev.has_imu) if dev is not None else False,
                              extra={"dataset": ds.name, "layout": ds.layout, "frames": len(ds),
                                     "has_timestamps": bool(ds.has_timestamps)}, **base)

    supports_reopen = False  # a replay is not a device: a gap in it is the data's

    def groundtruth(self) -> tuple[np.ndarray, np.ndarray] | None:
        self.open()
        return self.ds.groundtruth()

    @property
    def skipped(self) -> list[tuple[int, str]]:
        """The dataset's unreadable frames (``(index, reason)``) met so far."""
        return list(self.ds.skipped) if self.ds is not None else []

    def describe(self) -> str:
        """The path replayed (or the dataset given)."""
        return str(self._arg)

    def _start(self) -> None:
        self.end_of_stream = False
        self._it = iter(self.ds.iter_frames(prefetch=4))

    def _next_raw(self) -> RGBDFrame | None:
        assert self._it is not None
        try:
            return next(self._it)
        except StopIteration:
            if not self.loop:
                self.end_of_stream = True
                return None
            self._lap += 1
            if self._lap == 1:
                self.first_lap_last_index = self._max_index
            self._lap_offset_ns = self._last_ns + self._period_ns
            self._lap_index_offset = self._max_index + 1
            self._it = iter(self.ds.iter_frames(prefetch=4))
            self._first_of_lap = True
            try:
                return next(self._it)
            except StopIteration:
                self.end_of_stream = True
                return None

    def _read(self, timeout: float) -> RGBDFrame | None:
        if self.end_of_stream:
            return None
        f = self._next_raw()
        if f is None:
            return None
        t_ns = round(f.timestamp * 1e6) * 1000
        if self._lap:
            if getattr(self, "_first_of_lap", False):
                self._lap_base_ns = t_ns
                self._first_of_lap = False
            t_ns = self._lap_offset_ns + (t_ns - self._lap_base_ns)
        index = f.index + self._lap_index_offset
        clock_ns = index * self._period_ns if self._synthetic else t_ns
        if self.realtime:
            if self._t0_wall is None:
                self._t0_wall, self._t0_data = time.monotonic(), clock_ns
            if self._fps_req is not None:
                due = self._t0_wall + self._count / self._fps_req
            else:
                due = self._t0_wall + (clock_ns - (self._t0_data or 0)) / 1e9 / self.speed
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
        self._count += 1
        self._last_ns = t_ns
        self._max_index = max(self._max_index, index)
        host = now_ns() if self.host_clock else t_ns
        meta = {k: v for k, v in f.meta.items() if k not in ("device_ts_ns", "host_ts_ns", "seq", "stamp_ns")}
        if self._synthetic:
            meta["stamp_ns"] = clock_ns
        out = make_frame(index, f.depth, f.color, f.intrinsics, device_ts_ns=t_ns, host_ts_ns=host, **meta)
        if f.T_world_cam_gt is not None:
            out = RGBDFrame(out.index, out.timestamp, out.depth, out.color, out.intrinsics,
                            f.T_world_cam_gt, out.meta)
        return out

    def _stop(self) -> None:
        it = self._it
        self._it = None
        close = getattr(it, "close", None)
        if close is not None:
            close()
