"""MCAP recordings with Foxglove schemas: writing frames, walking (possibly truncated) files, recovery.

Layout of a profusion recording (every topic opens in Foxglove):

==============================  ===========================  ========================================
topic                           schema                       contents
==============================  ===========================  ========================================
``/camera/color/compressed``    ``foxglove.CompressedImage``  JPEG colour (``--color jpeg``, default)
``/camera/color/image_raw``     ``foxglove.RawImage``         ``rgb8`` colour (``--color raw``)
``/camera/depth/image``         ``foxglove.RawImage``         depth as ROS REP 118: ``16UC1`` millimetres
                                                             (default) or ``32FC1`` metres
                                                             (``depth_format="float"``, lossless for any
                                                             source); ``depth_scale`` in the channel
                                                             metadata (1000; older files: the dataset's)
``/camera/color/calibration``   ``foxglove.CameraCalibration``
``/camera/depth/calibration``   ``foxglove.CameraCalibration``
``/imu``                        JSON                         ``{"t_ns", "kind", "x", "y", "z", "frame"}``
                                                             (one message per gyro / accel reading of an
                                                             :class:`~profusion_live.frame.ImuSample`)
``/tf``                         ``foxglove.FrameTransform``   the frame tree: ``world`` -> ``camera_color``
                                                             (tracked pose, ground truth in converted
                                                             datasets, identity when neither) and
                                                             ``camera_color`` -> ``camera_depth``
``/groundtruth``                ``foxglove.FrameTransform``   ``world`` -> ``camera_color_gt`` poses
==============================  ===========================  ========================================

Every ``frame_id`` an image or calibration uses is reachable from ``world`` through ``/tf``, so
Foxglove's 3D panel places the camera. Colour and depth messages carry their own capture times.

The messages of one frame share the MCAP ``sequence`` (the frame index). Message ``timestamp``
fields and ``publish_time`` hold the device time, ``log_time`` the host time of arrival.
Metadata records: ``device`` (:class:`SourceMetadata`), ``profusion`` (format details),
``config`` (the resolved config as YAML), and ``recording_stats`` at a clean stop.

Reading never relies on the footer: :func:`walk_records` streams every complete chunk, skips chunks
that fail their CRC or decompression, and reports how many bytes at the end could not be read.
"""
from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np

from profusion_live.capture.source import SourceMetadata
from profusion_live.errors import RecordingError
from profusion_live.frame import ImuSample, Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

FORMAT_VERSION = "1"
TOPIC_COLOR_JPEG = "/camera/color/compressed"
TOPIC_COLOR_RAW = "/camera/color/image_raw"
TOPIC_DEPTH = "/camera/depth/image"
TOPIC_COLOR_CALIB = "/camera/color/calibration"
TOPIC_DEPTH_CALIB = "/camera/depth/calibration"
TOPIC_IMU = "/imu"
TOPIC_GT = "/groundtruth"
TOPIC_TF = "/tf"
FRAME_WORLD = "world"
FRAME_COLOR = "camera_color"
FRAME_DEPTH = "camera_depth"
FRAME_COLOR_GT = "camera_color_gt"
DEPTH_FORMATS = ("mm", "float")  # REP 118: 16UC1 millimetres, 32FC1 metres
MAGIC = b"\x89MCAP0\r\n"

IMU_JSON_SCHEMA = json.dumps({
    "type": "object", "title": "profusion.ImuSample",
    "properties": {"t_ns": {"type": "integer"}, "kind": {"type": "string", "enum": ["accel", "gyro"]},
                   "x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"},
                   "frame": {"type": "string", "enum": ["imu", "camera"]}},
}).encode()


def imu_messages(sample: ImuSample) -> list[dict[str, Any]]:
    """The ``/imu`` JSON messages of one sample: one per reading it holds (gyro rad/s, accel m/s^2)."""
    out = []
    for kind, v in (("gyro", sample.gyro), ("accel", sample.accel)):
        if v is not None:
            out.append({"t_ns": int(sample.t_ns), "kind": kind, "x": float(v[0]), "y": float(v[1]),
                        "z": float(v[2]), "frame": sample.frame})
    return out


