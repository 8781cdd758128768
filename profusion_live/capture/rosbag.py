"""ROS 2 bags (rosbag2: MCAP or sqlite3 storage, CDR) in and out, through the ``rosbags`` library.

Reading: :class:`RosbagDataset` is a rosbag2 read as a dataset, with the interface of
:class:`~profusion_live.capture.replay.McapDataset` (``profusion replay BAG``, ``--camera replay:BAG``).
It takes ``sensor_msgs/Image`` (16UC1 millimetres and 32FC1 metres depth, as ROS REP 118; rgb8 / bgr8 /
mono8 colour), ``sensor_msgs/CompressedImage`` colour, ``sensor_msgs/CameraInfo`` and ``tf2_msgs/TFMessage``
(ground truth: transforms to a child frame ending in ``_gt``). The topics of OrbbecSDK_ROS2 and realsense-ros
are recognised on their own (aligned depth preferred); ``topics={"depth": ..., "color": ..., "info": ...}``
(``--topics depth=/a,color=/b,info=/c``) overrides.

Writing: the messages for :func:`profusion_live.capture.convert.convert_to_ros2`, which writes a dataset
folder as a rosbag2 (MCAP storage) with OrbbecSDK_ROS2-style topics: images, camera_info, ``/tf_static``
(``camera_color`` -> ``camera_depth``), ``/tf`` (``world`` -> ``camera_color``, the ground truth) and
``/groundtruth`` (``world`` -> ``camera_color_gt``).
"""
from __future__ import annotations

import contextlib
import logging
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from profusion_live.capture.source import SourceMetadata, depth_to_metres, make_frame
from profusion_live.errors import RecordingError
from profusion_live.frame import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
IMU = "sensor_msgs/msg/Imu"
DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
MAX_COLOR_GAP_NS = 20_000_000  # colour within 20 ms of the depth image (TUM's association window)

#: depth topics in order of preference: registered (aligned to colour) first
DEPTH_TOPIC_HINTS = ("aligned_depth_to_color/image_raw", "depth_registered/image_raw", "depth/image_raw",
                     "depth/image_rect_raw", "depth/image")
COLOR_TOPIC_HINTS = ("color/image_raw", "color/image_rect_color", "rgb/image_raw", "color/image_raw/compressed")


def _rosbags() -> Any:
    try:
        import rosbags  # noqa: F401
        from rosbags.typesys import Stores, get_typestore
    except ImportError as e:
        raise RecordingError(f"ROS 2 bags need the rosbags package (`pip install rosbags`): {e}") from None
    return get_typestore(Stores.ROS2_HUMBLE)


def is_rosbag(path: str | Path) -> bool:
    """A rosbag2 folder (``metadata.yaml`` beside ``.mcap`` / ``.db3`` files)."""
    p = Path(path)
    return p.is_dir() and (p / "metadata.yaml").is_file()


def parse_topics(spec: str | None) -> dict[str, str]:
    """``"depth=/a,color=/b,info=/c"`` -> dict; RecordingError on an unknown key or a malformed item."""
    out: dict[str, str] = {}
    for item in (spec or "").split(","):
        item = item.strip()
        if not item:
            continue
        k, sep, v = item.partition("=")
        if not sep or k.strip() not in ("depth", "color", "info", "imu") or not v.strip().startswith("/"):
            raise RecordingError(f"--topics: expected depth=/TOPIC,color=/TOPIC,info=/TOPIC[,imu=/TOPIC], got {item!r}")
        out[k.strip()] = v.strip()
    return out


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pick(candidates: list[str], hints: tuple[str, ...]) -> str | None:
    for h in hints:
        for c in candidates:
            if c.endswith(h):
                return c
    return candidates[0] if candidates else None


def _info_topic_for(image_topic: str, infos: list[str]) -> str | None:
    base = image_topic.rsplit("/", 1)[0]
    if base.endswith("/compressed"):
        base = base.rsplit("/", 1)[0]
    for t in infos:
        if t == base + "/camera_info":
            return t
    return None


