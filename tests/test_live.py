"""The threaded live pipeline: replay equals offline, stalls survived, SIGINT writes outputs, viewer streams."""
from __future__ import annotations

import asyncio
import json
import os
import re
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


class GatedCamera(RGBDSource):
    """A fake camera at the driver boundary, slow on purpose: it delivers the next frame only once the test has
    allowed it (:meth:`allow`), else ``read`` times out like a camera without a new frame. The pace is the
    test's, not the machine's; after the last frame the camera is silent."""

    def __init__(self, frames, fps: float = 30.0) -> None:
        super().__init__()
        self.frames = list(frames)
        self.declared_fps = fps
        self.delivered = 0
        self.allowed = 0
        self.waiting = False
        self.cv = threading.Condition()

    def allow(self, n: int = 1) -> None:
        with self.cv:
            self.allowed += n
            self.cv.notify_all()

    def wait_delivered(self, n: int, timeout: float = 60.0) -> bool:
        with self.cv:
            return self.cv.wait_for(lambda: self.delivered >= min(n, len(self.frames)), timeout)

    def wait_handed_over(self, timeout: float = 60.0) -> bool:
        """Until every allowed frame was delivered and the reader came back for more (so the frames before it
        were handed on: the capture thread reads again only after queueing the last frame), or none is left."""
        with self.cv:
            return self.cv.wait_for(lambda: self.delivered >= len(self.frames) or
                                    (self.waiting and self.delivered >= self.allowed), timeout)

    def _open(self) -> SourceMetadata:
        f = self.frames[0]
        return SourceMetadata(backend="fake-sdk", model="GatedCam", depth_intrinsics=f.intrinsics,
                              color_intrinsics=f.intrinsics, fps=self.declared_fps)

    def _read(self, timeout: float):
        with self.cv:
            self.waiting = True
            self.cv.notify_all()
            ok = self.delivered < len(self.frames) and self.cv.wait_for(lambda: self.allowed > self.delivered, timeout)
            self.waiting = False
            if not ok:
                return None
            k = self.delivered
            self.delivered += 1
            self.cv.notify_all()
        f = self.frames[k]
        return make_frame(f.index, f.depth, f.color, f.intrinsics, device_ts_ns=int(f.timestamp * 1e9), pos=k)


def test_source_stall_is_survived_with_the_map_kept():
    seq = shared_seq(DESK)
    ds = open_dataset(seq, max_frames=6)
    cam = FlakyCamera(ds, period=0.1, hang_after=3, hang_s=1.5)
    results = []
    pipe = LivePipeline(cam, fast_cfg(), layout=ds.layout, progress=False,
                        options=LiveOptions(mode="live", stall_timeout=0.6, reopen_interval=0.3, read_timeout=0.1),
                        on_result=results.append)
    vols = []
    last = ds.indices[-1]

    def on_result(r):
        results.append(r)
        vols.append((pipe.rec.volume, pipe.rec.volume.frames_integrated))
        if r.index == last:  # the camera's last frame is tracked: done
            pipe.request_stop("test done")

    pipe.on_result = on_result
    t_stop = threading.Timer(120.0, pipe.request_stop)  # safety net only
    t_stop.start()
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
    raised: list[BaseException] = []

    def run() -> None:
        try:
            run_live(cam, tmp_path, fast_cfg(), options=LiveOptions(mode="replay"), layout=ds.layout,
                     progress=False, on_result=lambda r: setattr(cam, "tracked", cam.tracked + 1))
        except BaseException as e:  # noqa: BLE001 - checked below, in the test's thread
            raised.append(e)

    th = threading.Thread(target=run, daemon=True)
    th.start()
    th.join(300)  # a hang guard, not a speed check: the failed camera must end the run
    assert not th.is_alive(), "the pipeline kept running after its capture stage failed"
    assert len(raised) == 1 and isinstance(raised[0], PipelineError), raised
    assert re.search("capture stage failed.*USB transfer error", str(raised[0])), raised[0]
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
def _restore_sigint() -> None:
    # A test run started in the background by a shell (`pytest ... &`) inherits SIGINT ignored, and so would the
    # child: then Python installs no KeyboardInterrupt handler and the SIGINT these tests send does nothing.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _cli(args: list[str], out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "profusion_live.cli.main", *args, "--out", str(out)],
                            cwd=str(REPO), env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=_restore_sigint)


