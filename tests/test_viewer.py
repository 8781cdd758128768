"""The Foxglove live viewer with real WebSocket clients: constant per-frame cost, one time base, z-up map,
origin check, client cap, bounded memory with stalled clients, replay pacing without timestamps."""
from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import seven_scenes_folder

from profusion_live.capture.source import make_frame
from profusion_live.frame import Intrinsics

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

from profusion_live.pipeline import viewer as V
from profusion_live.pipeline.viewer import FoxgloveViewer

ALL_TOPICS = (V.TOPIC_COLOR, V.TOPIC_DEPTH, V.TOPIC_CALIB, V.TOPIC_TF, V.TOPIC_POSE, V.TOPIC_TRAJ, V.TOPIC_POINTS)


class Client:
    """A real WebSocket client on its own thread: subscribes to ``topics`` and collects every message
    as (topic, log_time_ns, payload). ``stalled``: after subscribing it reads nothing more."""

    def __init__(self, port: int, topics=ALL_TOPICS, *, origin: str | None = None, stalled: bool = False) -> None:
        self.port, self.topics, self.origin, self.stalled = port, tuple(topics), origin, stalled
        self.msgs: list[tuple[str, int, bytes]] = []
        self.cv = threading.Condition()
        self.ready = threading.Event()
        self.error: BaseException | None = None
        self._stop: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)

    def start(self) -> Client:
        self.thread.start()
        assert self.ready.wait(20), "client did not connect"
        if self.error is not None:
            raise self.error
        return self

    async def _main(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        hdr = {"Origin": self.origin} if self.origin else None
        try:
            async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=[V.SUBPROTOCOL],
                                          additional_headers=hdr, max_size=None, max_queue=2,
                                          close_timeout=0.5) as ws:
                chans: dict[str, dict] = {}
                while not set(self.topics) <= chans.keys():
                    m = json.loads(await asyncio.wait_for(ws.recv(), 20))
                    if m["op"] == "advertise":
                        chans.update({c["topic"]: c for c in m["channels"]})
                subs = {i + 1: t for i, t in enumerate(self.topics)}
                await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": i, "channelId": chans[t]["id"]} for i, t in subs.items()]}))
                self.ready.set()
                if self.stalled:
                    await self._stop.wait()
                    return
                rx = asyncio.ensure_future(self._read(ws, subs))
                await self._stop.wait()
                rx.cancel()
        except BaseException as e:  # noqa: BLE001 - reported to the test thread
            self.error = e
            self.ready.set()

    async def _read(self, ws, subs) -> None:
        async for msg in ws:
            if isinstance(msg, str) or msg[0] != 1:
                continue
            _, sub, log_ns = struct.unpack_from("<BIQ", msg)
            with self.cv:
                self.msgs.append((subs[sub], log_ns, msg[13:]))
                self.cv.notify_all()

    def wait_for(self, pred, timeout: float = 20.0) -> bool:
        with self.cv:
            return self.cv.wait_for(lambda: pred(self.msgs), timeout)

    def close(self) -> None:
        self.stop()
        self.thread.join(10)

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop just finished
                pass


def _frame(i: int, w: int = 64, h: int = 48, stamp_ns: int | None = None, **meta):
    rng = np.random.default_rng(i)
    depth = rng.uniform(0.5, 3.0, (h, w)).astype(np.float32)
    color = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    intr = Intrinsics(0.8 * w, 0.8 * w, w / 2, h / 2, w, h)
    if stamp_ns is not None:
        meta["stamp_ns"] = stamp_ns
    return make_frame(i, depth, color, intr, device_ts_ns=1_000_000_000 + i * 33_333_333, **meta)


class _Res:
    def __init__(self, pose):
        self.pose = pose


def _pose(i: int) -> np.ndarray:
    T = np.eye(4)
    a = 0.01 * i
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[:3, 3] = [0.001 * i, 0.0, 0.002 * i]
    return T


@pytest.fixture
def viewers():
    made: list[FoxgloveViewer] = []

    def make(**kw) -> FoxgloveViewer:
        v = FoxgloveViewer(port=0, **kw)
        v.start()
        made.append(v)
        return v

    yield make
    for v in made:
        v.close()


