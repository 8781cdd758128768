"""Live viewer: a Foxglove WebSocket server (``foxglove-sdk``) fed by the live pipeline.

Open https://app.foxglove.dev (or Foxglove desktop), "Open connection", ``ws://127.0.0.1:PORT``. The
server speaks the WebSocket subprotocol ``foxglove.sdk.v1`` only (see the README for which clients
connect). Topics (protobuf Foxglove schemas):

==============================  ==================  =========================================================
``/camera/color/compressed``    CompressedImage     JPEG colour (at most ``image_hz`` per second)
``/camera/depth/image``         RawImage 16UC1 (mm) depth as tracked (at most ``image_hz``)
``/camera/color/calibration``   CameraCalibration   intrinsics of the frames
``/tf``                         FrameTransform      ``world`` -> ``camera`` (every frame) and the static
                                                    ``map`` -> ``world`` (z up; about once a second)
``/scan/pose``                  PoseInFrame         the current camera pose in ``world``
``/scan/trajectory``            SceneUpdate         the path so far, as line strips of ``traj_chunk`` poses:
                                                    only the open strip is re-sent each frame (a new
                                                    subscriber gets all strips once)
``/scan/points``                PointCloud          surface voxels of the map, from each map snapshot
``/scan/mesh``                  SceneUpdate         the reconstruction as triangle meshes, one entity per
                                                    block of 4^3 bricks; only blocks that changed are
                                                    re-meshed and re-sent (at most ``mesh_blocks`` per
                                                    snapshot, the rest with the next), see
                                                    :mod:`profusion_live.pipeline.mesh_stream`
==============================  ==================  =========================================================

Frames: ``world`` -> ``camera_color`` (the tracked pose), the names of recordings
(:mod:`profusion_live.capture.mcap_io`), so a recording and the live view share one frame tree.

**Cost per frame is constant**: a frame's pose is converted once (quaternion, ``Pose``, ``Point3``) and
cached; the trajectory is sent incrementally, so nothing a frame sends grows with the scan. Messages
are encoded only for channels somebody subscribed to, on the viewer's own consumer thread.

**One time base**: every message of a frame (its header stamp and the WebSocket log time) carries the
frame's capture time, :func:`frame_stamp_ns`; point clouds carry the capture time of the frame their
map snapshot was taken after. Replays of data without timestamps get a synthetic clock at the
source's fps (``frame.meta["stamp_ns"]``, set by the replay source).

**Upright**: ``world`` is the first camera's frame (y down). A static ``map`` -> ``world`` transform
turns it z-up for Foxglove's grid: gravity from the first frame's accelerometer samples when the source
has an IMU, else the camera's y-down axis. Outputs (trajectory, mesh) stay in ``world``.

**Safe by default** (:class:`ViewerGate`): the Foxglove SDK server listens on a private loopback address;
the port users connect to is a small relay that checks each WebSocket handshake first. It accepts
clients without an ``Origin`` header (non-browser clients: scripts, bridges) and browsers on Foxglove's
own origins (:data:`FOXGLOVE_ORIGINS`); ``allow_origins`` widens that (``"*"``: any; e.g. for a Foxglove
desktop build that sends an origin of its own — not verified here, the refusal is logged with the origin). It caps the clients (``max_clients``, default 4: HTTP 503 beyond), answers clients
asking for another subprotocol with a clear HTTP 400, and bounds what each client can hold up: the SDK
drops the oldest data messages beyond ``backlog`` per client, the relay keeps at most ~64 KiB per client
and disconnects a client that accepts nothing for ``stall_timeout`` s. A ``host`` other than loopback
is warned about loudly (the camera stream is unencrypted and unauthenticated).
"""
from __future__ import annotations

import asyncio
import ipaddress
import logging
import secrets
import sys
import threading
import time
from collections.abc import Iterable, Sequence
from typing import Any, cast

import numpy as np

from profusion_live.errors import ProfusionError
from profusion_live.frame import RGBDFrame

log = logging.getLogger(__name__)