def _interrupt_when_mapping(proc: subprocess.Popen, out: Path, timeout: float = 300.0) -> str:
    # Both limits are hang guards, not speed checks: on one throttled core the start (torch, the volume) and the
    # shutdown (final mesh, outputs, closing the recording) each take tens of seconds.
    t0 = time.monotonic()
    staged = out.with_name(out.name + ".partial")  # the set is written there until it is swapped in
    while not (staged / "live_mesh.ply").exists():  # the map exists: frames are being tracked
        assert proc.poll() is None, proc.stdout.read()
        assert time.monotonic() - t0 < timeout, "no live mesh snapshot appeared"
        time.sleep(0.1)
    proc.send_signal(signal.SIGINT)
    try:
        text, _ = proc.communicate(timeout=300)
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
    # slow on purpose: a frame about every minute of real time, so the stream cannot end before the interrupt
    # however long the first live mesh takes on a slow machine (the test interrupts as soon as it exists)
    proc = _cli(["live-replay", str(seq), "--realtime", "--speed", "0.0005", "--mesh-every", "0.3", "--iterations", "8",
                 "-q"], out)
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
    # The pipeline closes its consumers when the replay ends, which on a fast machine can be before this
    # client has read everything: the test closes the viewer itself, after reading.
    close_viewer, viewer.close = viewer.close, lambda: None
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
            deadline = time.monotonic() + 120  # a hang guard (a throttled core takes ~15 s)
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
        close_viewer()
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


def test_live_mode_newest_frame_wins_when_tracking_is_slower():
    """Tracking slower than the camera (on purpose: while a frame is "tracked" the camera delivers three newer
    ones and they are queued): the size-1 capture queue keeps the newest frame, the replaced ones are counted,
    none is lost."""
    seq = shared_seq(DESK)
    cam = GatedCamera(open_dataset(seq))
    tracked = []

    def slow(r):
        tracked.append(r.index)
        cam.allow(3)
        assert cam.wait_handed_over()

    pipe = LivePipeline(cam, fast_cfg(), layout="tum", progress=False, on_result=slow,
                        options=LiveOptions(mode="live", max_frames=len(cam.frames), frame_budget_ms=0))
    cam.allow(1)
    pipe.run()
    lv = pipe.report()["live"]
    idx = [f.index for f in cam.frames]
    assert lv["stop_reason"] == "end of stream" and lv["frame_budget_ms"] is None
    assert lv["captured"] == len(cam.frames) == 9 and lv["processed"] == len(tracked) >= 4
    assert tracked[:3] == [idx[0], idx[3], idx[6]]  # of each three new frames the newest was taken
    assert lv["dropped"]["capture"] >= 4 and 0 < lv["dropped_share"] < 1
    # every captured frame was either tracked or counted as replaced: none lost, none counted twice
    assert lv["processed"] + lv["dropped"]["capture"] == lv["captured"]
    assert tracked == sorted(tracked) and tracked[-1] == idx[-1]  # the last frame too


def test_live_mode_stops_at_duration():
    seq = shared_seq(DESK)
    cam = GatedCamera(open_dataset(seq, max_frames=3))
    cam.allow(3)  # three frames, then a silent camera: only the duration can end this run
    pipe = LivePipeline(cam, fast_cfg(), layout="tum", progress=False,
                        options=LiveOptions(mode="live", duration=1.0, stall_timeout=60.0))
    pipe.run()
    lv = pipe.report()["live"]
    assert lv["stop_reason"].startswith("duration 1 s") and lv["wall_s"] >= 1.0
    assert lv["captured"] == 3 and lv["processed"] + lv["dropped"]["capture"] == 3


class ProbeConsumer:
    """A consumer that records what it was given (on its own thread)."""

    name = "probe"
    stage = "probe"
    wants_frames = True
    wants_snapshots = False

    def __init__(self) -> None:
        self.frames: list[int] = []
        self.closed = False

    def start(self) -> None:
        pass

    def on_frame(self, frame, result) -> None:
        self.frames.append(result.index)

    def on_snapshot(self, snap) -> None:
        pass

    def close(self) -> None:
        self.closed = True


def test_consumer_stage_timed_in_the_one_stats_object():
    """A consumer's on_frame time lands under its ``stage`` in the stats the report reads (one stats object:
    the consumer threads start before the pipeline's clock does)."""
    seq = shared_seq(DESK)
    probe = ProbeConsumer()
    pipe = LivePipeline(DatasetSource(open_dataset(seq, max_frames=3)), fast_cfg(), layout="tum", progress=False,
                        consumers=[probe], options=LiveOptions(mode="replay"))
    stats = pipe.stats
    pipe.run()
    assert pipe.stats is stats
    lv = pipe.report()["live"]
    assert probe.closed and probe.frames == [r.index for r in pipe.rec.results]
    assert lv["stage_ms"]["probe"]["n"] == 3 and "viewer" not in lv["stage_ms"]
    # the keyframe worker thread is stopped on the normal path too
    assert not [t for t in threading.enumerate() if t.name.startswith("profusion-keyframes")]


