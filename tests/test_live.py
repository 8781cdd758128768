"""The threaded live pipeline: replay equals offline, stalls survived, SIGINT writes outputs, viewer streams."""
from __future__ import annotations

import asyncio
import json
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import shared_seq

from profusion_live.capture.replay import DatasetSource
from profusion_live.capture.source import RGBDSource, SourceMetadata, make_frame
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.errors import DeviceError
from profusion_live.eval.trajectory import ate
from profusion_live.pipeline.live import (
    Empty,
    FrameQueue,
    LiveOptions,
    LivePipeline,
    MapSnapshot,
    PipelineError,
    run_live,
)
from profusion_live.pipeline.reconstruct import Reconstruction

DESK = "tum_fr1_desk_first9"
REPO = Path(__file__).resolve().parents[1]


def fast_cfg():
    """Fewer RO iterations: these tests are about the threads, not the tracking accuracy."""
    return load_config(None).with_overrides(tracking={"iterations": 8})


# ------------------------------------------------------------------------------------------- queues
def test_frame_queue_latest_wins_and_blocking():
    q = FrameQueue(1, latest_wins=True)
    for i in range(5):
        assert q.put(i)
    assert q.dropped == 4 and q.get(0.01) == 4
    with pytest.raises(Empty):
        q.get(0.01)

    b = FrameQueue(2, latest_wins=False)
    b.put(0)
    b.put(1)
    stop = threading.Event()
    done = []
    t = threading.Thread(target=lambda: done.append(b.put(2, stop)))
    t.start()
    time.sleep(0.15)
    assert not done  # blocked: the queue is full
    assert b.get(0.1) == 0
    t.join(2)
    assert done == [True] and [b.get(0.1), b.get(0.1)] == [1, 2] and b.dropped == 0


# ------------------------------------------------------------------------------------------- replay
def test_replay_through_live_pipeline_equals_offline():
    seq = shared_seq(DESK)
    cfg = load_config(None)
    ds = open_dataset(seq, max_frames=6)
    off = Reconstruction(cfg, ds.layout)
    off.run(ds.iter_frames(), progress=False)

    pipe = LivePipeline(DatasetSource(open_dataset(seq, max_frames=6)), cfg, options=LiveOptions(mode="replay", replay_queue=2),
                        layout=ds.layout, progress=False)
    pipe.run()
    t0, p0 = off.trajectory()
    t1, p1 = pipe.rec.trajectory()
    assert len(p1) == len(p0) == 6
    assert np.array_equal(p0, p1), np.abs(p0 - p1).max()
    assert np.allclose(t0, t1, atol=1e-6, rtol=0)
    assert [r.state for r in pipe.rec.results] == [r.state for r in off.results]
    rep = pipe.report(groundtruth=ds.groundtruth())
    lv = rep["live"]
    assert lv["processed"] == lv["captured"] == 6 and lv["dropped"]["capture"] == 0
    assert lv["stop_reason"] == "end of stream"
    for stage in ("capture", "queue", "track", "e2e"):
        assert lv["stage_ms"][stage]["n"] == 6 and lv["stage_ms"][stage]["p95"] >= lv["stage_ms"][stage]["median"] > 0
    assert lv["fps"] > 0 and rep["ate"]["rmse_cm"] < 2.0
    # a map snapshot (bricks copied off the volume) meshes exactly like the volume itself
    snap = MapSnapshot.of(pipe.rec.volume, 0, np.eye(4))
    m_snap, m_vol = snap.mesh(), pipe.rec.volume.extract_mesh()
    assert len(m_vol.faces) > 10000
    assert np.array_equal(m_snap.vertices, m_vol.vertices) and np.array_equal(m_snap.faces, m_vol.faces)
    assert np.array_equal(m_snap.colors, m_vol.colors)