class RosbagDataset:
    """A rosbag2 read as a dataset: one frame per depth image, colour associated by time."""

    layout = "rosbag2"

    def __init__(self, path: str | Path, *, stride: int = 1, drop: float = 0.0, seed: int = 0,
                 max_frames: int | None = None, depth_scale: float | None = None,
                 intrinsics: str | Intrinsics | None = None, topics: dict[str, str] | str | None = None) -> None:
        from rosbags.highlevel import AnyReader

        from profusion_live.datasets.base import select_frames

        self.path = Path(path)
        if not is_rosbag(self.path):
            raise RecordingError(f"{self.path} is not a rosbag2 folder (no metadata.yaml)")
        self.name = self.path.name
        self.skipped: list[tuple[int, str]] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self._ts = _rosbags()
        self._depth_scale_override = depth_scale
        want = parse_topics(topics) if isinstance(topics, str) or topics is None else dict(topics)
        try:
            self._reader = AnyReader([self.path], default_typestore=self._ts)
            self._reader.open()
        except Exception as e:  # noqa: BLE001 - rosbags raises its own error types for broken bags
            raise RecordingError(f"{self.path}: cannot open the bag ({type(e).__name__}: {e})") from None
        conns = self._reader.connections
        by_type: dict[str, list[str]] = {}
        for c in conns:
            by_type.setdefault(c.msgtype, []).append(c.topic)
        images = sorted(set(by_type.get(IMAGE, [])))
        compressed = sorted(set(by_type.get(COMPRESSED, [])))
        infos = sorted(set(by_type.get(CAMERA_INFO, [])))
        depth_like = [t for t in images if "depth" in t]
        color_like = [t for t in images if "depth" not in t and "ir" not in t.rsplit("/", 2)[-2:][0]] + \
            [t for t in compressed if "depth" not in t]
        self.depth_topic = want.get("depth") or _pick(depth_like, DEPTH_TOPIC_HINTS)
        if self.depth_topic is None or self.depth_topic not in images:
            raise RecordingError(f"{self.path}: no depth image topic (sensor_msgs/Image) found; topics: "
                                 f"{sorted(c.topic for c in conns)} (choose one with --topics depth=/TOPIC)")
        self.color_topic = want.get("color") or _pick(color_like, COLOR_TOPIC_HINTS)
        imus = sorted(set(by_type.get(IMU, [])))
        self.imu_topic = want.get("imu") or (imus[0] if imus else None)
        aligned = any(h in self.depth_topic for h in ("aligned_depth_to_color", "depth_registered"))
        info = want.get("info")
        if info is None:
            own = _info_topic_for(self.depth_topic, infos)
            col = _info_topic_for(self.color_topic, infos) if self.color_topic else None
            info = own or col  # aligned depth uses the colour camera's calibration (checked after the scan)
        if info is None or info not in infos:
            raise RecordingError(f"{self.path}: no camera_info for {self.depth_topic} (sensor_msgs/CameraInfo); "
                                 f"camera_info topics: {infos or 'none'} (choose one with --topics info=/TOPIC)")
        self.info_topic = info
        cam = self._scan()
        borrowed = info != _info_topic_for(self.depth_topic, infos) and "depth" not in info
        if borrowed and not aligned and self._color_frame_id != self._depth_frame_id:
            raise RecordingError(f"{self.path}: no camera_info for {self.depth_topic}, and the depth is not aligned to "
                                 f"the colour camera (frame {self._depth_frame_id!r} vs {self._color_frame_id!r}); "
                                 "choose one with --topics info=/TOPIC")
        if intrinsics is not None:
            if isinstance(intrinsics, Intrinsics):
                self.intrinsics = intrinsics
            else:
                from profusion_live.calib import load_profile

                self.intrinsics = load_profile(intrinsics, size=(cam.width, cam.height))[0]
        else:
            self.intrinsics = cam
        self.registered = aligned or self.color_topic is None or self._color_frame_id == self._depth_frame_id
        if self.color_topic is not None and not self.registered:
            log.warning("%s: colour %s is not registered to depth %s (no aligned depth topic): colour is not used",
                        self.name, self.color_topic, self.depth_topic)
        self.has_timestamps = True
        pos = select_frames(len(self._frames), stride=stride, drop=drop or 0.0, seed=seed or 0, max_frames=max_frames)
        self._kept = [self._frames[p] for p in pos]
        self.indices = [int(p) for p in pos]

    # -- pass 1: index depth frames, colour stamps, calibration and ground truth --------------------------
    def _scan(self) -> Intrinsics:
        """Index the bag; the depth camera's intrinsics from its first camera_info."""
        r = self._reader
        want = {self.depth_topic, self.info_topic} | ({self.color_topic} if self.color_topic else set())
        conns = [c for c in r.connections if c.topic in want or c.msgtype == TF]
        frames: list[tuple[int, int]] = []  # (stamp_ns, depth message ordinal)
        colors: list[int] = []
        gt: list[tuple[int, np.ndarray]] = []
        self._info: Intrinsics | None = None
        self._depth_frame_id = self._color_frame_id = ""
        self._depth_units = 1000.0
        for conn, t_log, raw in r.messages(connections=conns):
            msg: Any  # a ROS message (rosbags' generated dataclasses)
            if conn.topic == self.depth_topic:
                # only the header is needed here, but CDR must be decoded whole; images are big, so read once more
                msg = r.deserialize(raw, conn.msgtype)
                if msg.encoding not in DEPTH_ENCODINGS:
                    raise RecordingError(f"{self.path}: depth topic {conn.topic} has encoding {msg.encoding!r} "
                                         f"(expected 16UC1 millimetres or 32FC1 metres, REP 118)")
                self._depth_frame_id = msg.header.frame_id
                frames.append((_stamp_ns(msg.header), len(frames)))
            elif conn.topic == self.color_topic:
                msg = r.deserialize(raw, conn.msgtype)
                self._color_frame_id = msg.header.frame_id
                colors.append(_stamp_ns(msg.header))
            elif conn.topic == self.info_topic and self._info is None:
                msg = r.deserialize(raw, conn.msgtype)
                K = [float(x) for x in msg.k]
                d = tuple(float(x) for x in msg.d)
                self._info = Intrinsics(K[0], K[4], K[2], K[5], int(msg.width), int(msg.height),
                                        d if any(d) else ())
            elif conn.msgtype == TF:
                msg = r.deserialize(raw, conn.msgtype)
                for tr in msg.transforms:
                    if tr.child_frame_id.endswith("_gt"):
                        T = np.eye(4)
                        q, p = tr.transform.rotation, tr.transform.translation
                        from profusion_live.geometry import quat_to_rot

                        T[:3, :3] = quat_to_rot(np.array([q.x, q.y, q.z, q.w]))
                        T[:3, 3] = (p.x, p.y, p.z)
                        gt.append((_stamp_ns(tr.header), T))
        if not frames:
            raise RecordingError(f"{self.path}: no depth images on {self.depth_topic}")
        if self._info is None:
            raise RecordingError(f"{self.path}: no camera_info message on {self.info_topic} (pass --intrinsics or "
                                 "--topics info=/TOPIC)")
        self._frames = frames
        self._color_stamps = np.array(sorted(colors), dtype=np.int64)
        self._gt = None
        if gt:
            gt.sort(key=lambda x: x[0])
            self._gt = (np.array([t for t, _ in gt], dtype=np.int64), np.stack([T for _, T in gt]))
        return self._info

    # -- interface --------------------------------------------------------------------------------
    @property
    def depth_scale(self) -> float:
        """Raw 16UC1 units per metre (REP 118: millimetres) unless overridden."""
        return float(self._depth_scale_override) if self._depth_scale_override else 1000.0

    @property
    def device_metadata(self) -> SourceMetadata | None:
        return None

    @property
    def config_yaml(self) -> str | None:
        return None

    @property
    def frames_total(self) -> int:
        return len(self._frames)

    @property
    def timestamps(self) -> np.ndarray:
        return np.array([t / 1e9 for t, _ in self._kept], dtype=np.float64)

    def __len__(self) -> int:
        return len(self._kept)

    def groundtruth(self) -> tuple[np.ndarray, np.ndarray] | None:
        if self._gt is None:
            return None
        return np.array([t / 1e9 for t in self._gt[0]]), self._gt[1].copy()

    def _gt_at(self, t_ns: int) -> np.ndarray | None:
        if self._gt is None:
            return None
        i = int(np.argmin(np.abs(self._gt[0] - t_ns)))
        return self._gt[1][i].copy() if abs(int(self._gt[0][i]) - t_ns) < MAX_COLOR_GAP_NS else None

    def _decode_depth(self, msg: Any) -> np.ndarray:
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        buf = np.asarray(msg.data, dtype=np.uint8).tobytes()
        big = bool(msg.is_bigendian)
        if msg.encoding == "32FC1":
            d = np.frombuffer(buf, dtype=">f4" if big else "<f4").reshape(h, step // 4)[:, :w]
            d = np.nan_to_num(d.astype(np.float32), nan=0.0, posinf=0.0, neginf=0.0)
            d[d < 0] = 0.0
            return d
        raw = np.frombuffer(buf, dtype=">u2" if big else "<u2").reshape(h, step // 2)[:, :w]
        return depth_to_metres(raw, self.depth_scale)

    def _decode_color(self, conn_type: str, msg: Any) -> np.ndarray | None:
        if conn_type == COMPRESSED:
            bgr = cv2.imdecode(np.asarray(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
            return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        enc, h, w, step = msg.encoding, int(msg.height), int(msg.width), int(msg.step)
        if enc not in COLOR_ENCODINGS:
            raise RecordingError(f"colour encoding {enc!r} is not supported ({', '.join(COLOR_ENCODINGS)})")
        ch = {"mono8": 1, "rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4}[enc]
        a = np.asarray(msg.data, dtype=np.uint8).reshape(h, step)[:, : w * ch].reshape(h, w, ch)
        if enc == "mono8":
            return np.repeat(a, 3, axis=2)
        if enc.startswith("bgr"):
            return a[..., 2::-1].copy()
        return a[..., :3].copy()

    def _color_for(self, t_depth: int) -> int | None:
        """Stamp of the colour image nearest to ``t_depth`` when within 20 ms (TUM's association rule)."""
        cs = self._color_stamps
        if cs.size == 0:
            return None
        i = int(np.argmin(np.abs(cs - t_depth)))
        return int(cs[i]) if abs(int(cs[i]) - t_depth) <= MAX_COLOR_GAP_NS else None

    def __iter__(self) -> Iterator[RGBDFrame]:
        """Frames in depth order; each waits (in a small buffer) until its colour image has been read."""
        r = self._reader
        self.skipped = []
        use_color = self.registered and self.color_topic is not None
        keep = {ordinal: (index, t) for index, (t, ordinal) in zip(self.indices, self._kept)}
        refs: dict[int, int] = {}  # colour stamp -> how many kept depth frames use it (freed after the last)
        for _, t in keep.values():
            tc = self._color_for(t) if use_color else None
            if tc is not None:
                refs[tc] = refs.get(tc, 0) + 1
        conns = [c for c in r.connections if c.topic == self.depth_topic or (use_color and c.topic == self.color_topic)
                 or (self.imu_topic is not None and c.topic == self.imu_topic)]
        colors: dict[int, np.ndarray | None] = {}
        imu: list[Any] = []  # samples since the last depth frame (sensor_msgs/Imu: camera-agnostic IMU axes)
        pending: list[tuple[int, int, np.ndarray, int | None]] = []  # (index, t, depth, colour stamp)
        ordinal = -1

        def ready() -> Iterator[RGBDFrame]:
            while pending and (pending[0][3] is None or pending[0][3] in colors):
                index, t, depth, tc = pending.pop(0)
                col = None
                if tc is not None:
                    col = colors.get(tc)
                    refs[tc] -= 1
                    if refs[tc] == 0:
                        colors.pop(tc, None)
                if col is not None and col.shape[:2] != depth.shape:
                    col = None
                f = make_frame(index, depth, col, self.intrinsics, device_ts_ns=t, host_ts_ns=t, source=str(self.path))
                if samples.get(t):
                    f.meta["imu"] = samples.pop(t)
                yield RGBDFrame(f.index, f.timestamp, f.depth, f.color, f.intrinsics, self._gt_at(t), f.meta)

        samples: dict[int, list[Any]] = {}
        for conn, _t, raw in r.messages(connections=conns):
            m: Any  # a ROS message (rosbags' generated dataclasses)
            if conn.topic == self.imu_topic:
                from profusion_live.frame import ImuSample

                m = r.deserialize(raw, conn.msgtype)
                w, a = m.angular_velocity, m.linear_acceleration
                # covariance[0] == -1: that reading is not present (sensor_msgs/Imu's convention)
                g = None if m.angular_velocity_covariance[0] == -1 else (w.x, w.y, w.z)
                acc = None if m.linear_acceleration_covariance[0] == -1 else (a.x, a.y, a.z)
                axes = "camera" if m.header.frame_id == "camera_color" else "imu"
                imu.append(ImuSample(_stamp_ns(m.header), gyro=g, accel=acc, frame=axes))
                continue
            if conn.topic == self.depth_topic:
                ordinal += 1
                if ordinal not in keep:
                    continue  # its IMU samples stay for the next kept frame
                index, t = keep[ordinal]
                try:
                    depth = self._decode_depth(r.deserialize(raw, conn.msgtype))
                    if (depth.shape[1], depth.shape[0]) != (self.intrinsics.width, self.intrinsics.height):
                        raise RecordingError(f"depth is {depth.shape[1]}x{depth.shape[0]}, camera_info "
                                             f"{self.intrinsics.width}x{self.intrinsics.height}")
                except (RecordingError, ValueError) as e:
                    log.warning("%s: skipping frame %d: %s", self.name, index, e)
                    self.skipped.append((index, str(e)))
                    continue
                pending.append((index, t, depth, self._color_for(t) if use_color else None))
                samples[t], imu = imu, []  # the IMU samples up to this frame (skipped frames pass theirs on)
            else:
                m = r.deserialize(raw, conn.msgtype)
                tc = _stamp_ns(m.header)
                if tc in refs and tc not in colors:
                    try:
                        colors[tc] = self._decode_color(conn.msgtype, m)
                    except RecordingError as e:
                        log.warning("%s: colour at %d ns unreadable: %s", self.name, tc, e)
                        colors[tc] = None
            yield from ready()
        for index, t, depth, tc in pending:  # colour never arrived (a truncated bag): depth only
            f = make_frame(index, depth, colors.get(tc) if tc is not None else None, self.intrinsics,
                           device_ts_ns=t, host_ts_ns=t, source=str(self.path))
            yield RGBDFrame(f.index, f.timestamp, f.depth, f.color, f.intrinsics, self._gt_at(t), f.meta)

    def iter_frames(self, prefetch: int = 4) -> Iterator[RGBDFrame]:
        from profusion_live.util import prefetch as prefetch_items

        return prefetch_items(iter(self), prefetch, f"profusion-rosbag-{self.name}", RecordingError)

    def close(self) -> None:
        with contextlib.suppress(Exception):  # closing is best effort (a reader that failed to open)
            self._reader.close()


# ------------------------------------------------------------------------------------------ writing
def _header(ts: Any, t_ns: int, frame_id: str) -> Any:
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    return Header(stamp=Time(sec=int(t_ns // 1_000_000_000), nanosec=int(t_ns % 1_000_000_000)), frame_id=frame_id)


def _camera_info(ts: Any, intr: Intrinsics, t_ns: int, frame_id: str) -> Any:
    CameraInfo = ts.types[CAMERA_INFO]
    RoI = ts.types["sensor_msgs/msg/RegionOfInterest"]
    d = list(intr.dist) or [0.0] * 5
    return CameraInfo(
        header=_header(ts, t_ns, frame_id), height=int(intr.height), width=int(intr.width),
        distortion_model="rational_polynomial" if len(d) > 5 else "plumb_bob", d=np.array(d, dtype=np.float64),
        k=np.array([intr.fx, 0, intr.cx, 0, intr.fy, intr.cy, 0, 0, 1], dtype=np.float64),
        r=np.eye(3).reshape(-1), p=np.array([intr.fx, 0, intr.cx, 0, 0, intr.fy, intr.cy, 0, 0, 0, 1, 0], dtype=np.float64),
        binning_x=0, binning_y=0, roi=RoI(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False))


def _image(ts: Any, t_ns: int, frame_id: str, arr: np.ndarray, encoding: str) -> Any:
    Image = ts.types[IMAGE]
    a = np.ascontiguousarray(arr)
    h, w = a.shape[:2]
    return Image(header=_header(ts, t_ns, frame_id), height=h, width=w, encoding=encoding, is_bigendian=0,
                 step=int(a.strides[0]), data=np.frombuffer(a.tobytes(), dtype=np.uint8))


def _tf(ts: Any, t_ns: int, parent: str, child: str, T: np.ndarray) -> Any:
    from profusion_live.geometry import rot_to_quat

    M = ts.types
    q = rot_to_quat(np.asarray(T, dtype=np.float64)[:3, :3])
    tr = M["geometry_msgs/msg/TransformStamped"](
        header=_header(ts, t_ns, parent), child_frame_id=child,
        transform=M["geometry_msgs/msg/Transform"](
            translation=M["geometry_msgs/msg/Vector3"](x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
            rotation=M["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))))
    return M[TF](transforms=[tr])


def _imu(ts: Any, s: Any) -> Any:
    """``sensor_msgs/Imu`` of one :class:`~profusion_live.frame.ImuSample` (a missing reading: covariance[0] = -1)."""
    M = ts.types
    V3, Q = M["geometry_msgs/msg/Vector3"], M["geometry_msgs/msg/Quaternion"]
    unknown = np.array([-1.0] + [0.0] * 8)
    g, a = s.gyro, s.accel
    return M[IMU](header=_header(ts, s.t_ns, "camera_imu" if s.frame == "imu" else "camera_color"),
                  orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=unknown,
                  angular_velocity=V3(x=g[0], y=g[1], z=g[2]) if g else V3(x=0.0, y=0.0, z=0.0),
                  angular_velocity_covariance=np.zeros(9) if g else unknown,
                  linear_acceleration=V3(x=a[0], y=a[1], z=a[2]) if a else V3(x=0.0, y=0.0, z=0.0),
                  linear_acceleration_covariance=np.zeros(9) if a else unknown)


ORBBEC_TOPICS = {"color": "/camera/color/image_raw", "depth": "/camera/depth/image_raw",
                 "color_info": "/camera/color/camera_info", "depth_info": "/camera/depth/camera_info"}
