"""The threaded live pipeline: capture -> tracking + fusion -> consumers (viewer, mesh snapshots).

Threads and queues::

    capture thread --FrameQueue--> tracking thread --(per consumer, size 2, drop oldest)--> consumers
      source.read()                Reconstruction.step()                                  viewer, snapshots
      recorder.submit()            map snapshot copy (every ``snapshot_every`` s)

* ``mode="live"``: the capture queue holds one frame and the newest frame wins; replaced frames are
  counted as dropped. ``mode="replay"``: the capture queue blocks the reader, every frame is tracked, in
  order, so the trajectory equals :meth:`Reconstruction.run` over the same frames.
* Consumers never block tracking: each has its own small queue that drops its oldest item when full.
  The map is handed to them as a :class:`MapSnapshot`: the touched bricks copied on the tracking thread
  between two frames (the copy is timed: ``snapshot_copy``); point clouds and meshes are built from the
  copy on the consumer's thread.
* Stopping: :meth:`LivePipeline.request_stop` (Ctrl-C in the main thread, ``duration``, ``max_frames``),
  end of stream (replays: the tracking thread drains the queue first) or a worker exception. An exception
  in any worker stops every stage; :meth:`LivePipeline.run` re-raises it as :class:`PipelineError` after
  the threads are joined, so the caller still writes the outputs of what was processed.
* A source that delivers nothing for ``stall_timeout`` s is reported (status line, log, report), the map is
  kept, the source is reopened every ``reopen_interval`` s where it supports it (``source.supports_reopen``:
  live cameras, through ``source.reopen()``; replays are not reopened) and tracking continues when frames
  come back.
* A recorder (``recorder=``) is a stage too (:class:`RecordingStage`): frames go to it from the capture
  thread, tracked poses from the tracking thread; a writer failure stops the recording with one clear error
  (log and report, the partial file kept) and never the scan.
* Shutdown joins every thread within one overall deadline (``join_timeout``), then finishes the recording,
  stops the keyframe worker and the source.
"""
from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from profusion_live.capture.source import RGBDSource
from profusion_live.config import Config
from profusion_live.errors import DeviceError, ProfusionError
from profusion_live.frame import RGBDFrame
from profusion_live.outputs import OutputSet
from profusion_live.pipeline.reconstruct import Reconstruction, write_outputs
from profusion_live.pipeline.stats import PipelineStats
from profusion_live.pipeline.viewer import frame_stamp_ns
from profusion_live.tracking.tracker import TrackResult

if TYPE_CHECKING:
    from profusion_live.capture.recorder import Recorder

log = logging.getLogger(__name__)

MODES = ("live", "replay")


class PipelineError(ProfusionError):
    """A stage of the live pipeline failed; the pipeline stopped (outputs of the frames so far are kept)."""


class Empty(Exception):
    pass


_END = object()


class FrameQueue:
    """Bounded queue. ``latest_wins``: a put into a full queue replaces the oldest item (counted in
    ``dropped``) and never blocks; otherwise a put waits for room (until ``stop`` is set)."""

    def __init__(self, maxsize: int, latest_wins: bool) -> None:
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self.maxsize = maxsize
        self.latest_wins = latest_wins
        self.dropped = 0
        self._q: deque[Any] = deque()
        self._cv = threading.Condition()

    def put(self, item: Any, stop: threading.Event | None = None) -> bool:
        with self._cv:
            if self.latest_wins:
                while len(self._q) >= self.maxsize:
                    self._q.popleft()
                    self.dropped += 1
            else:
                while len(self._q) >= self.maxsize:
                    if stop is not None and stop.is_set():
                        return False
                    self._cv.wait(0.05)
            self._q.append(item)
            self._cv.notify_all()
            return True

    def put_end(self) -> None:
        """The end-of-stream marker: never dropped, never blocks (may exceed ``maxsize`` by one)."""
        with self._cv:
            self._q.append(_END)
            self._cv.notify_all()

    def get(self, timeout: float) -> Any:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout)
            if not self._q:
                raise Empty
            item = self._q.popleft()
            self._cv.notify_all()
            return item

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)