TOPIC_COLOR = "/camera/color/compressed"
TOPIC_DEPTH = "/camera/depth/image"
TOPIC_CALIB = "/camera/color/calibration"
TOPIC_TF = "/tf"
TOPIC_POSE = "/scan/pose"
TOPIC_TRAJ = "/scan/trajectory"
TOPIC_POINTS = "/scan/points"
TOPIC_MESH = "/scan/mesh"
MESH_MSG_VERTICES = 12_000  # vertices per /scan/mesh message (about 0.5 MB)
MAP = "map"
WORLD = "world"
CAMERA = "camera_color"  # the recordings' name (capture.mcap_io.FRAME_COLOR): one frame tree everywhere
SUBPROTOCOL = "foxglove.sdk.v1"
ALL_TOPICS = (TOPIC_COLOR, TOPIC_DEPTH, TOPIC_CALIB, TOPIC_TF, TOPIC_POSE, TOPIC_TRAJ, TOPIC_POINTS, TOPIC_MESH)

#: Browser origins accepted by default: the Foxglove web app (old and new address).
FOXGLOVE_ORIGINS = ("https://app.foxglove.dev", "https://studio.foxglove.dev")
DEFAULT_MAX_CLIENTS = 4
#: Messages the SDK queues per client before it drops the oldest data message.
DEFAULT_BACKLOG = 64
_RELAY_CHUNK = 64 * 1024
_HEADER_LIMIT = 16 * 1024


class ViewerError(ProfusionError):
    """The live viewer could not start (port taken, bad address, foxglove-sdk missing)."""


# ------------------------------------------------------------------------------------------- helpers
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


def frame_stamp_ns(frame: RGBDFrame) -> int:
    """The time base of every viewer message about ``frame``, in ns: ``meta["stamp_ns"]`` (a replay's
    synthetic clock for data without timestamps), else the capture time ``meta["device_ts_ns"]``, else
    ``frame.timestamp``. Never negative."""
    m = frame.meta
    for k in ("stamp_ns", "device_ts_ns"):
        v = m.get(k)
        if v is not None:
            return max(0, int(v))
    t = float(frame.timestamp)
    return max(0, round(t * 1e9)) if np.isfinite(t) else 0


def _accel_samples(samples: Iterable[Any]) -> np.ndarray:
    """Accelerometer vectors [N, 3] of IMU samples in either format the sources use: dicts
    ``{"kind": "accel", "x", "y", "z"}`` (recordings, Orbbec) or tuples ``(t_ns, gyro, accel)``."""
    out = []
    for s in samples or ():
        if isinstance(s, dict):
            if str(s.get("kind", "")).lower().startswith("acc"):
                out.append((s["x"], s["y"], s["z"]))
        elif isinstance(s, (tuple, list)) and len(s) >= 3 and s[2] is not None:
            out.append(tuple(s[2]))
    return np.asarray(out, dtype=np.float64).reshape(-1, 3)


def map_from_world(R_world_cam: np.ndarray, up_cam: np.ndarray | None = None) -> np.ndarray:
    """``R_map_world`` (3x3): ``map`` is z-up (``up_cam``, the up direction in the camera's axes, turned
    to +z), its +y the camera's viewing direction projected on the ground. ``up_cam`` None: the
    camera's -y (OpenCV y points down), which gives map = (x, z, -y) of an upright first camera."""
    R = np.asarray(R_world_cam, dtype=np.float64)[:3, :3]
    up = np.array([0.0, -1.0, 0.0]) if up_cam is None else np.asarray(up_cam, dtype=np.float64)
    n = float(np.linalg.norm(up))
    if not np.isfinite(n) or n < 1e-9:
        up, n = np.array([0.0, -1.0, 0.0]), 1.0
    z = R @ (up / n)
    fwd = R[:, 2]
    y = fwd - (fwd @ z) * z
    if np.linalg.norm(y) < 1e-6:  # looking straight up or down: use the camera's x for the ground axis
        y = np.cross(z, R[:, 0])
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z])


def up_from_imu(frame: RGBDFrame, min_samples: int = 3) -> np.ndarray | None:
    """The up direction in camera axes from the accelerometer samples ``frame`` carries (a resting
    accelerometer measures +g pointing up), rotated by ``meta["imu_R_cam_imu"]`` when given; None
    without at least ``min_samples`` samples or when they do not look like gravity (|a| not ~9.8)."""
    a = _accel_samples(frame.meta.get("imu") or ())
    if len(a) < min_samples:
        return None
    g = a.mean(axis=0)
    if not 6.0 < np.linalg.norm(g) < 14.0:
        return None
    R_ci = frame.meta.get("imu_R_cam_imu")
    if R_ci is not None:
        g = np.asarray(R_ci, dtype=np.float64) @ g
    return g / np.linalg.norm(g)


