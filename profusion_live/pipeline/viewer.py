"""Live viewer: a Foxglove WebSocket server (``foxglove-sdk``) fed by the live pipeline.

Open https://app.foxglove.dev (or Foxglove desktop), "Open connection", ``ws://127.0.0.1:PORT``.
The server binds to 127.0.0.1 unless told otherwise. Topics (protobuf Foxglove schemas):

=======================  ==========================  ================================================
``/camera/color/compressed``  CompressedImage        JPEG colour (at most ``image_hz`` per second)
``/camera/depth/image``  RawImage 16UC1 (mm)         depth as tracked (at most ``image_hz``)
``/camera/color/calibration``  CameraCalibration     intrinsics of the frames
``/tf``                  FrameTransform              ``world`` -> ``camera`` (the current pose)
``/scan/pose``           PoseInFrame                 the current camera pose in ``world``
``/scan/trajectory``     PosesInFrame                every pose so far (subsampled beyond 5000)
``/scan/points``         PointCloud                  surface voxels of the map, from each map snapshot
=======================  ==========================  ================================================

Messages are encoded only for channels somebody subscribed to; everything runs on the viewer's own
consumer thread, never on the tracking thread.
"""
from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np

from profusion_live.frame import RGBDFrame

log = logging.getLogger(__name__)

TOPIC_COLOR = "/camera/color/compressed"
TOPIC_DEPTH = "/camera/depth/image"
TOPIC_CALIB = "/camera/color/calibration"
TOPIC_TF = "/tf"
TOPIC_POSE = "/scan/pose"
TOPIC_TRAJ = "/scan/trajectory"
TOPIC_POINTS = "/scan/points"
WORLD = "world"
CAMERA = "camera"