# ------------------------------------------------------------------------------------------- snapshots
@dataclass
class MapSnapshot:
    """A copy of the touched bricks of the TSDF (8^3 voxels each), safe to read on any thread."""

    frame_index: int
    pose: np.ndarray
    brick_coords: np.ndarray
    """[n,3] int64 brick coordinates counted from ``origin`` (stable while a sparse volume's window grows)."""
    tsdf: np.ndarray  # [n, 512] float16
    weight: np.ndarray  # [n, 512] uint8
    rgb: np.ndarray  # [n, 512, 3] uint8
    origin: np.ndarray
    """World position of brick (0,0,0)'s corner (the volume's ``anchor``)."""
    voxel_size: float
    copy_ms: float = 0.0
    stamp_ns: int | None = None
    """Capture time of the frame the snapshot was taken after (the viewers' time base), ns."""

    @staticmethod
    def of(volume: Any, frame_index: int, pose: np.ndarray, stamp_ns: int | None = None) -> MapSnapshot:
        t0 = time.perf_counter()
        ids = np.flatnonzero(volume.touched)
        tsdf, weight, rgb = volume.bricks(ids)
        ms = (time.perf_counter() - t0) * 1e3
        return MapSnapshot(frame_index, np.array(pose, copy=True), volume.brick_coords(ids), tsdf, weight, rgb,
                           np.array(volume.anchor, copy=True), float(volume.voxel_size), ms, stamp_ns)

    def _voxel_coords(self, sel_b: np.ndarray, sel_v: np.ndarray) -> np.ndarray:
        li, rem = np.divmod(sel_v, 64)
        lj, lk = np.divmod(rem, 8)
        return self.brick_coords[sel_b] * 8 + np.stack([li, lj, lk], axis=1)

    def points(self, max_points: int = 200_000, band: float = 0.3, min_weight: int = 2) -> tuple[np.ndarray, np.ndarray]:
        """Surface voxels (|tsdf| < ``band``, observed): (xyz float32 [N,3] world, rgb uint8 [N,3])."""
        ok = (self.weight >= min_weight) & (np.abs(self.tsdf.astype(np.float32)) < band)
        sel_b, sel_v = np.nonzero(ok)
        if sel_b.size > max_points:
            keep = np.linspace(0, sel_b.size - 1, max_points).astype(np.int64)
            sel_b, sel_v = sel_b[keep], sel_v[keep]
        g = self._voxel_coords(sel_b, sel_v)
        xyz = (self.origin + (g + 0.5) * self.voxel_size).astype(np.float32)
        return xyz, self.rgb[sel_b, sel_v]

    def mesh(self):
        """Marching-cubes mesh of the copy (same extraction as the offline outputs)."""
        from profusion_live.fusion.mesh import Mesh, extract_mesh
        from profusion_live.fusion.volume import dense_from_bricks

        if len(self.brick_coords) == 0:
            return Mesh.empty()
        bc = self.brick_coords
        lo, hi = bc.min(0), bc.max(0) + 1
        n = hi - lo
        ids = ((bc[:, 0] - lo[0]) * n[1] + (bc[:, 1] - lo[1])) * n[2] + (bc[:, 2] - lo[2])
        t, w, c, origin = dense_from_bricks(ids, self.tsdf, self.weight, self.rgb, tuple(n.tolist()),
                                            self.origin + lo * 8 * self.voxel_size, self.voxel_size,
                                            np.zeros(3, np.int64), n)
        return extract_mesh(t, w, c, origin, self.voxel_size)


# ------------------------------------------------------------------------------------------- consumers
class Consumer(Protocol):
    """A stage fed by the tracking thread. ``on_frame`` / ``on_snapshot`` run on the consumer's own thread.

    ``name`` names its thread and its entry in the report; ``stage`` is the latency stage its ``on_frame``
    time is recorded under (None: not timed); ``on_snapshot`` time goes to ``snapshot_build``."""

    name: str
    stage: str | None
    wants_frames: bool
    wants_snapshots: bool

    def start(self) -> None: ...

    def on_frame(self, frame: RGBDFrame, result: TrackResult) -> None: ...

    def on_snapshot(self, snap: MapSnapshot) -> None: ...

    def close(self) -> None: ...


