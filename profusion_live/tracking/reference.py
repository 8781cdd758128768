"""The paper's tracker exactly (``tracking.method: reference``, ``--method reference``), for fair comparisons.

Our default :class:`~profusion_live.tracking.tracker.Tracker` is a superset (more start candidates,
quality-gated fusion, LOST and relocalisation, early stop, width-scaled strides). This one does what the
published system does (METHOD §2-3), and nothing more:

* start candidates exactly {previous pose, previous pose x network ``T_prev_cur``} (``tracking.start: mix``,
  weights given); the lower fit after the first (10240, 32) sweep wins, ties go to the network pose. Without
  weights, or with ``tracking.start: zero``: {previous pose} only (the ROSEFusion / zero-only ablation);
* 20 RO iterations, no early stop; pixel strides 32 / 16 / 8 at every image size (no width scaling); s0 = 0.09;
* depth gate: with fewer than 50 % of the pixels at 0 < d <= 8 m, RO still runs from the previous pose without
  the network start; the refined pose is kept when an iteration succeeded, else previous x network pose (the
  previous pose without weights); the frame is never fused and does not become the frustum reference;
* failure (no iteration succeeded): zero start won -> tracked at the previous pose and fused; network start
  won -> the network start pose (the relative pose applied once), not fused;
* every other frame that passed the gate is fused: no overlap / inlier / feature tests, no LOST state;
* fusion over the whole frustum (free-space carving) of every depth > 0 (no 8 m cap, no 0.1 m floor); tracking
  uses 0 < d <= 8 m;
* single-start (zero-only) path: the first successful iteration of a frame is smoothed with s0
  (``s = 0.9 s_new + 0.1 s0``), and the per-sequence s0 is re-derived as ``0.18 * fitness_0`` whenever a
  frame's first iteration fails, carried to later frames. The two-start (mix) path always starts at 0.09.

Fixed by the method (config fields ignored here): levels, iterations, s0, max_advantage, early stop, depth
gate, depth range. Used from the config: ``start``, ``regressor_*``, ``particle_seed``.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch

from profusion_live import ops
from profusion_live.config import TrackingConfig, VolumeConfig
from profusion_live.errors import ConfigError
from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, orthonormalize
from profusion_live.tracking.particles import N_SETS, particle_sets
from profusion_live.tracking.result import PoseModel, Quality, TrackCounters, TrackResult, TrackState
from profusion_live.tracking.ro import FramePoints, ROResult

log = logging.getLogger(__name__)

__all__ = ["GATE", "ITERATIONS", "LEVELS", "MAX_ADVANTAGE", "S0", "TRACK_DEPTH_MAX", "ReferenceCounters",
           "ReferenceTracker", "tracking_valid_ratio"]

LEVELS = ((10240, 32), (3072, 16), (1024, 8))
ITERATIONS = 20
S0 = 0.09
MAX_ADVANTAGE = 200
GATE = 0.5
TRACK_DEPTH_MAX = 8.0
FIRST_OFFSET = 5


@dataclass(kw_only=True)
class ReferenceCounters(TrackCounters):
    """:class:`TrackCounters` and what only the reference counts."""

    s0_rederived: int = 0
    """Frames whose failed first iteration (single-start path) re-derived the initial search size."""


def tracking_valid_ratio(depth: np.ndarray) -> float:
    """Share of pixels with 0 < d <= 8 m (the reference's depth gate)."""
    with np.errstate(invalid="ignore"):
        return float(np.count_nonzero((depth > 0) & (depth <= TRACK_DEPTH_MAX))) / max(1, depth.size)


class ReferenceTracker:
    """The paper's tracking loop (module docstring); same ``process`` interface as :class:`Tracker`."""

    def __init__(self, volume: TSDFVolume, tcfg: TrackingConfig, vcfg: VolumeConfig,
                 regressor: PoseModel | None = None, extra_starts: object | None = None) -> None:
        if tcfg.start not in ("zero", "mix"):
            raise ConfigError(f"tracking.method 'reference' knows the starts 'mix' (previous pose and network) and "
                              f"'zero' (previous pose only), got tracking.start {tcfg.start!r}")
        if extra_starts is not None:
            raise ConfigError("tracking.method 'reference' takes no extra start candidates")
        if getattr(volume, "device", torch.device("cpu")).type != "cpu":
            raise ConfigError("tracking.method 'reference' runs on the CPU (free-space carving and its RO loop are "
                              "CPU-only): use --device cpu")
        self.vol, self.cfg, self.vcfg = volume, tcfg, vcfg
        self.sets = {k: torch.from_numpy(particle_sets(k, tcfg.particle_seed)) for k, _ in LEVELS}
        self.regressor = regressor
        if self.regressor is None and tcfg.regressor_weights and tcfg.start == "mix":
            from profusion_live.tracking.regressor import load_regressor

            self.regressor = load_regressor(tcfg.regressor_weights, tcfg.regressor_arch,
                                            ignore_keys=tuple(tcfg.regressor_ignore_keys))
        if tcfg.start == "zero":
            self.regressor = None
        self.poses: list[np.ndarray] = []
        self.prev_frame: RGBDFrame | None = None
        self.ref_pose: np.ndarray | None = None
        self.ref_intr: Intrinsics | None = None
        self.s0_seq = S0
        """Initial search size of the single-start path (re-derived after a failed first iteration)."""
        self.keyframes: tuple[()] = ()  # no relocalisation in the reference
        self.counters = ReferenceCounters()

    # ------------------------------------------------------------------ RO
    def _sample(self, fp: FramePoints, stride: int, offset: int) -> torch.Tensor:
        """Usable pixels (valid 4-neighbour normal) of the sub-grid, stride as given at every image size."""
        o = offset % stride
        key = ("reference", stride, o)
        pts = fp.ro_cache.get(key)
        if pts is None:
            v0 = max(o, 1) if o >= 1 else o + stride  # row/column 0 has no upper/left neighbour
            pts = fp.ro_cache[key] = fp.sample_grid(stride, v0)
        return torch.from_numpy(pts)

    def _step(self, pts, k, set_idx, s, pose, ref_cw, ref_i, ref_size) -> ops.RoStep:
        return ops.ro_step(pts, self.sets[k][set_idx], s, pose, ref_cw, ref_i, ref_size, self.vol.tsdf,
                           self.vol.dims, self.vol.geom, MAX_ADVANTAGE, **self.vol.ro_args())

    def optimize(self, fp: FramePoints, cands: list[tuple[str, np.ndarray]]) -> ROResult:
        """RO from the candidates (one first sweep each, the lowest fit continues; ties to the network)."""
        assert self.ref_pose is not None and self.ref_intr is not None  # set by the first frame
        single = len(cands) == 1
        ref_cw = torch.from_numpy(inv_se3(self.ref_pose).astype(np.float32))
        ref_i = torch.tensor(self.ref_intr.as_tuple(), dtype=torch.float32)
        ref_size = (self.ref_intr.width, self.ref_intr.height)
        s0 = self.s0_seq if single else S0
        s = np.full(6, s0)
        k, stride = LEVELS[0]
        pts = self._sample(fp, stride, FIRST_OFFSET)
        n0 = int(pts.shape[0])
        if n0 == 0:
            return ROResult(pose=cands[0][1], fit=1.0, start_fit=1.0, ok=False, successes=0, iterations=0,
                            start_index=0, start_fits=[1.0] * len(cands))
        trials = [self._step(pts, k, 0, s, p, ref_cw, ref_i, ref_size) for _, p in cands]
        fits = [t.fit for t in trials]
        best = min(range(len(cands)), key=lambda i: (fits[i], 0 if cands[i][0] == "regressor" else 1))
        pose, fit, ok, delta, fit0, count0, _ = trials[best]
        lookups = k * n0 * len(cands)
        if single and not ok:  # ROSEFusion: re-derive the initial search size, carried to later frames
            s0 = self.s0_seq = 0.18 * fit0
            self.counters.s0_rederived += 1
        successes = int(ok)
        smooth_first = single
        prev_ok, s_prev = False, s
        level, offset, it = 0, FIRST_OFFSET, 1
        while True:
            a = delta + 1e-3
            s_new = S0 * fit * a / np.linalg.norm(a) + 1e-3
            if ok and smooth_first:
                s = 0.9 * s_new + 0.1 * s0
                smooth_first = False
            elif ok and prev_ok:
                s = 0.9 * s_new + 0.1 * s_prev
            else:
                s = s_new
            prev_ok, s_prev = ok, s
            level = (level + 1) % len(LEVELS) if ok else 0
            if it >= ITERATIONS:
                break
            k, stride = LEVELS[level]
            offset = (offset + 5) % stride
            pts = self._sample(fp, stride, offset)
            it += 1
            if pts.shape[0] == 0:
                ok, delta = False, np.zeros(6)
                continue
            st = self._step(pts, k, (it - 1) % N_SETS, s, pose, ref_cw, ref_i, ref_size)
            pose, fit, ok, delta = st.pose, st.fit, st.ok, st.delta
            lookups += k * int(pts.shape[0])
            successes += int(ok)
        return ROResult(pose=orthonormalize(pose), fit=fit, start_fit=trials[best].fit0, ok=successes > 0,
                        successes=successes, iterations=it, start_index=best, start_fits=fits, coverage=count0,
                        n_points=n0, lookups=lookups)

    # ------------------------------------------------------------------ fusion
    def _fuse(self, frame: RGBDFrame, pose: np.ndarray) -> float:
        t0 = time.perf_counter()
        self.vol.integrate(frame.depth, frame.color, frame.intrinsics, pose, depth_max=float("inf"), carve=True)
        self.ref_pose, self.ref_intr = pose, frame.intrinsics
        return (time.perf_counter() - t0) * 1e3

    # ------------------------------------------------------------------ main
    def process(self, frame: RGBDFrame, first_pose: np.ndarray | None = None,
                deadline: float | None = None) -> TrackResult:
        """Track (and maybe fuse) one frame; ``deadline`` is ignored (the reference has no time budget)."""
        vr = tracking_valid_ratio(frame.depth)
        if not self.poses:
            pose = np.eye(4) if first_pose is None else np.asarray(first_pose, dtype=np.float64)
            ms = {"integrate": self._fuse(frame, pose)}
            self.poses.append(pose)
            self.prev_frame = frame
            return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=pose, state=TrackState.FIRST,
                               fused=True, fit=0.0, start_fit=0.0, valid_ratio=vr, ms=ms)
        prev = self.poses[-1]
        t0 = time.perf_counter()
        fp = FramePoints(frame.depth, frame.intrinsics, 0.0, TRACK_DEPTH_MAX)
        net_pose = None
        if self.regressor is not None and self.prev_frame is not None:
            T = self.regressor.relative_pose(self.prev_frame, frame)
            net_pose = orthonormalize(prev @ np.asarray(T, np.float64))
            self.counters.regressor_runs += 1
        t1 = time.perf_counter()
        ms = {"candidates": (t1 - t0) * 1e3}
        self.counters.regressor_ms += ms["candidates"] if net_pose is not None else 0.0
        gated = vr < GATE
        cands = [("zero", prev)]
        if net_pose is not None and not gated:
            cands.append(("regressor", net_pose))
        res = self.optimize(fp, cands)
        t2 = time.perf_counter()
        ms["ro"] = (t2 - t1) * 1e3
        won = cands[res.start_index][0]
        fused = False
        if gated:
            pose = res.pose if res.ok else (net_pose if net_pose is not None else prev)
            state = TrackState.GATED
            log.info("frame %d: only %.0f%% of the pixels at 0 < d <= 8 m: refined, not fused", frame.index, 100 * vr)
        elif res.ok:
            pose, state, fused = res.pose, TrackState.TRACKED, True
        elif won == "zero":  # nothing improved the previous pose: tracked there, fused
            pose, state, fused = prev, TrackState.TRACKED, True
        else:  # the network start won and nothing improved it: keep it (applied once), not fused
            pose, state = cands[res.start_index][1], TrackState.FAILED
        if won == "regressor":
            self.counters.regressor_wins += 1
        if fused:
            ms["integrate"] = self._fuse(frame, pose)
        self.poses.append(pose)
        self.prev_frame = frame
        st = {"fit": round(res.fit, 4), "successes": res.successes, "candidates": [n for n, _ in cands],
              "s0": round(self.s0_seq, 5)}
        return TrackResult(index=frame.index, timestamp=frame.timestamp, pose=pose, state=state, fused=fused,
                           fit=res.fit, start_fit=res.start_fit, start_mode=won, valid_ratio=vr, ms=ms, ro=res,
                           quality=Quality.GOOD if fused else Quality.POOR, stats=st,
                           regressor_used=net_pose is not None)
