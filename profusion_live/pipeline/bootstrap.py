"""Online revision of the first seconds: the bootstrap frames tracked again backwards, re-integrated in the map.

Under fast motion the first frames of a scan are registered against a map of one or two views. The offline global
pass (:mod:`profusion_live.pipeline.refuse`) fixes them after the run; this does it *during* the run, for every
caller of :meth:`Reconstruction.step <profusion_live.pipeline.reconstruct.Reconstruction.step>` (``reconstruct``,
``replay`` and the live pipeline; ``tracking.bootstrap_revise``):

1. **keep**: the frames among the first ``tracking.global_reverse_frames`` of the source (90: 3 s at 30 FPS, whatever
   the stride) that got a result are kept in memory (undistorted depth + colour, as they were fused) with their
   first-pass results: ~2.1 MB a 640x480 frame (float32 depth + RGB), ~190 MB for 90 frames; freed once revised.
2. **reverse pass** (:func:`refuse.reverse_pass <profusion_live.pipeline.refuse.reverse_pass>`): at the first frame
   past that window, a background thread tracks the kept frames in reverse order with a fresh tracker into a
   *separate*, fresh sparse volume (the main volume is not touched: the run keeps tracking against it), from the
   first-pass pose of the last of them (the joint), at a lower CPU priority (:data:`BACKGROUND_NICE`). The tracked
   frames take its poses, the joint and the frames it does not track keep theirs, single mis-registered frames are
   fixed (:func:`refuse.adopt_reverse <profusion_live.pipeline.refuse.adopt_reverse>`). A live run (one with a frame
   deadline) applies the result as soon as the pass has ended; offline runs and replays at the n-th frame after the
   one that started it (n: the frames it revises), waiting for it there if needed, so that they are reproducible.
3. **re-integration** (BundleFusion's), on the tracking thread between frames: each revised frame that was fused is
   de-integrated from the main volume at its first-pass pose and integrated at its new pose
   (``tracking.bootstrap_frames_per_step`` frames before each following frame, 0: all at once), and its result
   replaced in ``rec.results`` (and a keyframe's pose in the tracker's keyframe store), one frame at a time, so the
   trajectory always describes the volume. De-integration is exact up to float16 rounding while no voxel weight
   reached ``volume.max_weight`` (40); above the cap it removes 1/40 of the voxel's running average.

**The world.** The offline pass moves the whole trajectory so that the first frame keeps its pose (the first
camera defines the world). Online that would move every frame tracked after the window too, which are fused
already — re-fusing all of them at every revision — so here the world stays attached to the map: the joint and
every later frame keep their poses and the first frame moves by the revision (``report.json``
``bootstrap.first_frame_move_cm``). When the stream ends inside the window (fewer frames than
``global_reverse_frames``), the revision runs at :meth:`close <profusion_live.pipeline.reconstruct.Reconstruction.close>`,
every frame is in the window, and the world is kept as the offline pass keeps it: the poses are then those of the
offline pass's reverse step. With ``tracking.global_pass`` also on, the offline pass reuses this revision (no second
reverse pass) and fuses the sequence again.

Not revised: method 'reference', free-space carving (de-integration does not undo carving) and volumes off the CPU
(de-integration has no CUDA body yet); the report says why (``bootstrap.skipped``). Ctrl-C: a running reverse pass
is stopped after its current frame and abandoned (the first-pass poses and map stay); the outputs are written.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from profusion_live.frame import RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.pipeline.refuse import adopt_reverse, fusion_depth, keep_world, reverse_pass
from profusion_live.tracking.keyframes import pose_distance

if TYPE_CHECKING:
    from profusion_live.pipeline.reconstruct import Reconstruction
    from profusion_live.tracking.result import TrackResult

log = logging.getLogger(__name__)

__all__ = ["BootstrapRevision", "skip_reason"]

JOIN_TIMEOUT_S = 30.0
"""How long closing waits for a stopped reverse pass to finish its current frame."""
BACKGROUND_NICE = 10
"""Linux: the reverse pass's thread (and the OpenMP workers it starts) runs at this nice value, below the tracking
loop, so that on a machine with few cores it takes the time the live loop leaves rather than half of it."""


def _lower_priority() -> None:
    """Lower the calling thread's CPU priority (Linux: a thread is a task with its own nice value, inherited by the
    threads it creates; elsewhere PRIO_PROCESS would renice the whole process: nothing is done)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, max(os.getpriority(os.PRIO_PROCESS, tid), BACKGROUND_NICE))
    except (AttributeError, OSError) as e:
        log.debug("bootstrap revision: the background thread keeps its priority: %s", e)