class _ConsumerThread:
    def __init__(self, consumer: Any, pipe: LivePipeline, maxsize: int = 2) -> None:
        self.c = consumer
        self.pipe = pipe
        self.q = FrameQueue(maxsize, latest_wins=True)
        self.thread = threading.Thread(target=self._run, name=f"profusion-{consumer.name}", daemon=True)

    def _run(self) -> None:
        p = self.pipe
        try:
            while True:
                try:
                    item = self.q.get(0.1)
                except Empty:
                    if p._consumers_stop.is_set():
                        return
                    continue
                if item is _END:
                    return
                kind, payload = item
                t0 = time.perf_counter()
                if kind == "frame":
                    self.c.on_frame(*payload)
                    if self.c.stage:
                        p.stats.add(self.c.stage, (time.perf_counter() - t0) * 1e3)
                else:
                    self.c.on_snapshot(payload)
                    p.stats.add("snapshot_build", (time.perf_counter() - t0) * 1e3)
        except BaseException as e:  # noqa: BLE001 - surfaced by LivePipeline.run
            p._fail(self.c.name, e)


class SnapshotWriter:
    """Consumer: writes the mesh of every map snapshot to ``path`` (atomically), for a peek during a scan."""

    name = "mesh-snapshots"
    stage = None
    wants_frames = False
    wants_snapshots = True

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.written = 0

    def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def on_frame(self, frame: RGBDFrame, result: TrackResult) -> None:
        pass

    def on_snapshot(self, snap: MapSnapshot) -> None:
        from profusion_live.fusion.mesh import write_ply

        m = snap.mesh()
        if len(m.faces):
            write_ply(self.path, m)
            self.written += 1

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------------------- pipeline
@dataclass
class LiveOptions:
    mode: str = "live"
    """'live' (size-1 capture queue, newest frame wins) or 'replay' (blocking queue, every frame)."""
    replay_queue: int = 4
    """Capture queue size in replay mode."""
    read_timeout: float = 0.2
    """Seconds one ``source.read`` waits for a frame."""
    stall_timeout: float = 2.0
    """No frame for this many seconds: the source is reported stalled (and reopened where possible)."""
    reopen_interval: float = 2.0
    """Seconds between reopen attempts while stalled."""
    max_stall: float | None = None
    """Give up (DeviceError) after this many seconds without frames; None: wait until stopped."""
    duration: float | None = None
    """Stop after this many seconds."""
    max_frames: int | None = None
    """Stop after the source delivered this many frames."""
    snapshot_every: float = 2.0
    """Seconds between map snapshots for the consumers that want them (0: none)."""
    status_every: float = 0.5
    """Seconds between status line refreshes."""
    join_timeout: float = 30.0
    """Seconds to wait for a stage thread at shutdown (the tracking thread finishes its frame)."""
    frame_budget_ms: float | None = None
    """Live mode: once this many ms of a frame's tracking have passed, RO stops refining (after at least one
    full level cycle) and the optional retries are skipped, so that tracking keeps the camera's pace instead
    of dropping frames. None: 75 % of the source's frame period (the rest is left for fusion); 0: no budget.
    Replay mode never uses a budget (its results equal offline processing)."""


class RecordingStage:
    """The recorder (:class:`~profusion_live.capture.recorder.Recorder`) as a stage of the pipeline.

    ``on_capture`` (capture thread) queues every frame the source delivers, ``on_result`` (tracking thread)
    the tracked pose. Neither blocks. When the writer fails the recording stops: one error in the log and
    in the report (``recording.error``, the ``.partial`` file kept), and the scan goes on."""

    name = "recorder"

    def __init__(self, recorder: Recorder) -> None:
        self.recorder = recorder
        self.error: str | None = None
        self.stats: dict[str, Any] | None = None

    def _failed(self, e: BaseException) -> None:
        if self.error is None:
            self.error = f"{type(e).__name__}: {e}" if not isinstance(e, ProfusionError) else str(e)
            log.error("recording stopped: %s; the scan goes on", self.error)

    def on_capture(self, frame: RGBDFrame) -> None:
        if self.error is not None:
            return
        try:
            self.recorder.submit(frame)
        except Exception as e:  # noqa: BLE001 - a full disk, a failed writer: the scan must not stop
            self._failed(e)

    def on_result(self, frame: RGBDFrame, res: TrackResult) -> None:
        if self.error is not None or res.pose is None:
            return
        try:
            self.recorder.submit_pose(int(frame.meta.get("device_ts_ns", round(frame.timestamp * 1e9))), res.pose)
        except Exception as e:  # noqa: BLE001
            self._failed(e)

    def close(self, extra_stats: dict[str, Any] | None = None) -> dict[str, Any]:
        """Finish the file (drain, footer, fsync, rename); the recording's figures for the report."""
        try:
            self.recorder.stop(extra_stats=extra_stats)
        except Exception as e:  # noqa: BLE001 - the reconstruction outputs still get written
            self._failed(e)
        out = self.recorder.stats.as_dict()
        if self.error is not None:
            out["error"] = self.error
            out["partial"] = str(self.recorder.partial)
        self.stats = out
        return out


