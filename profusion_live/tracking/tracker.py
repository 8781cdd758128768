"""Frame-to-model tracking: start-pose candidates, RO refinement, depth gate, failure rule.

The tracker knows nothing of threads or files: feed it frames, it returns a pose per frame and
fuses the frames it trusts into the volume it owns a reference to.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from profusion_live.config import TrackingConfig, VolumeConfig
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, orthonormalize
from profusion_live.tracking.ro import RandomizedOptimizer, ROResult, prepare_points

log = logging.getLogger(__name__)

START_MODES = ("zero", "const_vel", "mix")


@dataclass
class TrackResult:
    index: int
    timestamp: float
    pose: np.ndarray
    state: str
    """'first' (defines the world), 'tracked' (refined and fused), 'failed' (RO found no improvement:
    start pose kept, not fused) or 'gated' (too little valid depth: last fused pose kept, not fused)."""
    fused: bool
    fit: float = 1.0
    start_fit: float = 1.0
    start_mode: str = ""
    valid_ratio: float = 0.0
    ms: dict = field(default_factory=dict)
    ro: ROResult | None = None


class Tracker:
    """PROFusion tracking loop without a learned regressor: zero-motion / constant-velocity starts."""

    def __init__(self, volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig,
                 extra_starts=None) -> None:
        if tcfg.start not in START_MODES:
            raise ValueError(f"tracking.start must be one of {START_MODES}, got {tcfg.start!r}")
        self.vol = volume
        self.cfg = tcfg
        self.vcfg = vcfg
        self.ro = RandomizedOptimizer(volume, tcfg)
        self.extra_starts = extra_starts  # callable(frame, tracker) -> list[(name, pose)], for later initialisers
        self.poses: list[np.ndarray] = []
        self.last_fused_pose: np.ndarray | None = None
        self.last_fused_intr: Intrinsics | None = None

    def candidates(self, frame: RGBDFrame) -> list[tuple[str, np.ndarray]]:
        prev = self.poses[-1]
        out: list[tuple[str, np.ndarray]] = []
        if self.cfg.start in ("zero", "mix"):
            out.append(("zero", prev))
        if self.cfg.start in ("const_vel", "mix"):
            if len(self.poses) >= 2:
                vel = inv_se3(self.poses[-2]) @ prev  # T_prev2_prev
                out.append(("const_vel", orthonormalize(prev @ vel)))
            elif self.cfg.start == "const_vel":
                out.append(("zero", prev))
        if self.extra_starts is not None:
            out.extend(self.extra_starts(frame, self))
        return out

    def _fuse(self, frame: RGBDFrame, pose: np.ndarray) -> float:
        t0 = time.perf_counter()
        depth = frame.depth
        if self.vcfg.depth_min > 0:
            depth = np.where(depth >= self.vcfg.depth_min, depth, 0).astype(np.float32)
        self.vol.integrate(depth, frame.color, frame.intrinsics, pose)
        self.last_fused_pose = pose
        self.last_fused_intr = frame.intrinsics
        return (time.perf_counter() - t0) * 1e3

    def process(self, frame: RGBDFrame, first_pose: np.ndarray | None = None) -> TrackResult:
        vr = frame.valid_ratio
        if not self.poses:
            pose = np.eye(4) if first_pose is None else np.asarray(first_pose, dtype=np.float64)
            ms = {"integrate": self._fuse(frame, pose)}
            self.poses.append(pose)
            return TrackResult(frame.index, frame.timestamp, pose, "first", True, 0.0, 0.0, "", vr, ms)
        if vr < self.cfg.min_valid_depth:
            pose = self.last_fused_pose
            self.poses.append(pose)
            log.info("frame %d: only %.0f%% valid depth (< %.0f%%): not tracked, not fused",
                     frame.index, 100 * vr, 100 * self.cfg.min_valid_depth)
            return TrackResult(frame.index, frame.timestamp, pose, "gated", False, 1.0, 1.0, "", vr, {})
        t0 = time.perf_counter()
        fp = prepare_points(frame.depth, frame.intrinsics, self.vcfg.depth_min, self.vcfg.depth_max)
        cands = self.candidates(frame)
        t1 = time.perf_counter()
        res = self.ro.optimize(fp, [p for _, p in cands], self.last_fused_pose, self.last_fused_intr)
        t2 = time.perf_counter()
        ms = {"prepare": (t1 - t0) * 1e3, "ro": (t2 - t1) * 1e3}
        mode = cands[res.start_index][0]
        if res.ok:
            ms["integrate"] = self._fuse(frame, res.pose)
            state, fused, pose = "tracked", True, res.pose
        else:
            pose = cands[res.start_index][1]
            state, fused = "failed", False
            log.info("frame %d: RO found no improving particle: start pose kept, not fused", frame.index)
        self.poses.append(pose)
        return TrackResult(frame.index, frame.timestamp, pose, state, fused, res.fit, res.start_fit, mode, vr, ms, res)