def _connect_status(port: int, *, origin: str | None = None, protocol: str = V.SUBPROTOCOL):
    """HTTP status of a handshake (101 = accepted) and the response body."""
    async def go():
        hdr = {"Origin": origin} if origin else None
        try:
            async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[protocol],
                                          additional_headers=hdr) as ws:
                json.loads(await asyncio.wait_for(ws.recv(), 10))  # serverInfo: really connected
                return 101, b""
        except websockets.exceptions.InvalidStatus as e:
            return e.response.status_code, e.response.body or b""
    return asyncio.run(go())


# ------------------------------------------------------------------------------------------- safety
def test_origin_check_and_subprotocol_message(viewers):
    v = viewers()
    assert v.host == "127.0.0.1" and v.port != v.server.port  # clients reach the SDK only through the gate
    assert _connect_status(v.port)[0] == 101  # no Origin: a non-browser client
    assert _connect_status(v.port, origin="https://app.foxglove.dev")[0] == 101
    status, body = _connect_status(v.port, origin="https://evil.example")
    assert status == 403 and b"evil.example" in body and b"--viewer-allow-origin" in body
    status, body = _connect_status(v.port, protocol="foxglove.websocket.v1")
    assert status == 400 and b"foxglove.sdk.v1" in body
    assert v.gate.refused["origin"] == 1 and v.gate.refused["subprotocol"] == 1
    v.close()
    assert v.info()["clients"]["refused"]["origin"] == 1  # the report, written after the run, keeps the counts

    wide = viewers(allow_origins=["http://localhost:3000"])
    assert _connect_status(wide.port, origin="http://localhost:3000")[0] == 101
    assert _connect_status(wide.port, origin="http://localhost:3001")[0] == 403
    assert _connect_status(viewers(allow_origins=["*"]).port, origin="https://evil.example")[0] == 101


def test_client_cap(viewers):
    v = viewers(max_clients=2)
    a, b = Client(v.port, [V.TOPIC_POSE]).start(), Client(v.port, [V.TOPIC_POSE]).start()
    try:
        assert v.gate.wait_active(2)
        status, body = _connect_status(v.port)
        assert status == 503 and b"2 client" in body
        a.close()
        assert v.gate.wait_active(1)  # the slot frees when a client leaves
        assert _connect_status(v.port)[0] == 101
    finally:
        a.close()
        b.close()
    assert v.gate.refused["clients"] == 1


def test_non_loopback_host_warns_loudly(caplog):
    v = FoxgloveViewer(host="0.0.0.0", port=0)
    with caplog.at_level("WARNING", logger="profusion_live.pipeline.viewer"):
        v.start()
    try:
        warned = [r for r in caplog.records if "NOT THIS MACHINE ONLY" in r.getMessage()]
        assert len(warned) == 1 and "0.0.0.0" in warned[0].getMessage()
    finally:
        v.close()
    assert V.is_loopback("127.0.0.1") and V.is_loopback("::1") and V.is_loopback("localhost")
    assert not V.is_loopback("0.0.0.0") and not V.is_loopback("192.168.1.2")


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * __import__("os").sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not Path("/proc/self/statm").exists(), reason="RSS read from /proc")
def test_memory_bounded_with_four_stalled_clients(viewers):
    v = viewers(image_hz=float("inf"), backlog=16)
    clients = [Client(v.port, stalled=True).start() for _ in range(4)]
    try:
        assert v.wait_subscribed(ALL_TOPICS)
        fr = [_frame(i, 320, 240) for i in range(8)]  # each frame: ~150 KB depth + JPEG per client
        for i in range(60):
            v.on_frame(fr[i % 8], _Res(_pose(i)))
        base = _rss_bytes()
        n = 600  # unbounded queues would hold 4 x 540 x ~190 KB = ~400 MB more
        for i in range(60, 60 + n):
            v.on_frame(fr[i % 8], _Res(_pose(i)))
        grown = _rss_bytes() - base
        assert v.sent["images"] == 60 + n
        assert grown < 64 * 2**20, f"RSS grew {grown / 2**20:.0f} MiB with 4 stalled clients"
        assert v.gate.active == 4  # stalled, not dropped (they would be after stall_timeout)
    finally:
        for c in clients:
            c.stop()
        for c in clients:
            c.close()