# ------------------------------------------------------------------------------------------- stalls
class FlakyCamera(RGBDSource):
    """A fake at the driver boundary: real frames at a camera's pace; after ``hang_after`` frames the
    device hangs (reads time out) until it has been closed and reopened, and no sooner than ``hang_s``."""

    def __init__(self, ds, period: float, hang_after: int, hang_s: float) -> None:
        super().__init__()
        self.frames = list(ds)
        self.t_exhausted: float | None = None
        self.period, self.hang_after, self.hang_s = period, hang_after, hang_s
        self.opens = 0
        self.i = 0
        self.hung_at: float | None = None
        self.reopened_since_hang = False
        self._next = 0.0

    def _open(self) -> SourceMetadata:
        self.opens += 1
        if self.hung_at is not None:
            self.reopened_since_hang = True
        f = self.frames[0]
        return SourceMetadata(backend="fake-sdk", model="FlakyCam", depth_intrinsics=f.intrinsics,
                              color_intrinsics=f.intrinsics)

    def _read(self, timeout: float):
        now = time.monotonic()
        if self.i == self.hang_after and self.hung_at is None:
            self.hung_at = now
        hung = self.hung_at is not None and self.i == self.hang_after
        if hung and not (self.reopened_since_hang and now - self.hung_at >= self.hang_s):
            time.sleep(timeout)
            return None
        if self.i >= len(self.frames):
            time.sleep(timeout)
            return None
        wait = self._next - now
        if wait > 0:
            time.sleep(min(wait, timeout))
            if wait > timeout:
                return None
        self._next = time.monotonic() + self.period
        f = self.frames[self.i]
        self.i += 1
        if self.i == len(self.frames):
            self.t_exhausted = time.monotonic()
        return make_frame(f.index, f.depth, f.color, f.intrinsics, device_ts_ns=int(f.timestamp * 1e9))


def test_source_stall_is_survived_with_the_map_kept():
    seq = shared_seq(DESK)
    ds = open_dataset(seq, max_frames=6)
    cam = FlakyCamera(ds, period=0.1, hang_after=3, hang_s=1.5)
    results = []
    pipe = LivePipeline(cam, fast_cfg(), layout=ds.layout, progress=False,
                        options=LiveOptions(mode="live", stall_timeout=0.6, reopen_interval=0.3, read_timeout=0.1),
                        on_result=results.append)
    vols = []
    pipe.on_result = lambda r: (results.append(r), vols.append((pipe.rec.volume, pipe.rec.volume.frames_integrated)))
    t_stop = threading.Timer(30.0, pipe.request_stop)  # safety net only
    t_stop.start()

    def stop_when_done():
        while cam.i < len(cam.frames) and not pipe._stop.is_set():
            time.sleep(0.05)
        time.sleep(1.5)  # let tracking take the last frame
        pipe.request_stop("test done")

    threading.Thread(target=stop_when_done, daemon=True).start()
    pipe.run()
    t_stop.cancel()
    lv = pipe.report()["live"]
    # stalls while the camera still had frames to give (after the last one it is silent: not the point here)
    stalls = [s for s in lv["stalls"] if s["start_s"] < cam.t_exhausted - pipe.stats.t_start - 0.05]
    assert len(stalls) == 1 and stalls[0]["seconds"] >= 1.4, lv["stalls"]
    assert lv["reopens"] >= 1 and cam.opens >= 2
    before = [r for r in results if r.index < ds.indices[3]]
    after = [r for r in results if r.index >= ds.indices[3]]
    assert before and after, [r.index for r in results]
    # the map was kept: same volume, more frames fused into it, and the frames after the stall track against it
    assert all(v is vols[0][0] for v, _ in vols)
    assert vols[-1][1] > vols[len(before) - 1][1]
    assert all(r.state == "tracked" for r in after), [r.state for r in after]
    gt_t, gt_p = ds.groundtruth()
    from profusion_live.eval.trajectory import ate
    t, p = pipe.rec.trajectory()
    assert ate(t, p, gt_t, gt_p).rmse_m < 0.03


class BrokenCamera(FlakyCamera):
    """Fails for good once two frames were tracked (``tracked`` is counted by the test)."""

    tracked = 0

    def _read(self, timeout: float):
        if self.i == 2:
            if self.tracked < 2:
                time.sleep(timeout)
                return None
            raise RuntimeError("USB transfer error (simulated)")
        return super()._read(timeout)


def test_worker_exception_stops_pipeline_and_writes_outputs(tmp_path):
    seq = shared_seq(DESK)
    ds = open_dataset(seq, max_frames=4)
    cam = BrokenCamera(ds, period=0.0, hang_after=99, hang_s=0)
    t0 = time.monotonic()
    with pytest.raises(PipelineError, match="capture stage failed.*USB transfer error"):
        run_live(cam, tmp_path, fast_cfg(), options=LiveOptions(mode="replay"), layout=ds.layout,
                 progress=False, on_result=lambda r: setattr(cam, "tracked", cam.tracked + 1))
    assert time.monotonic() - t0 < 30
    rep = json.loads((tmp_path / "report.json").read_text())
    assert "USB transfer error" in rep["live"]["error"]
    assert (tmp_path / "mesh.ply").is_file()
    assert len((tmp_path / "trajectory.txt").read_text().strip().splitlines()) == 2