def skip_reason(rec: Reconstruction) -> str | None:
    """Why the run's first seconds cannot be revised online (None: they can)."""
    tc, vol = rec.cfg.tracking, rec.volume
    if tc.global_reverse_frames < 2:
        return "tracking.global_reverse_frames < 2"
    if tc.method == "reference":
        return "method 'reference'"
    if vol.carve_free_space:
        return "free-space carving (de-integration does not undo it)"
    if vol.device.type != "cpu":
        return f"the volume is on {vol.device} (de-integration runs on the CPU only)"
    return None


def fresh_volume(rec: Reconstruction) -> TSDFVolume:
    """An empty sparse volume placed and configured as ``rec``'s is now: the same window (voxel centres are computed
    in float32 from its corner), so that the reverse pass sees what it would see in ``rec``'s emptied volume, as the
    offline pass runs it; a dense volume is matched by a sparse one that does not grow."""
    v, m = rec.vcfg, rec.volume
    vol = TSDFVolume(m.dims, m.voxel_size, m.origin, trunc=m.trunc, max_weight=m.max_weight, depth_max=m.depth_max,
                     mark_stride=m.mark_stride, device=m.device, weighting=m.weighting, sparse=True, grow=m.grow,
                     max_memory=m.max_memory, ro_cache=v.ro_cache)
    vol.carve_free_space = m.carve_free_space
    return vol