def is_loopback(host: str) -> bool:
    if host in ("localhost", "ip6-localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _private_loopback() -> str:
    """A random address in 127.0.0.0/8 on Linux (bindable there without setup, so the SDK's own port
    is not guessable by a web page scanning 127.0.0.1), else 127.0.0.1."""
    if sys.platform.startswith("linux"):
        b = secrets.token_bytes(3)
        return f"127.{b[0]}.{b[1]}.{1 + b[2] % 254}"
    return "127.0.0.1"


# ------------------------------------------------------------------------------------------- the gate
class ViewerGate:
    """A TCP relay in front of the Foxglove SDK server that checks every WebSocket handshake.

    The SDK (0.30) has no hook to see a handshake's headers or to refuse a client, so the checks live
    here: the request head is read (at most 16 KiB, within ``handshake_timeout`` s), refused with one
    plain HTTP status and line (403 origin, 503 client cap, 400 subprotocol) or passed on byte for byte
    to the SDK server, after which bytes are relayed both ways. At most one 64 KiB read is in flight per
    direction (``drain`` backpressure): a stalled client makes the SDK's per-client queue drop its oldest
    messages, and a client that accepts nothing for ``stall_timeout`` s is disconnected.
    Counters: ``active``, ``accepted``, ``refused`` (by reason), ``stalled``.
    """

    def __init__(self, host: str, port: int, backend: tuple[str, int], *, allow_origins: Sequence[str] = (),
                 max_clients: int = DEFAULT_MAX_CLIENTS, handshake_timeout: float = 10.0,
                 stall_timeout: float = 30.0) -> None:
        if max_clients < 1:
            raise ViewerError(f"the viewer client cap must be >= 1, got {max_clients}")
        self.host = host
        self.requested_port = port
        self.backend = backend
        self.allow_any = "*" in allow_origins
        self.origins = {_norm_origin(o) for o in (*FOXGLOVE_ORIGINS, *allow_origins) if o != "*"}
        self.max_clients = int(max_clients)
        self.handshake_timeout = handshake_timeout
        self.stall_timeout = stall_timeout
        self.port: int | None = None
        self.active = 0
        self.accepted = 0
        self.stalled = 0
        self.refused = {"origin": 0, "clients": 0, "subprotocol": 0, "bad request": 0}
        self._cv = threading.Condition()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server: asyncio.base_events.Server | None = None
        self._thread: threading.Thread | None = None
        self._tasks: set[asyncio.Task[Any]] = set()
        self._writers: set[asyncio.StreamWriter] = set()
        self._closing = False

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> ViewerGate:
        ready = threading.Event()
        err: list[BaseException] = []

        def run() -> None:
            loop = asyncio.new_event_loop()
            self._loop = loop
            try:
                self._server = loop.run_until_complete(asyncio.start_server(
                    self._handle, self.host, self.requested_port, limit=_HEADER_LIMIT, reuse_address=True))
                self.port = int(self._server.sockets[0].getsockname()[1])
            except BaseException as e:  # noqa: BLE001 - reported by start()
                err.append(e)
                ready.set()
                loop.close()
                return
            ready.set()
            try:
                loop.run_forever()
            finally:
                loop.run_until_complete(self._close_all())
                loop.close()

        self._thread = threading.Thread(target=run, name="profusion-viewer-gate", daemon=True)
        self._thread.start()
        ready.wait()
        if err:
            self._thread.join()
            raise ViewerError(f"could not start the live viewer on {self.host}:{self.requested_port}: {err[0]} "
                              "(choose another --port, 0 for any free one, or --no-viewer)") from err[0]
        return self

    def stop(self) -> None:
        loop, th = self._loop, self._thread
        if loop is None or th is None:
            return
        if loop.is_running():
            loop.call_soon_threadsafe(loop.stop)
        th.join(10)
        self._loop = self._thread = None

    async def _close_all(self) -> None:
        self._closing = True
        if self._server is not None:
            self._server.close()
        for w in list(self._writers):  # reads then end at once (a cancel alone can be lost in wait_for, 3.11)
            w.transport.abort()
        for t in list(self._tasks):
            t.cancel()
        if self._tasks:
            await asyncio.wait(list(self._tasks), timeout=2.0)

    def wait_active(self, n: int, timeout: float = 10.0) -> bool:
        """Wait until exactly ``n`` clients are connected (for tests and benchmarks)."""
        with self._cv:
            return self._cv.wait_for(lambda: self.active == n, timeout)

    def info(self) -> dict[str, Any]:
        return {"active": self.active, "accepted": self.accepted, "refused": dict(self.refused),
                "stalled": self.stalled, "max_clients": self.max_clients}

    # -- checks -------------------------------------------------------------------------------
    def check(self, headers: dict[str, str]) -> tuple[int, str, str] | None:
        """None to accept, else (HTTP status, reason key, one line for the client)."""
        origin = headers.get("origin")
        if origin is not None and not self.allow_any and _norm_origin(origin) not in self.origins:
            return 403, "origin", (f"origin {origin!r} is not allowed (allowed: no Origin header, "
                                   f"{', '.join(sorted(self.origins))}; widen with --viewer-allow-origin)")
        protos = [p.strip() for p in headers.get("sec-websocket-protocol", "").split(",") if p.strip()]
        if SUBPROTOCOL not in protos:
            asked = ", ".join(protos) or "none"
            return 400, "subprotocol", (f"this server speaks the WebSocket subprotocol {SUBPROTOCOL} only "
                                        f"(the client asked for: {asked}); use a current Foxglove app")
        if self.active >= self.max_clients:
            return 503, "clients", f"the viewer already serves {self.max_clients} client(s) (its cap)"
        return None

    # -- connections --------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        self._writers.add(writer)
        peer = writer.get_extra_info("peername")
        counted = False
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.handshake_timeout)
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, asyncio.TimeoutError, ConnectionError):
                self.refused["bad request"] += 1
                return
            headers = _parse_head(head)
            verdict = self.check(headers)
            if verdict is not None:
                status, key, line = verdict
                self.refused[key] += 1
                log.warning("live viewer: refused %s: %s", _peer(peer), line)
                await _respond(writer, status, line)
                return
            with self._cv:
                self.active += 1
                self.accepted += 1
                counted = True
                self._cv.notify_all()
            log.info("live viewer: client %s connected (%d of at most %d)", _peer(peer), self.active,
                     self.max_clients)
            try:
                br, bw = await asyncio.open_connection(*self.backend)
            except OSError as e:
                await _respond(writer, 503, f"the viewer's server is not reachable: {e}")
                return
            self._writers.add(bw)
            bw.write(head)
            up = asyncio.ensure_future(self._pipe(reader, bw, client_side=False))
            down = asyncio.ensure_future(self._pipe(br, writer, client_side=True))
            try:
                await asyncio.wait({up, down}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for w in (bw, writer):  # both reads end now, whichever side finished first
                    w.transport.abort()
                for t in (up, down):
                    t.cancel()
                await asyncio.gather(up, down, return_exceptions=True)
                bw.close()
                self._writers.discard(bw)
        except asyncio.CancelledError:
            pass
        finally:
            if counted:
                with self._cv:
                    self.active -= 1
                    self._cv.notify_all()
                log.info("live viewer: client %s disconnected", _peer(peer))
            writer.close()
            self._writers.discard(writer)
            if task is not None:
                self._tasks.discard(task)

    async def _pipe(self, r: asyncio.StreamReader, w: asyncio.StreamWriter, client_side: bool) -> None:
        try:
            while not self._closing:
                data = await r.read(_RELAY_CHUNK)
                if not data:
                    return
                w.write(data)
                if client_side:
                    d = asyncio.ensure_future(w.drain())
                    d.add_done_callback(_consume)
                    done, _ = await asyncio.wait({d}, timeout=self.stall_timeout)  # (wait_for can lose a cancel)
                    if not done:
                        d.cancel()
                        self.stalled += 1
                        log.warning("live viewer: a client accepted nothing for %.0f s; disconnecting it",
                                    self.stall_timeout)
                        return
                    d.result()
                else:
                    await w.drain()
        except (ConnectionError, OSError):
            return


def _consume(f: asyncio.Future[Any]) -> None:
    """Retrieve a finished drain's outcome (a connection reset after the relay moved on is expected)."""
    if not f.cancelled():
        f.exception()


def _norm_origin(o: str) -> str:
    return o.strip().rstrip("/").lower()


def _peer(p: Any) -> str:
    return f"{p[0]}:{p[1]}" if isinstance(p, tuple) and len(p) >= 2 else str(p)


def _parse_head(head: bytes) -> dict[str, str]:
    lines = head.decode("latin-1").split("\r\n")
    out: dict[str, str] = {}
    for ln in lines[1:]:
        if ":" in ln:
            k, v = ln.split(":", 1)
            k = k.strip().lower()
            out[k] = f"{out[k]}, {v.strip()}" if k in out else v.strip()
    return out


async def _respond(writer: asyncio.StreamWriter, status: int, line: str) -> None:
    reason = {400: "Bad Request", 403: "Forbidden", 503: "Service Unavailable"}.get(status, "Error")
    body = (line + "\n").encode()
    writer.write(f"HTTP/1.1 {status} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\n"
                 f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode() + body)
    try:
        await asyncio.wait_for(writer.drain(), 5.0)
    except (asyncio.TimeoutError, ConnectionError):
        pass


# ------------------------------------------------------------------------------------------- viewer
class _Subscriptions:
    """The SDK's ServerListener: remembers which topics have subscribers; flags new trajectory ones."""

    def __init__(self) -> None:
        self.cv = threading.Condition()
        self.counts: dict[str, int] = {}
        self.traj_resend = threading.Event()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.cv:
            self.counts[channel.topic] = self.counts.get(channel.topic, 0) + 1
            self.cv.notify_all()
        if channel.topic == TOPIC_TRAJ:
            self.traj_resend.set()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.cv:
            self.counts[channel.topic] = max(0, self.counts.get(channel.topic, 0) - 1)
            self.cv.notify_all()


class FoxgloveViewer:
    """Consumer of the live pipeline serving a Foxglove WebSocket (``port=0``: a free port, see ``.port``).

    ``allow_origins``: browser origins accepted besides Foxglove's (``"*"``: any); ``max_clients``:
    client cap; ``backlog``: messages queued per client before the oldest is dropped; ``traj_chunk``:
    poses per trajectory line strip (the most a frame re-sends); ``static_tf_every``: seconds between
    re-sends of the static ``map`` -> ``world`` transform (for clients that connect later).
    """

    name = "viewer"
    wants_frames = True
    wants_snapshots = True

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, image_hz: float = 10.0,
                 max_points: int = 150_000, jpeg_quality: int = 80, allow_origins: Sequence[str] = (),
                 max_clients: int = DEFAULT_MAX_CLIENTS, backlog: int = DEFAULT_BACKLOG, traj_chunk: int = 64,
                 static_tf_every: float = 1.0, stall_timeout: float = 30.0, mesh_blocks: int = 32) -> None:
        if traj_chunk < 2:
            raise ViewerError(f"traj_chunk must be >= 2, got {traj_chunk}")
        if backlog < 1:
            raise ViewerError(f"the viewer's per-client backlog must be >= 1, got {backlog}")
        self.host = host
        self.requested_port = port
        self.image_hz = image_hz
        self.max_points = max_points
        self.jpeg_quality = jpeg_quality
        self.allow_origins = tuple(allow_origins)
        self.max_clients = max_clients
        self.backlog = backlog
        self.traj_chunk = traj_chunk
        self.static_tf_every = static_tf_every
        self.stall_timeout = stall_timeout
        self.server: Any = None
        self.gate: ViewerGate | None = None
        self.port: int | None = None
        self.subs = _Subscriptions()
        self._points3: list[Any] = []  # one cached foxglove Point3 per pose of the trajectory
        self._strips: list[Any] = []  # finished trajectory strips (SceneEntity), kept for new subscribers
        self._last_image = 0.0
        self._last_static = -np.inf
        self._R_map_world: np.ndarray | None = None
        self._last_stamp = 0
        self._gate_info: dict[str, Any] | None = None
        from profusion_live.pipeline.mesh_stream import MeshStreamer

        self.mesh = MeshStreamer(max_blocks=mesh_blocks)
        self.sent = {"pose": 0, "images": 0, "points": 0, "trajectory_strips": 0, "trajectory_resends": 0,
                     "mesh_blocks": 0, "mesh_messages": 0}

    # -- lifecycle ----------------------------------------------------------------------------
    def start(self) -> None:
        if self.server is not None:
            return
        try:
            import foxglove
            import foxglove.channels as ch
        except ImportError as e:  # pragma: no cover - foxglove-sdk is a dependency
            raise ViewerError("the live viewer needs foxglove-sdk (pip install foxglove-sdk); "
                              "or run with --no-viewer") from e
        if not is_loopback(self.host):
            log.warning("\n%s\nLIVE VIEWER ON %s:%s, NOT THIS MACHINE ONLY: anyone who can reach this address can "
                        "watch the camera (the stream is neither encrypted nor authenticated). Use --host 127.0.0.1 "
                        "and an SSH tunnel (ssh -L 8765:127.0.0.1:8765 ...) unless this network is trusted.\n%s",
                        "!" * 100, self.host, self.requested_port, "!" * 100)
        self.ctx = foxglove.Context()  # our own context: no other sink (e.g. an MCAP file) gets these
        backend_host = _private_loopback()
        try:
            try:
                self.server = foxglove.start_server(name="profusion live", host=backend_host, port=0,
                                                    context=self.ctx, server_listener=cast(Any, self.subs),
                                                    message_backlog_size=self.backlog)
            except Exception:  # noqa: BLE001 - a system without 127/8 routing: the plain loopback
                backend_host = "127.0.0.1"
                self.server = foxglove.start_server(name="profusion live", host=backend_host, port=0,
                                                    context=self.ctx, server_listener=cast(Any, self.subs),
                                                    message_backlog_size=self.backlog)
        except Exception as e:
            raise ViewerError(f"could not start the live viewer's Foxglove server: {e}") from e
        try:
            self.gate = ViewerGate(self.host, self.requested_port, (backend_host, int(self.server.port)),
                                   allow_origins=self.allow_origins, max_clients=self.max_clients,
                                   stall_timeout=self.stall_timeout).start()
        except BaseException:
            self.server.stop()
            self.server = None
            raise
        self.port = self.gate.port
        c = self.ctx
        self.ch_color = ch.CompressedImageChannel(TOPIC_COLOR, context=c)
        self.ch_depth = ch.RawImageChannel(TOPIC_DEPTH, context=c)
        self.ch_calib = ch.CameraCalibrationChannel(TOPIC_CALIB, context=c)
        self.ch_tf = ch.FrameTransformChannel(TOPIC_TF, context=c)
        self.ch_pose = ch.PoseInFrameChannel(TOPIC_POSE, context=c)
        self.ch_traj = ch.SceneUpdateChannel(TOPIC_TRAJ, context=c)
        self.ch_points = ch.PointCloudChannel(TOPIC_POINTS, context=c)
        self.ch_mesh = ch.SceneUpdateChannel(TOPIC_MESH, context=c)
        log.info("live viewer: Foxglove WebSocket on ws://%s:%d (Foxglove app: Open connection; subprotocol %s; "
                 "at most %d clients)", self.host, self.port, SUBPROTOCOL, self.max_clients)

    def close(self) -> None:
        try:
            if self.gate is not None:
                self.gate.stop()
                self._gate_info = self.gate.info()  # for the report written after the run
        finally:
            self.gate = None
            if self.server is not None:
                try:
                    self.server.stop()
                finally:
                    self.server = None

    def info(self) -> dict[str, Any]:
        out: dict[str, Any] = {"host": self.host, "port": self.port, "sent": dict(self.sent),
                               "trajectory_poses": len(self._points3)}
        gi = self.gate.info() if self.gate is not None else self._gate_info
        if gi is not None:
            out["clients"] = gi
        return out

    def wait_subscribed(self, topics: Iterable[str], timeout: float = 10.0) -> bool:
        """Wait until every topic in ``topics`` has a subscriber (tests, benchmarks)."""
        want = set(topics)
        with self.subs.cv:
            return self.subs.cv.wait_for(lambda: all(self.subs.counts.get(t, 0) > 0 for t in want), timeout)

    # -- messages -----------------------------------------------------------------------------
    @staticmethod
    def _ts(ns: int) -> Any:
        from foxglove.messages import Timestamp

        ns = max(0, int(ns))
        return Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)

    @staticmethod
    def _pose(T: np.ndarray) -> Any:
        from foxglove.messages import Pose, Quaternion, Vector3

        x, y, z, w = rot_to_quat(T[:3, :3])
        return Pose(position=Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                    orientation=Quaternion(x=x, y=y, z=z, w=w))

    def preload_trajectory(self, poses: Iterable[np.ndarray]) -> None:
        """Append poses to the trajectory without sending anything (benchmarks: a long scan's state)."""
        from foxglove.messages import Point3

        for T in poses:
            self._points3.append(Point3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])))
        while len(self._points3) - len(self._strips) * self.traj_chunk > self.traj_chunk:
            self._strips.append(self._strip(len(self._strips), 0))

    def _strip(self, k: int, stamp: int) -> Any:
        """Trajectory strip ``k``: poses [k*chunk, (k+1)*chunk] (one shared with the next strip)."""
        from foxglove.messages import Color, LinePrimitive, SceneEntity

        n = self.traj_chunk
        pts = self._points3[k * n: (k + 1) * n + 1]
        line = LinePrimitive(points=pts, thickness=3.0, scale_invariant=True,
                             color=Color(r=0.1, g=0.8, b=0.2, a=1.0))
        return SceneEntity(timestamp=self._ts(stamp), frame_id=WORLD, id=f"trajectory-{k}", lines=[line])

    def _map_tf(self, frame: RGBDFrame, T: np.ndarray, stamp: int) -> None:
        from foxglove.messages import FrameTransform, Quaternion, Vector3

        if self._R_map_world is None:
            up = up_from_imu(frame)
            self._R_map_world = map_from_world(T[:3, :3], up)
            log.info("live viewer: map -> world from %s", "the IMU's gravity" if up is not None else
                     "the first camera's y-down axis (no IMU)")
            x, y, z, w = rot_to_quat(self._R_map_world)
            self._map_q = Quaternion(x=x, y=y, z=z, w=w)
        now = time.monotonic()
        if now - self._last_static >= self.static_tf_every:
            self._last_static = now
            self.ch_tf.log(FrameTransform(timestamp=self._ts(stamp), parent_frame_id=MAP, child_frame_id=WORLD,
                                          translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=self._map_q),
                           log_time=stamp)

    def on_frame(self, frame: RGBDFrame, result: Any) -> None:
        from foxglove.messages import FrameTransform, Point3, Pose, PoseInFrame, Quaternion, Vector3

        T = np.asarray(result.pose, dtype=np.float64)
        stamp = frame_stamp_ns(frame)
        self._last_stamp = stamp
        ts = self._ts(stamp)
        # converted once, shared by /tf, /scan/pose and the trajectory
        tx, ty, tz = float(T[0, 3]), float(T[1, 3]), float(T[2, 3])
        x, y, z, w = rot_to_quat(T[:3, :3])
        pos, rot = Vector3(x=tx, y=ty, z=tz), Quaternion(x=x, y=y, z=z, w=w)
        self._points3.append(Point3(x=tx, y=ty, z=tz))
        if self.ch_tf.has_sinks():
            self._map_tf(frame, T, stamp)
            self.ch_tf.log(FrameTransform(timestamp=ts, parent_frame_id=WORLD, child_frame_id=CAMERA,
                                          translation=pos, rotation=rot), log_time=stamp)
        if self.ch_pose.has_sinks():
            self.ch_pose.log(PoseInFrame(timestamp=ts, frame_id=WORLD, pose=Pose(position=pos, orientation=rot)),
                             log_time=stamp)
            self.sent["pose"] += 1
        self._trajectory(stamp)
        now = time.monotonic()
        if self.image_hz > 0 and now - self._last_image >= 1.0 / self.image_hz:
            self._last_image = now
            self._images(frame, ts, stamp)

    def _trajectory(self, stamp: int) -> None:
        from foxglove.messages import SceneUpdate

        n = self.traj_chunk
        # strips that are complete (chunk + 1 points) are final: keep them for later subscribers
        while len(self._points3) - len(self._strips) * n > n:
            self._strips.append(self._strip(len(self._strips), stamp))
        if not self.ch_traj.has_sinks():
            return
        entities = []
        if self.subs.traj_resend.is_set():  # somebody new: all finished strips once (rare, not per frame)
            self.subs.traj_resend.clear()
            entities.extend(self._strips)
            self.sent["trajectory_resends"] += 1
        elif self._strips and len(self._points3) - len(self._strips) * n == 1:
            entities.append(self._strips[-1])  # the strip that just closed, in its final form
        entities.append(self._strip(len(self._strips), stamp))  # the open strip: at most chunk + 1 points
        self.ch_traj.log(SceneUpdate(entities=entities), log_time=stamp)
        self.sent["trajectory_strips"] += len(entities)

    def _images(self, frame: RGBDFrame, ts: Any, stamp: int) -> None:
        from foxglove.messages import CameraCalibration, CompressedImage, RawImage

        intr = frame.intrinsics
        if self.ch_calib.has_sinks():
            K = [intr.fx, 0.0, intr.cx, 0.0, intr.fy, intr.cy, 0.0, 0.0, 1.0]
            P = [intr.fx, 0.0, intr.cx, 0.0, 0.0, intr.fy, intr.cy, 0.0, 0.0, 0.0, 1.0, 0.0]
            self.ch_calib.log(CameraCalibration(timestamp=ts, frame_id=CAMERA, width=int(intr.width),
                                                height=int(intr.height), distortion_model="plumb_bob",
                                                D=list(intr.dist) or [0.0] * 5, K=K,
                                                R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], P=P), log_time=stamp)
        if frame.color is not None and self.ch_color.has_sinks():
            import cv2

            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(frame.color[..., ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
            if ok:
                self.ch_color.log(CompressedImage(timestamp=ts, frame_id=CAMERA, data=buf.tobytes(), format="jpeg"),
                                  log_time=stamp)
                self.sent["images"] += 1
        if self.ch_depth.has_sinks():
            d = frame.depth
            mm = np.clip(np.nan_to_num(d * 1000.0, nan=0.0), 0, 65535).astype("<u2")
            self.ch_depth.log(RawImage(timestamp=ts, frame_id=CAMERA, width=int(d.shape[1]), height=int(d.shape[0]),
                                       encoding="16UC1", step=int(d.shape[1]) * 2, data=mm.tobytes()),
                              log_time=stamp)

    def on_snapshot(self, snap: Any) -> None:
        if self.ch_mesh.has_sinks():
            self._mesh(snap)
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
        stamp = getattr(snap, "stamp_ns", None)
        stamp = int(stamp) if stamp is not None else self._last_stamp  # the latest frame's time
        self.ch_points.log(PointCloud(timestamp=self._ts(stamp), frame_id=WORLD, pose=self._pose(np.eye(4)),
                                      point_stride=16, fields=fields, data=buf.tobytes()), log_time=stamp)
        self.sent["points"] += 1

    def _mesh(self, snap: Any) -> None:
        """Changed blocks of the map as triangle meshes (``/scan/mesh``), one SceneEntity per block."""
        from foxglove.messages import Color, Point3, SceneEntity, SceneUpdate, TriangleListPrimitive

        stamp = getattr(snap, "stamp_ns", None)
        stamp = int(stamp) if stamp is not None else self._last_stamp
        ents: list[Any] = []
        size = 0

        def flush() -> None:
            nonlocal ents, size
            if ents:
                self.ch_mesh.log(SceneUpdate(entities=ents), log_time=stamp)
                self.sent["mesh_blocks"] += len(ents)
                self.sent["mesh_messages"] += 1
                log.debug("mesh message %d: %d entities", self.sent["mesh_messages"], len(ents))
            ents, size = [], 0

        for (i, j, k), m in self.mesh.update(snap):
            tris = []
            if not m.is_empty:
                pts = [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in m.vertices.tolist()]
                cols = [Color(r=r / 255.0, g=g / 255.0, b=b / 255.0, a=1.0) for r, g, b in m.colors.tolist()]
                tris = [TriangleListPrimitive(pose=self._pose(np.eye(4)), points=pts, colors=cols,
                                              indices=m.faces.reshape(-1).tolist())]
            ents.append(SceneEntity(timestamp=self._ts(stamp), frame_id=WORLD, id=f"mesh-{i}-{j}-{k}", triangles=tris))
            size += len(m.vertices)
            if size >= MESH_MSG_VERTICES:  # bounded messages: ~0.5 MB each, never one huge update
                flush()
        flush()