def rot_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (Shepperd's method), w >= 0."""
    m = np.asarray(R, dtype=np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    if q[3] < 0:
        q = -q
    return float(q[0]), float(q[1]), float(q[2]), float(q[3])


class FoxgloveViewer:
    """Consumer of the live pipeline serving a Foxglove WebSocket (``port=0``: a free port, see ``.port``)."""

    name = "viewer"
    wants_frames = True
    wants_snapshots = True

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, image_hz: float = 10.0,
                 max_points: int = 150_000, max_trajectory: int = 5000, jpeg_quality: int = 80) -> None:
        self.host = host
        self.requested_port = port
        self.image_hz = image_hz
        self.max_points = max_points
        self.max_trajectory = max_trajectory
        self.jpeg_quality = jpeg_quality
        self.server: Any = None
        self.port: int | None = None
        self._traj: list[np.ndarray] = []
        self._last_image = 0.0
        self._calib_sent_for: Any = None
        self.sent = {"pose": 0, "images": 0, "points": 0}

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        if self.server is not None:
            return
        try:
            import foxglove
            import foxglove.channels as ch
        except ImportError as e:  # pragma: no cover - foxglove-sdk is a dependency
            from profusion_live.errors import ProfusionError
            raise ProfusionError("the live viewer needs foxglove-sdk (pip install foxglove-sdk); "
                                 "or run with --no-viewer") from e
        self._fg = foxglove
        self.ctx = foxglove.Context()  # our own context: no other sink (e.g. an MCAP file) gets these
        try:
            self.server = foxglove.start_server(name="profusion live", host=self.host, port=self.requested_port,
                                                context=self.ctx)
        except Exception as e:  # e.g. the port is taken
            from profusion_live.errors import ProfusionError
            raise ProfusionError(f"could not start the live viewer on {self.host}:{self.requested_port}: {e} "
                                 "(choose another --port, 0 for any free one, or --no-viewer)") from e
        self.port = int(self.server.port)
        c = self.ctx
        self.ch_color = ch.CompressedImageChannel(TOPIC_COLOR, context=c)
        self.ch_depth = ch.RawImageChannel(TOPIC_DEPTH, context=c)
        self.ch_calib = ch.CameraCalibrationChannel(TOPIC_CALIB, context=c)
        self.ch_tf = ch.FrameTransformChannel(TOPIC_TF, context=c)
        self.ch_pose = ch.PoseInFrameChannel(TOPIC_POSE, context=c)
        self.ch_traj = ch.PosesInFrameChannel(TOPIC_TRAJ, context=c)
        self.ch_points = ch.PointCloudChannel(TOPIC_POINTS, context=c)
        log.info("live viewer: Foxglove WebSocket on ws://%s:%d (Foxglove app: Open connection)", self.host, self.port)

    def close(self) -> None:
        if self.server is not None:
            try:
                self.server.stop()
            finally:
                self.server = None

    def info(self) -> dict[str, Any]:
        return {"host": self.host, "port": self.port, "sent": dict(self.sent)}

    # -- messages -----------------------------------------------------------------------------
    def _ts(self, t_s: float) -> Any:
        from foxglove.messages import Timestamp

        try:
            return Timestamp.from_epoch_secs(max(0.0, float(t_s)))
        except (OverflowError, ValueError):
            return Timestamp(0, 0)

    def _pose(self, T: np.ndarray) -> Any:
        from foxglove.messages import Pose, Quaternion, Vector3

        x, y, z, w = rot_to_quat(T[:3, :3])
        return Pose(position=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                    orientation=Quaternion(x=x, y=y, z=z, w=w))

    def on_frame(self, frame: RGBDFrame, result: Any) -> None:
        from foxglove.messages import FrameTransform, PoseInFrame, PosesInFrame, Quaternion, Vector3

        T = np.asarray(result.pose, dtype=np.float64)
        ts = self._ts(frame.timestamp)
        log_ns = time.time_ns()
        x, y, z, w = rot_to_quat(T[:3, :3])
        if self.ch_tf.has_sinks():
            self.ch_tf.log(FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=CAMERA,
                                          translation=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                                          rotation=Quaternion(x=x, y=y, z=z, w=w)), log_time=log_ns)
        if self.ch_pose.has_sinks():
            self.ch_pose.log(PoseInFrame(timestamp=ts, frame_id=WORLD, pose=self._pose(T)), log_time=log_ns)
            self.sent["pose"] += 1
        self._traj.append(T.copy())
        if self.ch_traj.has_sinks():
            traj = self._traj
            if len(traj) > self.max_trajectory:
                idx = np.linspace(0, len(traj) - 1, self.max_trajectory).astype(int)
                traj = [traj[i] for i in idx]
            self.ch_traj.log(PosesInFrame(timestamp=ts, frame_id=WORLD, poses=[self._pose(p) for p in traj]),
                             log_time=log_ns)
        now = time.monotonic()
        if self.image_hz > 0 and now - self._last_image >= 1.0 / self.image_hz:
            self._last_image = now
            self._images(frame, ts, log_ns)

    def _images(self, frame: RGBDFrame, ts: Any, log_ns: int) -> None:
        from foxglove.messages import CameraCalibration, CompressedImage, RawImage

        intr = frame.intrinsics
        if self.ch_calib.has_sinks():
            K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
            P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
            self.ch_calib.log(CameraCalibration(timestamp=ts, frame_id=CAMERA, width=int(intr.width),
                                                height=int(intr.height), distortion_model="plumb_bob",
                                                D=list(intr.dist) or [0.0] * 5, K=K,
                                                R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P), log_time=log_ns)
        if frame.color is not None and self.ch_color.has_sinks():
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame.color[..., ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                self.ch_color.log(CompressedImage(timestamp=ts, frame_id=CAMERA, data=buf.tobytes(), format="jpeg"),
                                  log_time=log_ns)
                self.sent["images"] += 1
        if self.ch_depth.has_sinks():
            d = frame.depth
            mm = np.clip(np.nan_to_num(d * 1000.0, nan=0.0), 0, 65535).astype("<u2")
            self.ch_depth.log(RawImage(timestamp=ts, frame_id=CAMERA, width=int(d.shape[1]), height=int(d.shape[0]),
                                       encoding="16UC1", step=int(d.shape[1]) * 2, data=mm.tobytes()),
                              log_time=log_ns)

    def on_snapshot(self, snap: Any) -> None:
        if not self.ch_points.has_sinks():
            return
        from foxglove.messages import PackedElementField, PackedElementFieldNumericType, PointCloud

        xyz, rgb = snap.points(max_points=self.max_points)
        buf = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"),
                                        ("b", "u1"), ("a", "u1")])
        buf["x"], buf["y"], buf["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        buf["r"], buf["g"], buf["b"], buf["a"] = rgb[:, 0], rgb[:, 1], rgb[:, 2], 255
        F, U = PackedElementFieldNumericType.Float32, PackedElementFieldNumericType.Uint8
        fields = [PackedElementField(name="x", offset=0, type=F), PackedElementField(name="y", offset=4, type=F),
                  PackedElementField(name="z", offset=8, type=F), PackedElementField(name="red", offset=12, type=U),
                  PackedElementField(name="green", offset=13, type=U), PackedElementField(name="blue", offset=14, type=U),
                  PackedElementField(name="alpha", offset=15, type=U)]
        self.ch_points.log(PointCloud(timestamp=self._ts(time.time()), frame_id=WORLD, pose=self._pose(np.eye(4)),
                                      point_stride=16, fields=fields, data=buf.tobytes()), log_time=time.time_ns())
        self.sent["points"] += 1