def test_source_that_never_comes_back_gives_up_after_max_stall(tmp_path):
    seq = shared_seq(DESK)
    ds = open_dataset(seq, max_frames=2)
    cam = FlakyCamera(ds, period=0.0, hang_after=1, hang_s=1e9)
    with pytest.raises(PipelineError) as ei:
        run_live(cam, tmp_path, fast_cfg(), layout=ds.layout, progress=False,
                 options=LiveOptions(stall_timeout=0.2, reopen_interval=0.2, max_stall=1.0, read_timeout=0.1))
    assert isinstance(ei.value.__cause__, DeviceError) and "no frame" in str(ei.value)
    assert cam.opens >= 2 and (tmp_path / "trajectory.txt").is_file()


# ------------------------------------------------------------------------------------------- SIGINT
def _cli(args: list[str], out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "profusion_live.cli.main", *args, "--out", str(out)],
                            cwd=str(REPO), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _interrupt_when_mapping(proc: subprocess.Popen, out: Path, timeout: float = 60.0) -> str:
    t0 = time.monotonic()
    staged = out.with_name(out.name + ".partial")  # the set is written there until it is swapped in
    while not (staged / "live_mesh.ply").exists():  # the map exists: frames are being tracked
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() - t0 < timeout, "no live mesh snapshot appeared"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    try:
        text, _ = proc.communicate(timeout=40)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise AssertionError("the process did not exit after SIGINT")
    return text


def _check_outputs(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    assert rep["interrupted"] is True and rep["live"]["stop_reason"] == "interrupted"
    assert rep["frames"] >= 1
    lines = (out / "trajectory.txt").read_text().strip().splitlines()
    assert len(lines) == rep["frames"]
    assert (out / "mesh.ply").stat().st_size > 1000 and (out / "config.yaml").is_file()
    assert not list(out.glob("*.tmp"))
    return rep


def test_sigint_scan_writes_outputs(tmp_path):
    seq = shared_seq(DESK)
    out = tmp_path / "scan"
    rec = tmp_path / "session.mcap"
    proc = _cli(["scan", "--camera", f"replay:{seq}", "--loop", "--fps", "5", "--no-viewer", "--mesh-every", "0.3", "--iterations", "8",
                 "--record", str(rec), "-q"], out)
    text = _interrupt_when_mapping(proc, out)
    assert proc.returncode == 0, text
    rep = _check_outputs(out)
    assert rep["recording"]["written"] >= 1
    from profusion_live.capture.replay import McapDataset
    assert len(McapDataset(rec)) == rep["recording"]["written"]  # a finished, readable recording


def test_sigint_live_replay_writes_outputs(tmp_path):
    seq = shared_seq(DESK)
    out = tmp_path / "lr"
    proc = _cli(["live-replay", str(seq), "--realtime", "--speed", "0.03", "--mesh-every", "0.3", "--iterations", "8", "-q"], out)
    text = _interrupt_when_mapping(proc, out)
    assert proc.returncode == 130, text
    rep = _check_outputs(out)
    assert rep["live"]["mode"] == "live" and rep["frames"] < 9


def test_scan_without_camera_is_one_clear_error(tmp_path):
    r = subprocess.run([sys.executable, "-m", "profusion_live.cli.main", "scan", "--camera", "openni2",
                        "--out", str(tmp_path / "x")], cwd=str(REPO), capture_output=True, text=True, timeout=60, check=False)
    assert r.returncode == 1
    err = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("profusion: error:"), r.stderr
    assert "Traceback" not in r.stderr + r.stdout


# ------------------------------------------------------------------------------------------- viewer
def test_viewer_client_receives_poses_and_points():
    websockets = pytest.importorskip("websockets")
    pytest.importorskip("foxglove")
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    from profusion_live.pipeline.viewer import FoxgloveViewer

    seq = shared_seq(DESK)
    ds = open_dataset(seq, max_frames=3)
    viewer = FoxgloveViewer(port=0)
    viewer.start()
    assert viewer.server is not None and viewer.port
    pipe = LivePipeline(DatasetSource(ds), fast_cfg(), layout=ds.layout, progress=False, consumers=[viewer],
                        options=LiveOptions(mode="replay", snapshot_every=0.01))
    got: dict[str, list] = {"pose": [], "points": []}

    async def client():
        async with websockets.connect(f"ws://127.0.0.1:{viewer.port}", subprotocols=["foxglove.sdk.v1"]) as ws:
            chans: dict[str, dict] = {}
            while not {"/scan/pose", "/scan/points"} <= chans.keys():
                m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if m["op"] == "advertise":
                    chans.update({c["topic"]: c for c in m["channels"]})
            assert chans["/scan/pose"]["schemaName"] == "foxglove.PoseInFrame"
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": chans["/scan/pose"]["id"]},
                {"id": 2, "channelId": chans["/scan/points"]["id"]}]}))
            loop = asyncio.get_running_loop()  # frames flow once the server has registered the subscriptions
            assert await loop.run_in_executor(None, viewer.wait_subscribed, ["/scan/pose", "/scan/points"])
            th = threading.Thread(target=pipe.run, daemon=True)
            th.start()
            deadline = time.monotonic() + 40
            while len(got["pose"]) < 3 or not got["points"]:
                assert time.monotonic() < deadline, {k: len(v) for k, v in got.items()}
                try:
                    msg = await asyncio.wait_for(ws.recv(), 1.0)
                except asyncio.TimeoutError:
                    continue
                if isinstance(msg, str) or msg[0] != 1:
                    continue
                _, sub, _ = struct.unpack_from("<BIQ", msg)
                if sub == 1:
                    p = PoseInFrame()
                    p.ParseFromString(msg[13:])
                    got["pose"].append(p)
                elif sub == 2:
                    pc = PointCloud()
                    pc.ParseFromString(msg[13:])
                    got["points"].append(pc)
            th.join(30)

    try:
        asyncio.run(client())
    finally:
        viewer.close()
    res = pipe.rec.results
    assert len(res) == 3
    for msg, r in zip(got["pose"], res):
        pos = msg.pose.position
        assert msg.frame_id == "world"
        assert np.allclose([pos.x, pos.y, pos.z], r.pose[:3, 3], atol=1e-9)
    pc = got["points"][-1]
    assert pc.point_stride == 16 and len(pc.data) // 16 > 1000
    xyz = np.frombuffer(pc.data, dtype=np.float32).reshape(-1, 4)[:, :3]
    assert np.all(np.isfinite(xyz)) and 0.3 < np.median(np.linalg.norm(xyz - res[-1].pose[:3, 3], axis=1)) < 5.0