class LivePipeline:
    """Threads around one :class:`Reconstruction`. ``run()`` blocks until stopped, then ``write(out)``."""

    def __init__(self, source: RGBDSource, cfg: Config, *, options: LiveOptions | None = None, layout: str | None = None,
                 consumers: list[Any] | None = None, recorder: Recorder | None = None, progress: bool = True,
                 first_pose: np.ndarray | None = None, on_result: Callable[[TrackResult], None] | None = None) -> None:
        self.opt = options or LiveOptions()
        if self.opt.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.opt.mode!r}")
        self.source = source
        self.rec = Reconstruction(cfg, layout, first_pose=first_pose)
        self.consumers = [_ConsumerThread(c, self) for c in (consumers or [])]
        self.recorder = recorder
        self.recording = RecordingStage(recorder) if recorder is not None else None
        self.progress = progress
        self.on_result = on_result
        live = self.opt.mode == "live"
        self.queue = FrameQueue(1 if live else self.opt.replay_queue, latest_wins=live)
        self.stats = PipelineStats()
        self._stop = threading.Event()
        self._consumers_stop = threading.Event()
        self._tracking_done = threading.Event()
        self.error: tuple[str, BaseException] | None = None
        self._err_lock = threading.Lock()
        self.stop_reason = ""
        self.interrupted = False
        self._budget_s: float | None = None
        self._want_snapshots = any(c.c.wants_snapshots for c in self.consumers) and self.opt.snapshot_every > 0
        self._last_snapshot = 0.0
        self._threads: list[threading.Thread] = []
        self._last_log_status = time.monotonic()

    # -- control ------------------------------------------------------------------------------
    def request_stop(self, reason: str = "stopped") -> None:
        if not self._stop.is_set():
            self.stop_reason = self.stop_reason or reason
            self._stop.set()

    def _fail(self, stage: str, e: BaseException) -> None:
        with self._err_lock:
            if self.error is None:
                self.error = (stage, e)
                log.error("%s stage failed: %s: %s", stage, type(e).__name__, e,
                          exc_info=log.isEnabledFor(logging.DEBUG))
        self.request_stop(f"{stage} failed")
        self._consumers_stop.set()

    # -- stages -------------------------------------------------------------------------------
    def _capture(self) -> None:
        src, opt, st = self.source, self.opt, self.stats
        can_reopen = src.supports_reopen if opt.mode == "live" else False
        last_frame = time.monotonic()
        last_reopen = last_frame
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if opt.duration is not None and now - st.t_start >= opt.duration:
                    self.request_stop(f"duration {opt.duration:g} s reached")
                    break
                if opt.max_frames is not None and st.captured >= opt.max_frames:
                    self.queue.put_end()
                    break
                t0 = time.perf_counter()
                f = src.read(opt.read_timeout)
                t1 = time.perf_counter()
                if f is None:
                    if src.end_of_stream:
                        self.queue.put_end()
                        break
                    now = time.monotonic()
                    idle = now - last_frame
                    if idle >= opt.stall_timeout and st.stalled_since is None:
                        st.stall_begin(last_frame)
                        log.warning("no frame from the source for %.1f s; keeping the map%s", idle,
                                    ", trying to reopen the source" if can_reopen else "")
                    if opt.max_stall is not None and idle >= opt.max_stall:
                        raise DeviceError(f"the source delivered no frame for {idle:.1f} s (limit {opt.max_stall:g} s)")
                    if st.stalled_since is not None and can_reopen and now - last_reopen >= opt.reopen_interval:
                        last_reopen = now
                        st.reopens += 1
                        try:
                            src.reopen()
                            log.info("source reopened (attempt %d)", st.reopens)
                        except Exception as e:  # noqa: BLE001 - a camera may be absent for a while
                            st.reopen_failures += 1
                            log.warning("reopening the source failed: %s", e)
                    continue
                last_frame = time.monotonic()
                if st.stalled_since is not None:
                    gap = st.stall_end(last_frame)
                    log.warning("frames are back after %.1f s; tracking continues against the kept map", gap)
                st.captured += 1
                st.add("capture", (t1 - t0) * 1e3)
                if self.recording is not None:
                    self.recording.on_capture(f)
                if not self.queue.put((f, t1), self._stop):
                    break
                st.dropped_capture = self.queue.dropped
        except BaseException as e:  # noqa: BLE001 - surfaced by run()
            self._fail("capture", e)

    def _track(self) -> None:
        rec, st = self.rec, self.stats
        try:
            while True:
                try:
                    item = self.queue.get(0.1)
                except Empty:
                    if self._stop.is_set():
                        return
                    continue
                if item is _END:
                    self.request_stop("end of stream")
                    return
                if self._stop.is_set():
                    return  # interrupted, duration, failure: finish now, do not drain a replay's queue
                frame, t_cap = item
                t0 = time.perf_counter()
                res = rec.step(frame, None if self._budget_s is None else t0 + self._budget_s)
                t1 = time.perf_counter()
                rec.load_ms.append((t0 - t_cap) * 1e3)
                rec.frame_ms.append((t1 - t0) * 1e3)
                st.add("queue", (t0 - t_cap) * 1e3)
                st.add("track", (t1 - t0) * 1e3)
                if res is None:
                    continue
                st.result(res.state, getattr(res, "quality", "GOOD"))
                if self.recording is not None:
                    self.recording.on_result(frame, res)
                if res.ro is not None and res.ro.budget_stop:
                    st.budget_stops += 1
                if self.on_result is not None:
                    self.on_result(res)
                for c in self.consumers:
                    if c.c.wants_frames:
                        before = c.q.dropped
                        c.q.put(("frame", (frame, res)))
                        st.dropped_viewer += c.q.dropped - before
                st.add("e2e", (time.perf_counter() - t_cap) * 1e3)
                if self._want_snapshots and rec.volume is not None and \
                        time.monotonic() - self._last_snapshot >= self.opt.snapshot_every:
                    self._last_snapshot = time.monotonic()
                    snap = MapSnapshot.of(rec.volume, res.index, res.pose, frame_stamp_ns(frame))
                    st.add("snapshot_copy", snap.copy_ms)
                    st.snapshots += 1
                    for c in self.consumers:
                        if c.c.wants_snapshots:
                            before = c.q.dropped
                            c.q.put(("snapshot", snap))
                            st.dropped_snapshot += c.q.dropped - before
        except BaseException as e:  # noqa: BLE001 - surfaced by run()
            self._fail("tracking", e)
        finally:
            self._tracking_done.set()

    # -- run ----------------------------------------------------------------------------------
    def _status(self, final: bool = False) -> None:
        if not self.progress:
            return
        line = self.stats.status_line()
        if sys.stderr.isatty():
            sys.stderr.write("\r\033[K" + line + ("\n" if final else ""))
            sys.stderr.flush()
        elif final or time.monotonic() - self._last_log_status >= 5.0:  # a log, not a refreshing line
            self._last_log_status = time.monotonic()
            sys.stderr.write(line + "\n")
            sys.stderr.flush()

    def _frame_budget(self) -> float | None:
        """Seconds of tracking per frame in live mode (see LiveOptions.frame_budget_ms); None: unlimited."""
        if self.opt.mode != "live":
            return None
        ms = self.opt.frame_budget_ms
        if ms is None:
            fps = float(self.source.fps)
            if not np.isfinite(fps) or fps <= 0:
                return None
            return 0.75 / fps
        return ms / 1e3 if ms > 0 else None

    def run(self) -> LivePipeline:
        """Run until stopped (Ctrl-C, duration, end of stream, error). Raises PipelineError on a worker failure."""
        started: list[_ConsumerThread] = []
        try:
            for c in self.consumers:
                c.c.start()
                started.append(c)
            self.source.start()
        except BaseException:
            for c in started:
                try:
                    c.c.close()
                except Exception as e:  # noqa: BLE001 - the original error is the one to report
                    log.debug("closing %s failed: %s", c.c.name, e)
            raise
        for c in self.consumers:
            c.thread.start()
        self.stats.begin()
        self._budget_s = self._frame_budget()
        self.stats.frame_budget_ms = None if self._budget_s is None else round(self._budget_s * 1e3, 2)
        t_start = time.perf_counter()
        cap = threading.Thread(target=self._capture, name="profusion-capture", daemon=True)
        trk = threading.Thread(target=self._track, name="profusion-tracking", daemon=True)
        self._threads = [cap, trk]
        trk.start()
        cap.start()
        last_status = 0.0
        try:
            while not self._tracking_done.wait(0.05):
                if time.monotonic() - last_status >= self.opt.status_every and self.progress:
                    last_status = time.monotonic()
                    self._status()
        except KeyboardInterrupt:
            self.interrupted = True
            self.rec.interrupted = True  # closing the reconstruction then abandons work it would start (bootstrap)
            self.request_stop("interrupted")
            log.warning("interrupted: stopping after the current frame and writing the outputs")
        finally:
            self._shutdown()
            self.rec.wall_s = time.perf_counter() - t_start
            self.rec.interrupted = self.interrupted
            self._status(final=True)
        if self.error is not None:
            stage, exc = self.error
            raise PipelineError(f"the {stage} stage failed: {type(exc).__name__}: {exc}") from exc
        return self

    def _shutdown(self) -> None:
        import signal

        prev = None
        if threading.current_thread() is threading.main_thread():
            try:  # a second Ctrl-C (or SIGTERM) must not cut the shutdown short
                prev = {sig: signal.signal(sig, lambda *_: log.warning("still finishing; please wait"))
                        for sig in (signal.SIGINT, signal.SIGTERM)}
            except ValueError:
                prev = None
        deadline = time.monotonic() + self.opt.join_timeout  # one deadline for all the threads together

        def join(t: threading.Thread) -> None:
            t.join(max(0.0, deadline - time.monotonic()))
            if t.is_alive():
                log.error("%s did not stop within %.0f s of the stop", t.name, self.opt.join_timeout)

        try:
            self.request_stop("stopped")
            for t in self._threads:
                join(t)
            for c in self.consumers:
                c.q.put_end()
            for c in self.consumers:
                join(c.thread)
            self._consumers_stop.set()
            for c in self.consumers:
                try:
                    c.c.close()
                except Exception as e:  # noqa: BLE001
                    log.warning("closing %s failed: %s", c.c.name, e)
            if self.recording is not None:  # capture and tracking are done: nothing more is submitted
                self.recording.close(extra_stats={"interrupted": self.interrupted})
            self.rec.close()
            try:
                self.source.stop()
            except Exception as e:  # noqa: BLE001
                log.warning("stopping the source failed: %s", e)
            self.stats.dropped_capture = self.queue.dropped
            self.stats.finish()
        finally:
            if prev is not None:
                for sig, h in prev.items():
                    signal.signal(sig, h)

    # -- outputs ------------------------------------------------------------------------------
    def report(self, groundtruth: Any = None, source: str = "") -> dict[str, Any]:
        rep = self.rec.report(groundtruth=groundtruth, skipped=self.source.skipped, source=source)
        live = self.stats.as_dict()
        live["mode"] = self.opt.mode
        live["stop_reason"] = self.stop_reason
        if self.error is not None:
            live["error"] = f"{self.error[0]}: {type(self.error[1]).__name__}: {self.error[1]}"
        info = {c.c.name: c.c.info() for c in self.consumers if callable(getattr(c.c, "info", None))}
        if info:
            live["consumers"] = info
        rep["live"] = live
        if self.recording is not None and self.recording.stats is not None:
            rep["recording"] = self.recording.stats
        rep["interrupted"] = self.interrupted
        return rep

    def write(self, out_dir: str | Path, report: dict[str, Any], mesh: bool = True) -> dict[str, Path]:
        return write_outputs(self.rec, Path(out_dir), report, mesh=mesh)