def test_stalled_client_is_disconnected_after_stall_timeout(viewers):
    v = viewers(image_hz=float("inf"), backlog=16, stall_timeout=0.5)
    c = Client(v.port, stalled=True).start()
    try:
        assert v.wait_subscribed(ALL_TOPICS) and v.gate.wait_active(1)
        fr = [_frame(i, 320, 240) for i in range(4)]
        for i in range(3000):  # until the socket buffers are full and the relay gives up on the client
            v.on_frame(fr[i % 4], _Res(_pose(i)))
            if v.gate.wait_active(0, timeout=0.01):
                break
        assert v.gate.active == 0 and v.gate.stalled == 1
        assert _connect_status(v.port)[0] == 101  # its slot is free again
    finally:
        c.close()


# ------------------------------------------------------------------------------------------- cost
def _traj_points(payload: bytes) -> int:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    m = SceneUpdate()
    m.ParseFromString(payload)
    return sum(len(ln.points) for e in m.entities for ln in e.lines)


def test_per_frame_cost_independent_of_trajectory_length(viewers):
    topics = (V.TOPIC_TF, V.TOPIC_POSE, V.TOPIC_TRAJ)
    short, long_ = viewers(image_hz=0, backlog=4096), viewers(image_hz=0, backlog=4096)  # no drops here
    short.preload_trajectory(_pose(i) for i in range(100))
    long_.preload_trajectory(_pose(i) for i in range(10_000))
    cs, cl = Client(short.port, topics).start(), Client(long_.port, topics).start()
    try:
        assert short.wait_subscribed(topics) and long_.wait_subscribed(topics)
        fr = _frame(0)
        for v in (short, long_):  # the first frame after a subscription sends every finished strip once
            v.on_frame(fr, _Res(_pose(0)))
        times: dict[int, list[float]] = {id(short): [], id(long_): []}
        for i in range(1, 121):
            for v in ((short, long_) if i % 2 else (long_, short)):  # interleaved: same machine load
                t0 = time.perf_counter()
                v.on_frame(fr, _Res(_pose(i)))
                times[id(v)].append(time.perf_counter() - t0)
        med_s, med_l = np.median(times[id(short)]), np.median(times[id(long_)])
        assert med_l < 2 * med_s, f"per-frame build: {med_s * 1e3:.3f} ms at 100 poses, {med_l * 1e3:.3f} at 10000"
        for c in (cs, cl):
            assert c.wait_for(lambda m: sum(t == V.TOPIC_TRAJ for t, _, _ in m) >= 121)
        for c, n0 in ((cs, 100), (cl, 10_000)):
            traj = [_traj_points(p) for t, _, p in c.msgs if t == V.TOPIC_TRAJ]
            assert traj[0] >= n0  # the late subscriber got the whole path once
            assert max(traj[1:]) <= 2 * (short.traj_chunk + 1)  # then never more than the open strip (+ closed one)
    finally:
        cs.close()
        cl.close()
    assert long_.info()["trajectory_poses"] == 10_000 + 121


def test_trajectory_strips_join_into_the_whole_path(viewers):
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    v = viewers(image_hz=0, traj_chunk=8, backlog=4096)
    c = Client(v.port, [V.TOPIC_TRAJ]).start()
    try:
        assert v.wait_subscribed([V.TOPIC_TRAJ])
        for i in range(30):
            v.on_frame(_frame(i), _Res(_pose(i)))
        assert c.wait_for(lambda m: len(m) >= 30)
        ents: dict[str, list] = {}
        for _, _, p in c.msgs:  # the client keeps the last version of each entity id, like Foxglove's 3D panel
            m = SceneUpdate()
            m.ParseFromString(p)
            for e in m.entities:
                ents[e.id] = [(q.x, q.y, q.z) for q in e.lines[0].points]
    finally:
        c.close()
    path = []
    for k in range(len(ents)):
        pts = ents[f"trajectory-{k}"]
        path.extend(pts if k == 0 else pts[1:])  # consecutive strips share one pose
    assert np.allclose(path, [_pose(i)[:3, 3] for i in range(30)])


