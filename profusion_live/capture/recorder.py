"""Recording a source to MCAP without ever blocking capture.

:class:`Recorder` owns a writer thread fed by a bounded queue: :meth:`Recorder.submit` never
blocks; when the queue is full the frame is dropped and counted. The file is written as
``<out>.partial``, flushed (chunk closed, data handed to the OS) about once a second, and renamed
to ``<out>`` on a clean stop (after an fsync). A process killed mid-recording leaves the
``.partial``, from which ``profusion recover`` salvages every complete chunk (all but the last
~second of frames). An existing ``<out>`` or ``<out>.partial`` is never replaced unless ``force``.
"""
from __future__ import annotations

import contextlib
import logging
import os
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from profusion_live.capture.mcap_io import McapFrameWriter, check_new_recording, publish_recording
from profusion_live.capture.source import RGBDSource, SourceMetadata
from profusion_live.errors import RecordingError
from profusion_live.frame import RGBDFrame

log = logging.getLogger(__name__)

PARTIAL_SUFFIX = ".partial"


@dataclass
class RecordStats:
    captured: int = 0
    written: int = 0
    dropped: int = 0
    flushes: int = 0
    seconds: float = 0.0
    bytes: int = 0
    path: str = ""

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


class Recorder:
    """Writer thread + bounded queue around :class:`McapFrameWriter`."""

    def __init__(self, out: str | Path, meta: SourceMetadata, *, queue_size: int = 32, flush_interval: float = 1.0,
                 force: bool = False, **writer_kw: Any) -> None:
        if queue_size < 1:
            raise RecordingError(f"queue size must be >= 1, got {queue_size}")
        self.out = Path(out)
        self.partial = self.out.with_name(self.out.name + PARTIAL_SUFFIX)
        self.meta = meta
        self.flush_interval = float(flush_interval)
        self.force = bool(force)
        self._writer_kw = writer_kw
        self._q: queue.Queue[Any] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._writer: McapFrameWriter | None = None
        self.stats = RecordStats(path=str(self.out))
        self._t0 = 0.0
        self._lock = threading.Lock()

    @property
    def failed(self) -> BaseException | None:
        return self._error

    def start(self) -> Recorder:
        check_new_recording(self.out, force=self.force)
        try:
            self.out.parent.mkdir(parents=True, exist_ok=True)
            if not self.force:  # claim the .partial name atomically (two recorders, one name: one fails)
                os.close(os.open(self.partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
        except FileExistsError:
            raise RecordingError(f"{self.partial} exists (another recording is being written)") from None
        except OSError as e:
            raise RecordingError(f"cannot write the recording {self.partial}: {e.strerror or e}") from None
        self._writer = McapFrameWriter(self.partial, self.meta, **self._writer_kw)
        self._writer.flush()  # header, schemas, metadata on disk right away
        self._t0 = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="profusion-mcap-writer", daemon=True)
        self._thread.start()
        return self

    def submit(self, frame: RGBDFrame) -> bool:
        """Queue a frame for writing; False (and counted as dropped) when the queue is full."""
        if self._error is not None:
            raise RecordingError(f"recording to {self.partial} failed: {self._error}") from self._error
        self.stats.captured += 1
        try:
            self._q.put_nowait(frame)
            return True
        except queue.Full:
            with self._lock:
                self.stats.dropped += 1
            return False

    def submit_pose(self, t_ns: int, T_world_cam: Any) -> bool:
        """Queue a tracked pose (``world`` -> ``camera_color`` at the frame's device time ``t_ns``).

        Needs ``poses="frames"`` at construction; never blocks (a full queue drops the pose, not a frame)."""
        if self._error is not None:
            return False
        try:
            self._q.put_nowait(("pose", int(t_ns), T_world_cam))
            return True
        except queue.Full:
            return False

    def _run(self) -> None:
        w = self._writer
        assert w is not None
        last_flush = time.monotonic()
        try:
            while True:
                try:
                    item = self._q.get(timeout=0.1)
                except queue.Empty:
                    item = False
                if item is None:
                    break
                if isinstance(item, tuple):  # ("pose", t_ns, T)
                    w.write_pose(item[1], item[2])
                elif item is not False:
                    w.write_frame(item)
                    self.stats.written += 1
                if time.monotonic() - last_flush >= self.flush_interval:
                    w.flush()
                    self.stats.flushes += 1
                    last_flush = time.monotonic()
        except BaseException as e:  # noqa: BLE001 - surfaced by submit()/stop()
            log.error("MCAP writer failed: %s", e)
            self._error = e

    def stop(self, extra_stats: dict[str, Any] | None = None) -> RecordStats:
        """Drain the queue, write the footer, fsync and rename ``.partial`` to the final name."""
        if self._thread is None:
            return self.stats
        while self._thread.is_alive():
            try:
                self._q.put(None, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join()
        self._thread = None
        w = self._writer
        assert w is not None
        self.stats.seconds = round(time.monotonic() - self._t0, 3)
        if self._error is not None:
            with contextlib.suppress(Exception):  # the writer's own failure is the one to report
                w.close(fsync=True)
            raise RecordingError(f"recording failed, partial file kept at {self.partial}: {self._error}")
        w.add_metadata("recording_stats", {**{k: str(v) for k, v in self.stats.as_dict().items()},
                                           **{k: str(v) for k, v in (extra_stats or {}).items()}})
        w.close(fsync=True)
        publish_recording(self.partial, self.out, force=self.force)
        self.stats.bytes = self.out.stat().st_size
        return self.stats


def record(source: RGBDSource, out: str | Path, *, duration: float | None = None, max_frames: int | None = None,
           read_timeout: float = 1.0, max_idle: float = 5.0, stop: threading.Event | None = None,
           progress: Callable[[RecordStats], None] | None = None, progress_interval: float = 1.0,
           **recorder_kw: Any) -> RecordStats:
    """Record ``source`` into ``out`` until ``duration`` s, ``max_frames``, end of stream or ``stop``.

    ``progress(stats)`` is called about every ``progress_interval`` seconds. A KeyboardInterrupt
    stops the recording cleanly (the file is finished and renamed).
    """
    source.start()
    rec = Recorder(out, source.metadata, **recorder_kw).start()
    t0 = time.monotonic()
    last = t0
    idle = 0.0
    interrupted = False
    try:
        while True:
            if stop is not None and stop.is_set():
                break
            if duration is not None and time.monotonic() - t0 >= duration:
                break
            if max_frames is not None and rec.stats.captured >= max_frames:
                break
            f = source.read(read_timeout)
            if f is None:
                if source.end_of_stream:
                    break
                idle += read_timeout
                if idle >= max_idle:
                    log.warning("no frame for %.0f s; stopping", idle)
                    break
                continue
            idle = 0.0
            rec.submit(f)
            if progress is not None and time.monotonic() - last >= progress_interval:
                last = time.monotonic()
                progress(rec.stats)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        try:
            source.stop()
        finally:
            stats = rec.stop(extra_stats={"interrupted": interrupted})
    return stats