def imu_sample_from_message(d: dict[str, Any]) -> ImuSample:
    """An ``/imu`` JSON message back to an :class:`ImuSample` (recordings without ``frame``: IMU axes)."""
    kind = d.get("kind")
    if kind not in ("gyro", "accel"):
        raise RecordingError(f"IMU message of unknown kind {kind!r}")
    v = (float(d["x"]), float(d["y"]), float(d["z"]))
    return ImuSample(int(d["t_ns"]), gyro=v if kind == "gyro" else None, accel=v if kind == "accel" else None,
                     frame=str(d.get("frame", "imu")))


def _pb():
    """The Foxglove protobuf message classes (imported lazily: recording is an optional feature)."""
    try:
        from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    except ImportError as e:  # pragma: no cover - depends on the install
        raise RecordingError(f"MCAP support needs `pip install mcap foxglove-schemas-protobuf` ({e})") from None
    return {"foxglove.RawImage": RawImage, "foxglove.CompressedImage": CompressedImage,
            "foxglove.CameraCalibration": CameraCalibration, "foxglove.FrameTransform": FrameTransform}


def _set_ts(msg: Any, t_ns: int) -> None:
    msg.timestamp.seconds = int(t_ns) // 1_000_000_000
    msg.timestamp.nanos = int(t_ns) % 1_000_000_000


def _get_ts(msg: Any) -> int:
    return int(msg.timestamp.seconds) * 1_000_000_000 + int(msg.timestamp.nanos)


def calibration_msg(intr: Intrinsics, frame_id: str, t_ns: int) -> Any:
    m = _pb()["foxglove.CameraCalibration"]()
    _set_ts(m, t_ns)
    m.frame_id = frame_id
    info = intr.camera_info()
    m.width, m.height, m.distortion_model = info["width"], info["height"], info["distortion_model"]
    for k in ("D", "K", "R", "P"):
        getattr(m, k).extend(info[k])
    return m


def intrinsics_from_calibration(m: Any) -> Intrinsics:
    K = list(m.K)
    if len(K) != 9:
        raise RecordingError(f"camera calibration has {len(K)} K entries, expected 9")
    d = tuple(float(x) for x in m.D)
    if not any(d):
        d = ()
    return Intrinsics(float(K[0]), float(K[4]), float(K[2]), float(K[5]), int(m.width), int(m.height), d)


def _rot_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    from profusion_live.geometry import rot_to_quat

    x, y, z, w = rot_to_quat(np.asarray(R, dtype=np.float64))
    return float(x), float(y), float(z), float(w)


def _quat_to_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
    from profusion_live.geometry import quat_to_rot

    return quat_to_rot(np.array([x, y, z, w], dtype=np.float64))


def transform_msg(parent: str, child: str, t_ns: int, T_parent_child: np.ndarray) -> Any:
    """``foxglove.FrameTransform`` placing ``child`` in ``parent`` (the 4x4 maps child to parent coordinates)."""
    m = _pb()["foxglove.FrameTransform"]()
    _set_ts(m, t_ns)
    m.parent_frame_id, m.child_frame_id = parent, child
    T = np.asarray(T_parent_child, dtype=np.float64)
    m.translation.x, m.translation.y, m.translation.z = (float(v) for v in T[:3, 3])
    m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = _rot_to_quat(T[:3, :3])
    return m


def transform_from_msg(m: Any) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_to_rot(m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w)
    T[:3, 3] = (m.translation.x, m.translation.y, m.translation.z)
    return T


def color_time_ns(frame: RGBDFrame, depth_ns: int) -> int:
    """The colour image's own capture time: ``color_ts_ns`` / ``timestamp_rgb`` in the frame's meta, else depth's."""
    if "color_ts_ns" in frame.meta:
        return int(frame.meta["color_ts_ns"])
    if "timestamp_rgb" in frame.meta:
        return round(float(frame.meta["timestamp_rgb"]) * 1e6) * 1000
    return depth_ns


