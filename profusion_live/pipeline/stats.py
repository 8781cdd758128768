"""Live-pipeline statistics: per-stage latency, end-to-end FPS, drops, stalls, tracking states.

Each stage records into its own :class:`Latency` (one writer thread per stage, appends only), and the
main thread reads summaries for the status line and the report; a lock makes the read of a list that
another thread appends to safe without slowing the writer noticeably.
"""
from __future__ import annotations

import threading
import time
from collections import Counter
from typing import Any

import numpy as np

#: Stages, in pipeline order: ``capture`` (source.read), ``queue`` (wait in the capture queue),
#: ``track`` (tracking + fusion of one frame), ``e2e`` (frame read -> result published), ``snapshot_copy``
#: (copying the map's touched bricks on the tracking thread), ``snapshot_build`` (point cloud / mesh from a
#: copy, off the tracking thread), ``viewer`` (publishing one frame's messages).
STAGES = ("capture", "queue", "track", "e2e", "snapshot_copy", "snapshot_build", "viewer")


class Latency:
    """Samples (ms) of one stage; keeps the most recent ``keep`` for the summaries."""

    def __init__(self, keep: int = 100_000) -> None:
        self._v: list[float] = []
        self._keep = keep
        self._lock = threading.Lock()
        self.count = 0

    def add(self, ms: float) -> None:
        with self._lock:
            self._v.append(float(ms))
            self.count += 1
            if len(self._v) > self._keep:
                del self._v[: len(self._v) - self._keep]

    def values(self) -> np.ndarray:
        with self._lock:
            return np.asarray(self._v, dtype=np.float64)

    def summary(self) -> dict[str, float]:
        a = self.values()
        if a.size == 0:
            return {"n": 0, "median": 0.0, "p95": 0.0, "max": 0.0}
        return {"n": int(self.count), "median": round(float(np.median(a)), 3),
                "p95": round(float(np.percentile(a, 95)), 3), "max": round(float(a.max()), 3)}


class PipelineStats:
    """Everything the live pipeline counts. Written by the stage threads, read by the main thread."""

    def __init__(self) -> None:
        self.stage = {s: Latency() for s in STAGES}
        self.t_start = time.monotonic()
        self.t_end: float | None = None
        self.captured = 0
        """Frames the source delivered."""
        self.processed = 0
        """Frames the tracking stage ran on."""
        self.dropped_capture = 0
        """Frames replaced in the size-1 capture queue before tracking took them (live mode)."""
        self.dropped_viewer = 0
        self.dropped_snapshot = 0
        self.budget_stops = 0
        """Frames whose RO refinement the live frame budget cut short."""
        self.frame_budget_ms: float | None = None
        self.states: Counter[str] = Counter()
        self.qualities: Counter[str] = Counter()
        self.stalls: list[dict[str, float]] = []
        """One entry per period without frames longer than the stall timeout: start (s since start), seconds."""
        self.reopens = 0
        self.reopen_failures = 0
        self.snapshots = 0
        self.last_state = ""
        self.stalled_since: float | None = None
        self._lock = threading.Lock()

    # -- writers -----------------------------------------------------------------------------
    def begin(self) -> None:
        """Start the clock (the pipeline's threads start now): elapsed time and stall offsets count from here."""
        self.t_start = time.monotonic()
        self.t_end = None

    def add(self, stage: str, ms: float) -> None:
        """One latency sample (ms) of ``stage`` (one of :data:`STAGES`, or a consumer's own ``stage``)."""
        lat = self.stage.get(stage)
        if lat is None:
            lat = self.stage.setdefault(stage, Latency())
        lat.add(ms)

    def result(self, state: str, quality: str) -> None:
        with self._lock:
            self.processed += 1
            self.states[state] += 1
            self.qualities[quality] += 1
            self.last_state = state

    def stall_begin(self, since: float) -> None:
        self.stalled_since = since

    def stall_end(self, now: float) -> float:
        s = self.stalled_since
        self.stalled_since = None
        if s is None:
            return 0.0
        with self._lock:
            self.stalls.append({"start_s": round(s - self.t_start, 3), "seconds": round(now - s, 3)})
        return now - s

    def finish(self) -> None:
        if self.stalled_since is not None:
            self.stall_end(time.monotonic())
        self.t_end = time.monotonic()

    # -- readers -----------------------------------------------------------------------------
    @property
    def elapsed(self) -> float:
        return (self.t_end or time.monotonic()) - self.t_start

    def fps(self) -> float:
        """Frames tracked per second of wall time since the start (end to end)."""
        el = self.elapsed
        return self.processed / el if el > 0 else 0.0

    def status_line(self) -> str:
        tr = self.stage["track"].summary()
        e2e = self.stage["e2e"].summary()
        q = self.qualities
        parts = [f"{self.elapsed:6.1f}s", f"frames {self.processed}/{self.captured}", f"{self.fps():.1f} fps",
                 f"track {tr['median']:.0f}ms", f"e2e p95 {e2e['p95']:.0f}ms", f"dropped {self.dropped_capture}",
                 *([f"budget-cut {self.budget_stops}"] if self.budget_stops else []),
                 f"GOOD {q.get('GOOD', 0)} POOR {q.get('POOR', 0)} LOST {q.get('LOST', 0)}"]
        if self.last_state:
            parts.append(self.last_state)
        if self.stalled_since is not None:
            parts.append(f"NO FRAMES for {time.monotonic() - self.stalled_since:.1f}s")
        return " | ".join(parts)

    def as_dict(self) -> dict[str, Any]:
        el = self.elapsed
        cap = self.captured
        return {
            "wall_s": round(el, 3),
            "fps": round(self.fps(), 3),
            "capture_fps": round(cap / el, 3) if el > 0 else 0.0,
            "captured": cap,
            "processed": self.processed,
            "dropped": {"capture": self.dropped_capture, "viewer": self.dropped_viewer,
                        "snapshot": self.dropped_snapshot},
            "dropped_share": round(self.dropped_capture / cap, 4) if cap else 0.0,
            "stage_ms": {k: v.summary() for k, v in self.stage.items() if v.count},
            "states": dict(self.states),
            "quality_counts": dict(self.qualities),
            "stalls": list(self.stalls),
            "reopens": self.reopens,
            "reopen_failures": self.reopen_failures,
            "snapshots": self.snapshots,
            "frame_budget_ms": self.frame_budget_ms,
            "budget_stops": self.budget_stops,
        }