def test_live_mode_drops_late_frames_and_stops_at_duration():
    seq = shared_seq(DESK)
    src = DatasetSource(open_dataset(seq), realtime=True, fps=30, loop=True)
    pipe = LivePipeline(src, fast_cfg(), layout="tum", progress=False,
                        options=LiveOptions(mode="live", duration=2.0, frame_budget_ms=0))  # no frame budget
    t0 = time.monotonic()
    pipe.run()
    assert time.monotonic() - t0 < 15
    lv = pipe.report()["live"]
    assert lv["stop_reason"].startswith("duration") and lv["frame_budget_ms"] is None
    # tracking (>= tens of ms per frame here) is slower than 30 FPS: the newest frame wins, the rest are counted
    assert lv["dropped"]["capture"] > 0 and lv["processed"] >= 1
    assert lv["processed"] + lv["dropped"]["capture"] <= lv["captured"] <= lv["processed"] + lv["dropped"]["capture"] + 1
    assert 0 < lv["dropped_share"] < 1


def test_live_frame_budget_cuts_refinement_not_frames():
    """Live mode's frame budget: RO stops refining once the budget is spent (after one level cycle), frames keep
    being tracked and fused; the default budget follows the source's rate; replay mode has none."""
    seq = shared_seq("tum_fr1_rpy_first20")
    frames = list(open_dataset(seq, max_frames=16))
    gt = np.stack([f.T_world_cam_gt for f in frames])
    src = DatasetSource(open_dataset(seq, max_frames=16), realtime=True, fps=10)
    pipe = LivePipeline(src, load_config(None), layout="tum", progress=False,
                        options=LiveOptions(mode="live", frame_budget_ms=1.0, snapshot_every=0))
    pipe.run()
    lv = pipe.report()["live"]
    res = [r for r in pipe.rec.results if r.ro is not None]
    assert lv["frame_budget_ms"] == 1.0 and lv["budget_stops"] >= len(res) // 2 > 0
    assert all(r.ro.iterations >= 4 for r in res if r.ro.budget_stop)  # first sweep + one full level cycle
    assert sum(r.fused for r in pipe.rec.results) >= 12  # refinement was cut, not the frames
    t, P = pipe.rec.trajectory()
    a = ate(t, P, np.array([f.timestamp for f in frames]), gt)
    assert a.rmse_m < 0.10
    # the default budget is 75 % of the source's frame period; replay mode never has one
    auto = LivePipeline(DatasetSource(open_dataset(seq, max_frames=2), realtime=True, fps=20), load_config(None),
                        layout="tum", progress=False, options=LiveOptions(mode="live"))
    assert abs(auto._frame_budget() - 0.0375) < 1e-9
    rp = LivePipeline(DatasetSource(open_dataset(seq, max_frames=2)), load_config(None), layout="tum",
                      progress=False, options=LiveOptions(mode="replay", frame_budget_ms=5.0))
    assert rp._frame_budget() is None