def depth_to_raw(depth_m: np.ndarray, units_per_m: float) -> np.ndarray:
    """float metres -> uint16 raw units (0 stays 0; beyond 65534 units becomes 0 = invalid)."""
    r = np.rint(np.nan_to_num(depth_m, nan=0.0, posinf=0.0, neginf=0.0).astype(np.float64) * units_per_m)
    r[(r < 0) | (r > 65534)] = 0
    return r.astype(np.uint16)


class McapFrameWriter:
    """Writes frames, IMU samples and ground-truth poses to an MCAP file (one thread only).

    ``chunk_size`` 1-4 MiB keeps crash losses small; :meth:`flush` closes the open chunk and
    pushes it to the OS (call it about once a second); :meth:`close` writes the summary and footer.
    """

    def __init__(self, path: str | Path, meta: SourceMetadata, *, color: str = "jpeg", jpeg_quality: int = 90,
                 chunk_size: int = 2 * 2**20, compression: str = "zstd", config_yaml: str | None = None,
                 extra_metadata: dict[str, dict[str, str]] | None = None, gt: bool = False,
                 depth_format: str = "mm", poses: str = "static") -> None:
        """``depth_format``: ``"mm"`` (16UC1 millimetres, REP 118; a source with finer units is quantised to
        1 mm) or ``"float"`` (32FC1 metres, lossless). ``poses``: ``"static"`` places ``camera_color`` at the
        origin of ``world`` once (a plain recording, nothing tracked); ``"frames"``: the caller gives a pose per
        frame with :meth:`write_pose` (tracked poses, or the ground truth of a converted dataset)."""
        try:
            from mcap.writer import CompressionType, Writer
            from mcap_protobuf.schema import build_file_descriptor_set
        except ImportError as e:  # pragma: no cover
            raise RecordingError(f"MCAP support needs `pip install mcap mcap-protobuf-support` ({e})") from None
        if color not in ("jpeg", "raw", "none"):
            raise RecordingError(f"color encoding must be jpeg, raw or none, got {color!r}")
        if not (1 * 2**10 <= chunk_size <= 64 * 2**20):
            raise RecordingError(f"chunk size {chunk_size} out of range (1 KiB - 64 MiB)")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}.get(compression)
        if comp is None:
            raise RecordingError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if depth_format not in DEPTH_FORMATS:
            raise RecordingError(f"depth format must be mm (16UC1) or float (32FC1), got {depth_format!r}")
        if poses not in ("static", "frames"):
            raise RecordingError(f"poses must be static or frames, got {poses!r}")
        self.path = Path(path)
        self.meta = meta
        self.color = color if meta.has_color else "none"
        self.jpeg_quality = int(jpeg_quality)
        self.depth_format = depth_format
        self.depth_scale = 1000.0  # 16UC1 is millimetres (REP 118); 32FC1 is metres
        self.poses = poses
        self._tree_started = False
        self._f: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - the writer owns the file until close()
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp, enable_data_crcs=True)
        self._w.start(profile="", library="profusion_live")
        pb = _pb()
        sid = {}
        for name, cls in pb.items():
            sid[name] = self._w.register_schema(name, "protobuf", build_file_descriptor_set(cls).SerializeToString())
        self._pb = pb
        self._sid = sid
        ch: dict[str, int] = {}  # topic -> channel id
        self._ch = ch
        cframe = FRAME_COLOR
        dframe = FRAME_COLOR if meta.registered else FRAME_DEPTH
        self.depth_frame_id = dframe
        ch[TOPIC_DEPTH] = self._w.register_channel(TOPIC_DEPTH, "protobuf", sid["foxglove.RawImage"],
                                                   {"depth_scale": repr(self.depth_scale), "frame_id": dframe,
                                                    "encoding": "16UC1" if depth_format == "mm" else "32FC1"})
        ch[TOPIC_TF] = self._w.register_channel(TOPIC_TF, "protobuf", sid["foxglove.FrameTransform"])
        ch[TOPIC_DEPTH_CALIB] = self._w.register_channel(TOPIC_DEPTH_CALIB, "protobuf",
                                                         sid["foxglove.CameraCalibration"])
        if self.color == "jpeg":
            ch["color"] = self._w.register_channel(TOPIC_COLOR_JPEG, "protobuf", sid["foxglove.CompressedImage"])
        elif self.color == "raw":
            ch["color"] = self._w.register_channel(TOPIC_COLOR_RAW, "protobuf", sid["foxglove.RawImage"])
        if self.color != "none":
            ch[TOPIC_COLOR_CALIB] = self._w.register_channel(TOPIC_COLOR_CALIB, "protobuf",
                                                             sid["foxglove.CameraCalibration"])
        if meta.has_imu:
            imu_sid = self._w.register_schema("profusion.ImuSample", "jsonschema", IMU_JSON_SCHEMA)
            ch[TOPIC_IMU] = self._w.register_channel(TOPIC_IMU, "json", imu_sid)
        if gt:
            ch[TOPIC_GT] = self._w.register_channel(TOPIC_GT, "protobuf", sid["foxglove.FrameTransform"])
        self._cframe = cframe
        self._w.add_metadata("profusion", {"format_version": FORMAT_VERSION, "color": self.color,
                                           "jpeg_quality": str(self.jpeg_quality),
                                           "depth_scale": repr(self.depth_scale), "depth_format": depth_format,
                                           "source_depth_scale": repr(float(meta.depth_scale)),
                                           "chunk_size": str(chunk_size), "compression": compression})
        self._w.add_metadata("device", meta.to_strings())
        if config_yaml is None:  # the defaults, so that every recording says what it was made with
            import yaml

            from profusion_live.config import load_config

            config_yaml = yaml.safe_dump(load_config().to_dict(), sort_keys=False)
        self._w.add_metadata("config", {"yaml": config_yaml})
        for name, d in (extra_metadata or {}).items():
            self._w.add_metadata(name, {str(k): str(v) for k, v in d.items()})
        self.frames = 0
        self.bytes_images = 0
        self._closed = False

    def write_frame(self, frame: RGBDFrame) -> None:
        dev = int(frame.meta.get("device_ts_ns", round(frame.timestamp * 1e9)))
        host = int(frame.meta.get("host_ts_ns", dev))
        seq = int(frame.index) & 0xFFFFFFFF
        pb = self._pb
        if not self._tree_started:
            self._start_tree(dev)
        dm = pb["foxglove.RawImage"]()
        _set_ts(dm, dev)
        dm.frame_id = self.depth_frame_id
        h, w = frame.depth.shape
        if self.depth_format == "mm":
            dm.width, dm.height, dm.encoding, dm.step = w, h, "16UC1", 2 * w
            dm.data = depth_to_raw(frame.depth, self.depth_scale).astype("<u2").tobytes()
        else:
            d = np.nan_to_num(np.asarray(frame.depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            dm.width, dm.height, dm.encoding, dm.step = w, h, "32FC1", 4 * w
            dm.data = np.maximum(d, 0.0).astype("<f4").tobytes()
        self._add(TOPIC_DEPTH, dm, host, dev, seq)
        self._add(TOPIC_DEPTH_CALIB, calibration_msg(frame.intrinsics, self.depth_frame_id, dev), host, dev, seq)
        if self.color != "none" and frame.color is not None:
            c = np.ascontiguousarray(frame.color)
            if self.color == "jpeg":
                ok, buf = cv2.imencode(".jpg", cv2.cvtColor(c, cv2.COLOR_RGB2BGR),
                                       [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
                if not ok:  # pragma: no cover
                    raise RecordingError("JPEG encoding failed")
                cm = pb["foxglove.CompressedImage"]()
                cm.format = "jpeg"
                cm.data = buf.tobytes()
            else:
                cm = pb["foxglove.RawImage"]()
                cm.width, cm.height, cm.encoding, cm.step = c.shape[1], c.shape[0], "rgb8", 3 * c.shape[1]
                cm.data = c.tobytes()
            t_color = color_time_ns(frame, dev)
            _set_ts(cm, t_color)
            cm.frame_id = self._cframe
            self._add("color", cm, host, t_color, seq)
            cintr = frame.intrinsics
            if not self.meta.registered and self.meta.color_intrinsics is not None:
                cintr = self.meta.color_intrinsics
            self._add(TOPIC_COLOR_CALIB, calibration_msg(cintr, self._cframe, t_color), host, t_color, seq)
        if frame.T_world_cam_gt is not None:
            self.write_groundtruth(dev, frame.T_world_cam_gt)
        imu = frame.meta.get("imu")
        if imu and TOPIC_IMU in self._ch:
            for s in imu:
                self.write_imu(s, host)
        self.frames += 1

    def write_imu(self, sample: ImuSample, host_ns: int | None = None) -> None:
        if not isinstance(sample, ImuSample):
            raise RecordingError(f"IMU samples must be profusion_live.frame.ImuSample, got {type(sample).__name__}")
        t = int(sample.t_ns)
        for m in imu_messages(sample):
            self._w.add_message(self._ch[TOPIC_IMU], log_time=int(host_ns if host_ns is not None else t),
                                data=json.dumps(m).encode(), publish_time=t)

    def _start_tree(self, t_ns: int) -> None:
        """The static part of the frame tree, at the first frame's time: ``camera_color`` -> ``camera_depth``
        (the extrinsic; identity when registered) and, for a plain recording, ``world`` -> ``camera_color``."""
        self._tree_started = True
        T_cd = np.eye(4) if self.meta.registered or self.meta.T_color_depth is None else self.meta.T_color_depth
        self._tf(FRAME_COLOR, FRAME_DEPTH, t_ns, T_cd)
        if self.poses == "static":
            self._tf(FRAME_WORLD, FRAME_COLOR, t_ns, np.eye(4))

    def _tf(self, parent: str, child: str, t_ns: int, T: np.ndarray) -> None:
        m = transform_msg(parent, child, t_ns, T)
        self._w.add_message(self._ch[TOPIC_TF], log_time=int(t_ns), data=m.SerializeToString(), publish_time=int(t_ns))

    def write_pose(self, t_ns: int, T_world_cam: np.ndarray) -> None:
        """``world`` -> ``camera_color`` at ``t_ns`` (a tracked pose, or a converted dataset's ground truth)."""
        if not self._tree_started:
            self._start_tree(int(t_ns))
        self._tf(FRAME_WORLD, FRAME_COLOR, int(t_ns), T_world_cam)

    def write_groundtruth(self, t_ns: int, T_world_cam: np.ndarray) -> None:
        """A ground-truth pose on ``/groundtruth``: ``world`` -> ``camera_color_gt``."""
        if TOPIC_GT not in self._ch:  # registered on first use (a Channel record may come mid-file)
            self._ch[TOPIC_GT] = self._w.register_channel(TOPIC_GT, "protobuf", self._sid["foxglove.FrameTransform"])
        m = transform_msg(FRAME_WORLD, FRAME_COLOR_GT, int(t_ns), T_world_cam)
        self._w.add_message(self._ch[TOPIC_GT], log_time=int(t_ns), data=m.SerializeToString(), publish_time=int(t_ns))

    def _add(self, key: str, msg: Any, log_ns: int, pub_ns: int, seq: int) -> None:
        data = msg.SerializeToString()
        if key in (TOPIC_DEPTH, "color"):
            self.bytes_images += len(data)
        self._w.add_message(self._ch[key], log_time=int(log_ns), data=data, publish_time=int(pub_ns), sequence=seq)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def flush(self) -> None:
        """Close the open chunk and hand everything to the OS (survives a killed process)."""
        self._w.flush()
        self._f.flush()

    def close(self, fsync: bool = True) -> None:
        if self._closed:
            return
        self._closed = True
        self._w.finish()
        self._f.flush()
        if fsync:
            os.fsync(self._f.fileno())
        self._f.close()


# ------------------------------------------------------------------------------------- reading
@dataclass
class WalkReport:
    """What :func:`walk_records` found: footer present, chunks read / bad, bytes at the end lost."""

    path: str
    file_size: int
    complete: bool = False
    chunks: int = 0
    bad_chunks: list[tuple[int, str]] = field(default_factory=list)
    good_end: int = 0
    stop_reason: str | None = None
    messages: int = 0

    @property
    def lost_bytes(self) -> int:
        return 0 if self.complete else max(0, self.file_size - self.good_end)

    def describe(self) -> str:
        parts = []
        if not self.complete:
            pct = 100.0 * self.lost_bytes / max(1, self.file_size)
            parts.append(f"no footer (truncated recording): {self.lost_bytes} bytes ({pct:.1f}% of the file) after "
                         f"the last complete record could not be read")
        if self.bad_chunks:
            parts.append(f"{len(self.bad_chunks)} of {self.chunks + len(self.bad_chunks)} chunks corrupt and skipped "
                         f"(first at byte {self.bad_chunks[0][0]}: {self.bad_chunks[0][1]})")
        return "; ".join(parts) if parts else "complete"


def has_footer(path: str | Path) -> bool:
    p = Path(path)
    size = p.stat().st_size
    if size < 16:
        return False
    with open(p, "rb") as f:
        f.seek(size - 8)
        return f.read(8) == MAGIC


def walk_records(path: str | Path, report: WalkReport | None = None) -> Iterator[Any]:
    """Yield Schema, Channel, Message and Metadata records of every readable chunk, in file order.

    Works on files without footer (crashed recordings) and skips chunks whose CRC or compression is
    broken. ``report`` (filled while iterating) tells what was lost. Raises RecordingError only when
    the file is not MCAP at all.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, Chunk, Footer, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader, breakup_chunk

    p = Path(path)
    if not p.is_file():
        raise RecordingError(f"recording {p} does not exist")
    size = p.stat().st_size
    rep = report if report is not None else WalkReport(str(p), size)
    rep.file_size = size
    with open(p, "rb") as f:
        head = f.read(8)
        if head != MAGIC:
            raise RecordingError(f"{p} is not an MCAP file (magic {head!r})")
        f.seek(0)
        reader = StreamReader(f, skip_magic=False, emit_chunks=True, validate_crcs=False, record_size_limit=size)
        it = reader.records
        rep.good_end = 8
        while True:
            start = f.tell()
            try:
                rec = next(it)
            except StopIteration:
                break
            except (McapError, EOFError, ValueError, OSError, MemoryError, Exception) as e:  # noqa: BLE001
                rep.stop_reason = f"{type(e).__name__}: {e}"
                break
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as e:  # noqa: BLE001 - any decode failure means this chunk is lost
                    rep.bad_chunks.append((start, f"{type(e).__name__}: {e}"))
                    rep.good_end = f.tell()
                    continue
                rep.chunks += 1
                rep.good_end = f.tell()
                for r in inner:
                    if isinstance(r, Message):
                        rep.messages += 1
                    yield r
                continue
            rep.good_end = f.tell()
            if isinstance(rec, Footer):
                rep.complete = True
                break
            if isinstance(rec, Message):
                rep.messages += 1
                yield rec
            elif isinstance(rec, (Schema, Channel, Metadata)):
                yield rec


# ------------------------------------------------------------------ recordings are never replaced
def check_new_recording(path: str | Path, *, force: bool = False, partial: bool = True) -> None:
    """Refuse (RecordingError, one line) to write a recording over an existing one unless ``force``.

    With ``partial``, an existing ``PATH.partial`` (the crash data of an earlier recording) also refuses.
    """
    path = Path(path)
    if path.is_dir():
        raise RecordingError(f"{path} is a folder; give the recording's file name (e.g. {path / 'session.mcap'})")
    if force:
        return
    if path.exists():
        raise RecordingError(f"{path} exists and recordings are never replaced; choose another name "
                             f"or pass --force to overwrite it")
    part = path.with_name(path.name + ".partial")
    if partial and part.exists():
        raise RecordingError(f"{part} exists (an unfinished recording); salvage it with `profusion recover {part}` "
                             f"or move it away (--force overwrites it)")


def publish_recording(tmp: str | Path, dst: str | Path, *, force: bool = False) -> None:
    """Move a finished ``tmp`` to ``dst``; without ``force`` never over an existing file (then ``tmp`` is kept)."""
    tmp, dst = Path(tmp), Path(dst)
    if force:
        os.replace(tmp, dst)
        return
    try:
        os.link(tmp, dst)  # fails if dst appeared meanwhile: no check-then-replace race
    except FileExistsError:
        raise RecordingError(f"{dst} appeared while recording and is not replaced; the recording is kept "
                             f"as {tmp}") from None
    except OSError:  # a filesystem without hard links
        if dst.exists():
            raise RecordingError(f"{dst} appeared while recording and is not replaced; the recording is kept "
                                 f"as {tmp}") from None
        os.rename(tmp, dst)
        return
    os.unlink(tmp)


def recover(src: str | Path, dst: str | Path | None = None, *, chunk_size: int = 2 * 2**20,
            force: bool = False) -> dict[str, Any]:
    """Salvage every complete chunk of ``src`` (e.g. a ``.partial`` left by a crash) into a clean file.

    ``dst`` defaults to ``src`` without ``.partial`` (or ``<stem>.recovered.mcap``). Returns a summary
    (messages, frames, bytes lost, corrupt chunks). The output is written to a temporary name first;
    an existing ``dst`` is never replaced unless ``force``, and when nothing could be salvaged no file is
    left (``output`` is then None).
    """
    from mcap.records import Channel, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    src = Path(src)
    if dst is None:
        name = src.name
        if name.endswith(".partial"):
            dst = src.with_name(name[: -len(".partial")])
        else:
            dst = src.with_name(src.stem + ".recovered" + (src.suffix or ".mcap"))
    dst = Path(dst)
    if dst.resolve() == src.resolve():
        raise RecordingError(f"recover: output {dst} would overwrite the input")
    if not src.is_file():
        raise RecordingError(f"recover: {src} is not a file")
    check_new_recording(dst, force=force, partial=False)
    rep = WalkReport(str(src), src.stat().st_size if src.exists() else 0)
    tmp = dst.with_name(dst.name + ".tmp")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    frames = 0
    depth_channels: set[int] = set()
    with open(tmp, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="profusion_live recover")
        try:
            for r in walk_records(src, rep):
                if isinstance(r, Schema):
                    if r.id not in schemas:
                        schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    if r.id not in channels:
                        if r.schema_id != 0 and r.schema_id not in schemas:
                            pending_channels[r.id] = r
                            continue
                        channels[r.id] = w.register_channel(r.topic, r.message_encoding,
                                                            schemas.get(r.schema_id, 0), dict(r.metadata))
                        if r.topic == TOPIC_DEPTH:
                            depth_channels.add(r.id)
                elif isinstance(r, Message):
                    if r.channel_id not in channels and r.channel_id in pending_channels:
                        c = pending_channels.pop(r.channel_id)
                        if c.schema_id in schemas:
                            channels[c.id] = w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id],
                                                                dict(c.metadata))
                            if c.topic == TOPIC_DEPTH:
                                depth_channels.add(c.id)
                    if r.channel_id not in channels:
                        continue
                    w.add_message(channels[r.channel_id], log_time=r.log_time, data=r.data,
                                  publish_time=r.publish_time, sequence=r.sequence)
                    if r.channel_id in depth_channels:
                        frames += 1
                elif isinstance(r, Metadata):
                    w.add_metadata(r.name, dict(r.metadata))
            w.add_metadata("recovery", {"source": str(src), "lost_bytes": str(rep.lost_bytes),
                                        "bad_chunks": str(len(rep.bad_chunks)), "had_footer": str(rep.complete)})
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        except BaseException:
            f.close()
            tmp.unlink(missing_ok=True)
            raise
    if frames == 0 and rep.messages == 0:
        tmp.unlink(missing_ok=True)
        out: str | None = None
    else:
        publish_recording(tmp, dst, force=force)
        out = str(dst)
    return {"input": str(src), "output": out, "messages": rep.messages, "frames": frames,
            "chunks": rep.chunks, "bad_chunks": len(rep.bad_chunks), "lost_bytes": rep.lost_bytes,
            "had_footer": rep.complete, "note": rep.describe()}