# ------------------------------------------------------------------------------------------- z-up
def test_map_from_world_is_z_up():
    R = V.map_from_world(np.eye(3))  # no IMU: camera y down -> map z up, camera forward -> map +y
    assert np.allclose(R, [[1, 0, 0], [0, 0, 1], [0, -1, 0]])
    assert np.isclose(np.linalg.det(R), 1.0)
    # a camera pitched 30 deg down, gravity measured by its accelerometer (a resting one reads +g up)
    a = np.deg2rad(30)
    R_world_cam = np.eye(3)
    up_cam = np.array([0.0, -np.cos(a), -np.sin(a)])  # up, in the pitched camera's axes
    samples = [{"t_ns": k, "kind": "accel", "x": 9.81 * up_cam[0], "y": 9.81 * up_cam[1], "z": 9.81 * up_cam[2]}
               for k in range(5)] + [{"t_ns": 0, "kind": "gyro", "x": 0.0, "y": 0.0, "z": 0.0}]
    f = _frame(0, imu=samples)
    up = V.up_from_imu(f)
    assert np.allclose(up, up_cam)
    R = V.map_from_world(R_world_cam, up)
    assert np.allclose(R @ (R_world_cam @ up_cam), [0, 0, 1])  # gravity points down the map's z
    assert np.isclose(np.linalg.det(R), 1.0) and np.allclose(R @ R.T, np.eye(3))
    assert V.up_from_imu(_frame(0, imu=samples[:2])) is None  # too few samples: no IMU up


# ------------------------------------------------------------------------------------------- time base
def test_one_time_base_across_channels_and_upright_map(viewers, tmp_path):
    from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from test_live import fast_cfg

    from profusion_live.capture.replay import DatasetSource
    from profusion_live.pipeline.live import LiveOptions, LivePipeline

    seq = seven_scenes_folder(tmp_path / "kitchen", 2)  # no timestamps (frame indices): synthetic clock, 30 FPS
    v = viewers(image_hz=float("inf"))
    src = DatasetSource(seq, max_frames=2)
    src.open()
    assert not src.ds.has_timestamps
    c = Client(v.port).start()
    # the pipeline closes its consumers when the replay ends, possibly before the client has read everything
    # (a fast machine): keep the viewer open until the client has it; the fixture closes it afterwards
    close_viewer, v.close = v.close, lambda: None
    try:
        assert v.wait_subscribed(ALL_TOPICS)
        pipe = LivePipeline(src, fast_cfg(), layout=src.ds.layout, progress=False, consumers=[v],
                            options=LiveOptions(mode="replay", snapshot_every=1e-6))
        pipe.run()
        res = pipe.rec.results
        assert len(res) == 2
        assert c.wait_for(lambda m: sum(t == V.TOPIC_POSE for t, _, _ in m) == 2 and
                          any(t == V.TOPIC_POINTS for t, _, _ in m))
    finally:
        c.close()
        v.close = close_viewer
    period = round(1e9 / 30)
    frame_stamps = {r.index * period for r in res}
    decode = {V.TOPIC_POSE: PoseInFrame, V.TOPIC_TF: FrameTransform, V.TOPIC_POINTS: PointCloud,
              V.TOPIC_DEPTH: RawImage}
    seen = set()
    for topic, log_ns, payload in c.msgs:
        assert log_ns in frame_stamps, (topic, log_ns)  # every channel's log time is a frame's capture time
        if topic in decode:
            m = decode[topic]()
            m.ParseFromString(payload)
            assert m.timestamp.seconds * 10**9 + m.timestamp.nanos == log_ns, topic  # header = log time
        seen.add(topic)
    assert seen == set(ALL_TOPICS)
    tfs = [FrameTransform.FromString(p) for t, _, p in c.msgs if t == V.TOPIC_TF]
    static = [m for m in tfs if m.parent_frame_id == "map"]
    assert static and static[0].child_frame_id == "world"
    q = static[0].rotation  # no IMU: R_map_world turns camera y-down to z-up, -90 deg about x
    assert np.allclose([q.x, q.y, q.z, q.w], [-np.sin(np.pi / 4), 0, 0, np.cos(np.pi / 4)], atol=1e-9)
    cams = [m for m in tfs if m.child_frame_id == "camera_color"]  # the recordings' frame name
    assert [m.parent_frame_id for m in cams] == ["world"] * 2
    assert np.allclose([cams[-1].translation.x, cams[-1].translation.y, cams[-1].translation.z],
                       res[-1].pose[:3, 3])
    assert pipe.rec.trajectory()[0].tolist() == [float(r.index) for r in res]  # outputs keep the dataset's time
    # one frame tree (issue: Foxglove places everything): every frame_id used is connected to world
    parent = {m.child_frame_id: m.parent_frame_id for m in tfs}
    used = set()
    for topic, _, payload in c.msgs:
        if topic in (V.TOPIC_POSE, V.TOPIC_POINTS, V.TOPIC_DEPTH):
            m = decode[topic]()
            m.ParseFromString(payload)
            used.add(m.frame_id)
    assert used == {"world", "camera_color"}
    assert parent["camera_color"] == "world" and parent["world"] == "map"