def test_recorder_failure_stops_the_recording_not_the_scan(tmp_path, monkeypatch):
    """A writer that fails (the disk fills up) ends the recording with one clear error in the report; tracking
    goes on to the end and the scan's outputs are written."""
    from profusion_live.capture import mcap_io
    from profusion_live.capture.recorder import Recorder

    seq = shared_seq(DESK)
    real = mcap_io.McapFrameWriter.write_frame
    calls = []

    def fill_disk(self, frame):
        calls.append(frame.index)
        if len(calls) > 2:
            raise OSError(28, "No space left on device")
        return real(self, frame)

    monkeypatch.setattr(mcap_io.McapFrameWriter, "write_frame", fill_disk)
    src = DatasetSource(open_dataset(seq, max_frames=6))
    rec = Recorder(tmp_path / "scan.mcap", src.metadata, poses="frames").start()
    rep = run_live(src, tmp_path / "out", fast_cfg(), options=LiveOptions(mode="replay"), layout="tum",
                   recorder=rec, progress=False)
    assert rep["frames"] == 6 and rep["live"]["stop_reason"] == "end of stream" and "error" not in rep["live"]
    r = rep["recording"]
    assert "No space left on device" in r["error"] and r["written"] == 2
    assert r["partial"].endswith("scan.mcap.partial") and Path(r["partial"]).is_file()
    assert not (tmp_path / "scan.mcap").exists()  # never published as a finished recording
    saved = json.loads((tmp_path / "out" / "report.json").read_text())
    assert saved["recording"]["error"] == r["error"]
    assert len((tmp_path / "out" / "trajectory.txt").read_text().strip().splitlines()) == 6


def test_live_report_keeps_the_unreadable_frames(tmp_path):
    import shutil

    seq = shared_seq(DESK)
    copy = tmp_path / "desk"
    shutil.copytree(seq, copy)
    ds0 = open_dataset(copy, max_frames=5)
    bad = Path(ds0[2].meta["depth_path"])
    bad.write_bytes(b"not a png")
    pipe = LivePipeline(DatasetSource(open_dataset(copy, max_frames=5)), fast_cfg(), layout="tum", progress=False,
                        options=LiveOptions(mode="replay"))
    pipe.run()
    rep = pipe.report()
    assert rep["frames"] == 4
    assert [s["index"] for s in rep["skipped_unreadable"]] == [ds0.indices[2]], rep["skipped_unreadable"]


def test_live_frame_budget_cuts_refinement_not_frames():
    """Live mode's frame budget: RO stops refining once the budget is spent (after one level cycle), frames keep
    being tracked and fused; the default budget follows the source's rate; replay mode has none."""
    seq = shared_seq("tum_fr1_rpy_first20")
    frames = list(open_dataset(seq, max_frames=16))
    gt = np.stack([f.T_world_cam_gt for f in frames])
    cam = GatedCamera(frames, fps=10)  # lockstep: the next frame once the last one is tracked, at any speed
    done = []

    def next_frame(r):
        done.append(r)
        if len(done) == len(frames):
            pipe.request_stop("all frames tracked")
        cam.allow()

    pipe = LivePipeline(cam, load_config(None), layout="tum", progress=False, on_result=next_frame,
                        options=LiveOptions(mode="live", frame_budget_ms=1.0, snapshot_every=0, stall_timeout=60.0))
    cam.allow()
    pipe.run()
    lv = pipe.report()["live"]
    res = [r for r in pipe.rec.results if r.ro is not None]
    assert lv["frame_budget_ms"] == 1.0 and lv["budget_stops"] >= len(res) // 2 > 0
    assert all(r.ro.iterations >= 4 for r in res if r.ro.budget_stop)  # first sweep + one full level cycle
    assert lv["processed"] == 16 and lv["dropped"]["capture"] == 0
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


def test_shutdown_waits_for_a_hung_consumer_only_until_the_deadline(caplog):
    """A consumer that never returns cannot hold the shutdown past ``join_timeout``; the outputs stay."""
    seq = shared_seq(DESK)
    release = threading.Event()

    class Hung(ProbeConsumer):
        name = "hung"
        stage = None

        def on_frame(self, frame, result) -> None:
            release.wait(120)

    pipe = LivePipeline(DatasetSource(open_dataset(seq, max_frames=2)), fast_cfg(), layout="tum", progress=False,
                        consumers=[Hung()], options=LiveOptions(mode="replay", join_timeout=1.0))
    th = threading.Thread(target=pipe.run, daemon=True)
    try:
        th.start()
        th.join(90)
        assert not th.is_alive(), "the shutdown did not give up on the hung consumer"
    finally:
        release.set()
    assert len(pipe.rec.results) == 2
    assert any("profusion-hung did not stop" in r.getMessage() for r in caplog.records)