def _first_lap_ate(rec: Reconstruction, groundtruth: Any, last_index: int) -> dict[str, Any]:
    """ATE of the first lap of a looped replay (later laps repeat the frames, not the ground-truth motion)."""
    from profusion_live.eval.trajectory import ate

    res = [r for r in rec.results if r.index <= last_index]
    if len(res) < 3:
        return {"error": "looped replay: fewer than 3 frames of the first lap were tracked"}
    t = np.array([r.timestamp for r in res], dtype=np.float64)
    p = np.array([r.pose for r in res], dtype=np.float64).reshape(-1, 4, 4)
    try:
        a = ate(t, p, *groundtruth)
    except Exception as e:  # noqa: BLE001 - evaluation must never lose the reconstruction
        return {"error": str(e)}
    return {"rmse_cm": round(a.rmse_m * 100, 3), "rot_rmse_deg": round(a.rot_rmse_rotalign_deg, 3),
            "rot_rmse_se3align_deg": round(a.rot_rmse_deg, 3), "n_matched": a.n_matched,
            "scope": f"first lap of a looped replay ({len(res)} of {len(rec.results)} frames)"}


def run_live(source: RGBDSource, out_dir: str | Path | OutputSet, cfg: Config, *, options: LiveOptions | None = None,
             layout: str | None = None, consumers: list[Any] | None = None, recorder: Recorder | None = None,
             groundtruth: Any = None, progress: bool = True, mesh: bool = True,
             extra: dict[str, Any] | None = None,
             on_result: Callable[[TrackResult], None] | None = None) -> dict[str, Any]:
    """Run the live pipeline on ``source`` and always write trajectory, mesh, config and report.

    Returns the report. Re-raises a stage failure (:class:`PipelineError`) after the outputs are written.
    ``out_dir``: a folder (locked and staged here, see :class:`OutputSet`) or the caller's open OutputSet
    (consumers writing into the set, e.g. :class:`SnapshotWriter`, then write into its ``dir``).
    """
    if not isinstance(out_dir, OutputSet):
        with OutputSet(out_dir) as outs:
            return run_live(source, outs, cfg, options=options, layout=layout, consumers=consumers,
                            recorder=recorder, groundtruth=groundtruth, progress=progress, mesh=mesh, extra=extra,
                            on_result=on_result)
    outs = out_dir
    pipe = LivePipeline(source, cfg, options=options, layout=layout, consumers=consumers, recorder=recorder,
                        progress=progress, on_result=on_result)
    err: PipelineError | None = None
    try:
        pipe.run()  # the recording, when there is one, is finished by the pipeline's shutdown
    except PipelineError as e:
        err = e
    if groundtruth is None:
        try:
            groundtruth = source.groundtruth()
        except Exception as e:  # noqa: BLE001 - evaluation must never lose the reconstruction
            log.warning("reading the source's ground truth failed: %s", e)
            groundtruth = None
    lap_end = source.first_lap_last_index  # a looped replay: ground truth fits lap 1 only
    with outs.finishing():
        rep = pipe.report(groundtruth=None if lap_end is not None else groundtruth, source=source.describe())
        if lap_end is not None and groundtruth is not None:
            rep["ate"] = _first_lap_ate(pipe.rec, groundtruth, lap_end)
        if extra:
            rep.update(extra)
        if pipe.rec.results or pipe.rec.volume is not None:
            pipe.write(outs.dir, rep, mesh=mesh)
        else:
            pipe.write(outs.dir, rep, mesh=False)
            log.warning("no frame was tracked; wrote an empty trajectory and the report to %s", outs.out)
        outs.commit()
    if outs.interrupted:
        rep["interrupted_while_writing"] = True
    if err is not None:
        raise err
    return rep