class BootstrapRevision:
    """The online revision of one :class:`Reconstruction`'s first seconds (see the module docstring).

    The reconstruction calls :meth:`before` with every frame before tracking it, :meth:`keep` with every result and
    :meth:`finish` when it closes; :attr:`summary` goes to ``report.json`` (``bootstrap``)."""

    def __init__(self, rec: Reconstruction) -> None:
        self.rec = rec
        self.window = int(rec.cfg.tracking.global_reverse_frames)
        self.per_step = max(0, int(rec.cfg.tracking.bootstrap_frames_per_step))
        self.frames: list[RGBDFrame] = []
        """The kept frames of the window, in order (freed once revised)."""
        self.first: list[TrackResult] = []
        """The first pass's results of the window (kept after the revision: the offline pass reads them)."""
        self.state = "collecting"
        """collecting -> reversing -> applying -> done; or skipped / abandoned / failed."""
        self.summary: dict[str, Any] = {"window": self.window}
        self.defer_fusion = False
        """Set by the caller when the offline global pass fuses the sequence again after the run: a revision at
        :meth:`finish` then updates the poses only (no re-integration that the re-fusion would redo)."""
        self._at_end = False
        self._since = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._out: tuple[list[TrackResult], dict[str, Any]] | None = None
        self._error: BaseException | None = None
        self._pending: list[int] = []
        self._new: list[TrackResult] = []
        self._apply_ms: list[float] = []
        self._t_start = 0.0
        why = skip_reason(rec)
        if why is not None:
            self.state = "skipped"
            self.summary["skipped"] = why
            log.info("bootstrap revision off: %s", why)

    @property
    def revised(self) -> bool:
        """The revision was applied (poses replaced; the map re-integrated unless deferred)."""
        return self.state == "done"

    @property
    def running(self) -> bool:
        """The reverse pass is running (in its background thread)."""
        return self._thread is not None and self._thread.is_alive()

    # ------------------------------------------------------------------ per frame (tracking thread)
    def before(self, frame: RGBDFrame, live: bool = False) -> None:
        """Before ``frame`` is tracked: start the reverse pass at the first frame past the window; apply a finished
        one (re-integrate up to ``per_step`` frames). ``live`` (a run with a frame deadline): the pass is applied as
        soon as it has ended; else at the n-th frame after the one that started it (n: the frames it revises;
        waiting for it there if needed), so that offline runs and replays are reproducible."""
        if self.state not in ("collecting", "reversing", "applying"):
            return
        t0 = time.perf_counter()
        if self.state == "collecting" and self.frames and frame.index - self.frames[0].index >= self.window:
            self._start()
        elif self.state == "reversing":
            self._since += 1
            if live and not self.running or not live and self._since >= len(self.frames):
                self._wait()
                self._collect()
                self.summary["applied_from_index"] = frame.index
        if self.state == "applying":
            self._apply(self.per_step)
        if self.state != "collecting":
            ms = (time.perf_counter() - t0) * 1e3
            self.summary["stall_ms_max"] = round(max(ms, self.summary.get("stall_ms_max", 0.0)), 1)

    def keep(self, frame: RGBDFrame, res: TrackResult) -> None:
        """Keep a frame of the window with its first-pass result."""
        if self.state == "collecting":
            self.frames.append(frame)
            self.first.append(res)

    def finish(self, interrupted: bool = False) -> None:
        """End of the run: revise a stream that ended inside the window (unless ``interrupted``), wait for a running
        reverse pass and apply it; stop and abandon it when ``interrupted`` (or on Ctrl-C while waiting)."""
        t0, state0 = time.perf_counter(), self.state
        try:
            if self.state == "collecting" and not interrupted:
                if len(self.frames) < 2:
                    self.state = "skipped"
                    self.summary["skipped"] = f"{len(self.frames)} frame(s) in the run"
                    return
                self._at_end = True
                self._start()
            if self.state == "reversing":
                if interrupted:
                    self._abandon("interrupted")
                    return
                self._wait()
                self._collect()
            if self.state == "applying":
                self._apply(0, fuse=not self.defer_fusion)
        except KeyboardInterrupt:  # Ctrl-C while waiting: keep what is applied, write the outputs
            self.rec.interrupted = True
            self._abandon("interrupted")
        finally:
            if self.state in ("collecting", "done", "abandoned", "failed", "skipped"):
                self.frames = []
            if self.state != state0:  # the time closing took for it (a shorter stream: the whole revision)
                self.summary["close_ms"] = round((time.perf_counter() - t0) * 1e3, 1)

    # ------------------------------------------------------------------ steps
    def _start(self) -> None:
        self.state = "reversing"
        self.first = list(self.first)
        self.summary.update(frames=len(self.frames), at_end_of_stream=self._at_end,
                            trigger_after_index=self.first[-1].index)
        self._t_start = time.perf_counter()
        self._thread = threading.Thread(target=self._reverse, name="profusion-bootstrap", daemon=True)
        self._thread.start()
        log.info("bootstrap revision: tracking the first %d frames again backwards%s", len(self.frames),
                 " (end of stream)" if self._at_end else " in the background")

    def _reverse(self) -> None:
        """The background thread: the reverse pass into a fresh volume (freed when it ends)."""
        _lower_priority()
        try:
            frames = self.frames[::-1]
            vol = fresh_volume(self.rec)
            self._out = reverse_pass(self.rec, frames, pose0=self.first[-1].pose, vol=vol, stop=self._stop)
            self.summary["reverse_volume_mb"] = round(vol.memory_bytes / 2**20, 1)
        except BaseException as e:  # noqa: BLE001 - surfaced on the tracking thread by _collect
            self._error = e
        finally:
            self.summary["reverse_ms"] = round((time.perf_counter() - self._t_start) * 1e3, 1)

    def _wait(self) -> None:
        assert self._thread is not None
        t0 = time.perf_counter()
        while self._thread.is_alive():
            self._thread.join(0.1)
        self.summary["wait_ms"] = round((time.perf_counter() - t0) * 1e3, 1)

    def _abandon(self, why: str) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(JOIN_TIMEOUT_S)
            if self._thread.is_alive():
                log.error("bootstrap revision: the reverse pass did not stop within %.0f s", JOIN_TIMEOUT_S)
        if self.state == "reversing":
            self.state = "abandoned"
            self.summary["abandoned"] = why
            log.warning("bootstrap revision %s: the first-pass poses of the first %d frames are kept", why,
                        len(self.first))
        elif self.state == "applying":  # each frame is applied whole: the trajectory still describes the map
            self.state = "abandoned"
            self.summary["abandoned"] = f"{why} while re-integrating ({len(self._pending)} frames left at their " \
                                        "first-pass poses)"
            log.warning("bootstrap revision %s", self.summary["abandoned"])
        self.frames = []

    def _collect(self) -> None:
        """The reverse pass ended: compute the window's new results and queue the re-integration."""
        if self._error is not None:
            self.state = "failed"
            self.frames = []
            raise self._error
        assert self._out is not None
        rev, self.summary["reverse"] = self._out
        self._out = None
        new, self.summary["reverse"]["spikes"] = adopt_reverse(self.first, rev)
        if self._at_end:  # every result is in the window: keep the world as the offline pass does
            new = keep_world(self.first[0], new)
        moves = [pose_distance(a.pose, b.pose) for a, b in zip(self.first, new)]
        self.summary.update(
            tracked=self.summary["reverse"]["tracked"],
            max_move_cm=round(100 * max((m[0] for m in moves), default=0.0), 2),
            max_move_deg=round(max((m[1] for m in moves), default=0.0), 2),
            first_frame_move_cm=round(100 * moves[0][0], 2), first_frame_move_deg=round(moves[0][1], 2))
        self._new = new
        # nearest the joint first: the part of the map the run tracks against now
        self._pending = [k for k in range(len(new) - 1, -1, -1)
                         if not np.allclose(new[k].pose, self.first[k].pose, rtol=0.0, atol=1e-9)
                         or new[k].fused != self.first[k].fused]
        self.summary["reintegrated"] = 0
        self.state = "applying"

    def _apply(self, n: int, fuse: bool = True) -> None:
        """Re-integrate the next ``n`` queued frames (0: all) in the main volume (``fuse`` False: poses only, for a
        volume that is fused again afterwards) and replace their results, one frame at a time."""
        rec = self.rec
        t0 = time.perf_counter()
        depth_min = rec.vcfg.depth_min
        vol = rec.volume
        kfs = {kf.index: kf for kf in getattr(getattr(rec.tracker, "keyframes", None), "frames", [])}
        for _ in range(len(self._pending) if n <= 0 else min(n, len(self._pending))):
            k = self._pending.pop(0)  # first: a Ctrl-C inside never makes the frame de-integrated twice
            old, new, fr = self.first[k], self._new[k], self.frames[k]
            if fuse:
                d = fusion_depth(fr.depth, depth_min)
                if old.fused:
                    vol.deintegrate(d, fr.color, fr.intrinsics, old.pose)
                if new.fused:  # out of turn: the RO cache stays with the live view
                    vol.integrate(d, fr.color, fr.intrinsics, new.pose, follow=False)
                self.summary["reintegrated"] += 1
            assert rec.results[k].index == new.index, "the window is the head of the results"
            rec.results[k] = new
            kf = kfs.get(new.index)
            if kf is not None:
                kf.pose = new.pose
        self._apply_ms.append((time.perf_counter() - t0) * 1e3)
        self.summary["reintegrate_ms"] = round(sum(self._apply_ms), 1)
        self.summary["reintegrate_steps"] = len(self._apply_ms)
        if not self._pending:
            self.state = "done"
            self.frames = []
            s = self.summary
            log.info("bootstrap revision: %d of %d frames re-tracked backwards, moved up to %.1f cm / %.2f deg; "
                     "reverse pass %.1f s, re-integration %.0f ms in %d step(s)", s["tracked"], s["frames"],
                     s["max_move_cm"], s["max_move_deg"], s["reverse_ms"] / 1e3, s["reintegrate_ms"],
                     s["reintegrate_steps"])

    def report(self) -> dict[str, Any]:
        """The ``report.json`` entry."""
        out = {"state": self.state, **self.summary}
        if self.state in ("reversing", "applying"):
            out["pending"] = len(self._pending)
        return out