def test_stamp_prefers_synthetic_clock_then_capture_time():
    assert V.frame_stamp_ns(_frame(3, stamp_ns=100)) == 100
    assert V.frame_stamp_ns(_frame(3)) == 1_000_000_000 + 3 * 33_333_333


# ------------------------------------------------------------------------------------------- pacing
class _FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0
        self.slept: list[float] = []

    def monotonic(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        self.slept.append(s)
        self.t += s


def test_replay_without_timestamps_paced_at_declared_fps(monkeypatch, tmp_path):
    from profusion_live.capture import replay
    from profusion_live.capture.convert import convert_dataset
    from profusion_live.capture.replay import DatasetSource

    seq = seven_scenes_folder(tmp_path / "kitchen", 4)
    rec = tmp_path / "k.mcap"
    convert_dataset(seq, rec, max_frames=4)
    for path in (seq, rec):  # the folder and its recording: frame numbers are not seconds
        clock = _FakeClock()
        monkeypatch.setattr(replay, "time", clock)
        src = DatasetSource(path, realtime=True)
        with src:
            frames = [src.read(1.0) for _ in range(4)]
        assert src.metadata.fps == 30.0
        assert np.isclose(clock.t - 1000.0, 3 / 30.0), (path, clock.slept)  # 4 frames span 3 periods, not 3 s
        assert [f.meta["stamp_ns"] for f in frames] == [f.index * round(1e9 / 30) for f in frames]
        assert [f.timestamp for f in frames] == [float(f.index) for f in frames]  # ground truth's time base


def test_mesh_streams_incrementally_and_grows(viewers):
    """/scan/mesh: SceneUpdates of per-block triangle meshes; only changed blocks are re-sent; the shown vertex
    count grows as the scan goes on; the union of the blocks is the whole map's mesh (same faces)."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
    from test_live import fast_cfg

    from conftest import shared_seq
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.live import MapSnapshot
    from profusion_live.pipeline.reconstruct import Reconstruction

    v = viewers(mesh_blocks=10_000)
    c = Client(v.port, topics=(V.TOPIC_MESH,)).start()
    cfg = fast_cfg().with_overrides(volume={"voxel_size": 0.02, "dims": (128, 128, 128)})
    rec = Reconstruction(cfg, "tum")
    try:
        assert v.wait_subscribed((V.TOPIC_MESH,))
        for f in open_dataset(shared_seq("tum_fr1_desk_first9"), max_frames=5):
            res = rec.step(f)
            v.on_snapshot(MapSnapshot.of(rec.volume, res.index, res.pose))  # what the pipeline's consumer does
        n_msgs = v.sent["mesh_messages"]
        assert n_msgs >= 3 and v.sent["mesh_blocks"] > 0
        assert c.wait_for(lambda m: len(m) >= n_msgs, timeout=120), (len(c.msgs), n_msgs)
    finally:
        c.close()
    shown: dict[str, tuple[int, int]] = {}
    totals, resent = [], []
    for _, _, p in c.msgs:
        upd = SceneUpdate.FromString(p)
        resent.append(len(upd.entities))
        for e in upd.entities:
            tri = e.triangles[0] if e.triangles else None
            shown[e.id] = (len(tri.points), len(tri.indices) // 3) if tri is not None else (0, 0)
        totals.append(sum(n for n, _ in shown.values()))
    assert totals[-1] > totals[0] > 0  # the mesh grows with the scan
    assert min(resent[1:]) < len(shown)  # later updates re-send only the changed blocks, not the whole map
    full = rec.volume.extract_mesh()
    faces = sum(f for _, f in shown.values())
    assert abs(faces - len(full.faces)) <= 0.01 * len(full.faces), (faces, len(full.faces))
