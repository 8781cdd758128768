"""Randomized optimization (RO) of a camera pose against a TSDF (METHOD.md §3).

Each iteration samples K candidate poses around the current one (a fixed well-spread particle
set scaled by the search size ``s``), scores each by the mean |tsdf| of the frame's sampled depth
points in the volume (``ops.ro_fitness``), and moves to the weighted mean of the improving
particles ("advantage set"). The search size follows the fitness; the (K, pixel stride) level
advances on success and resets on failure.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from profusion_live import ops
from profusion_live.config import TrackingConfig
from profusion_live.frame import Intrinsics
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import inv_se3, orthonormalize, rotation_angle
from profusion_live.tracking.particles import N_SETS, particle_sets


class FramePoints:
    """Depth of one frame, back-projected on demand for the sub-grids RO samples.

    A pixel is usable when it and its 4 neighbours have valid depth (a valid normal). Only the
    sampled sub-grids are ever back-projected, and each (stride, offset) grid once per frame.
    """

    def __init__(self, depth: np.ndarray, intr: Intrinsics, depth_min: float = 0.1, depth_max: float = 8.0) -> None:
        d = np.asarray(depth, dtype=np.float32)
        self.depth = d
        self.intr = intr
        self.depth_min, self.depth_max = depth_min, depth_max
        self._usable: np.ndarray | None = None
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self.ro_cache: dict = {}
        """Per-frame memo of RO runs (see RandomizedOptimizer.optimize)."""

    @property
    def valid(self) -> np.ndarray:
        d = self.depth
        with np.errstate(invalid="ignore"):
            return (d > self.depth_min) & (d <= self.depth_max)  # NaN compares False

    @property
    def usable(self) -> np.ndarray:
        """Pixels with valid depth whose 4 neighbours have valid depth too (False on the image border)."""
        if self._usable is None:
            V = self.valid
            U = np.zeros_like(V)
            U[1:-1, 1:-1] = (V[1:-1, 1:-1] & V[:-2, 1:-1] & V[2:, 1:-1] & V[1:-1, :-2] & V[1:-1, 2:])
            self._usable = U
        return self._usable

    def sample(self, stride: int, offset: int) -> np.ndarray:
        """Camera-frame points (N x 3 float32, raster order) of the usable pixels of one sub-grid.

        ``stride`` and ``offset`` are given for 640-pixel-wide images (METHOD.md: 300 / 1200 / 4800
        pixels at strides 32 / 16 / 8) and scaled with the image width, so that other resolutions
        sample about the same number of points (identical at 640x480).
        """
        w_img = self.depth.shape[1]
        if w_img != 640:
            s_eff = max(1, int(round(stride * w_img / 640.0)))
            offset, stride = (offset % stride) * s_eff // stride, s_eff
        o = offset % stride
        key = (stride, o)
        pts = self._cache.get(key)
        if pts is not None:
            return pts
        v0 = max(o, 1) if o >= 1 else o + stride  # first row/column (row 0 has no upper neighbour)
        m = self.usable[v0::stride, v0::stride]
        vv, uu = np.nonzero(m)
        z = self.depth[v0::stride, v0::stride][vv, uu]
        u = (uu * stride + v0).astype(np.float32)
        v = (vv * stride + v0).astype(np.float32)
        pts = np.empty((len(z), 3), dtype=np.float32)
        pts[:, 0] = (u - np.float32(self.intr.cx)) / np.float32(self.intr.fx) * z
        pts[:, 1] = (v - np.float32(self.intr.cy)) / np.float32(self.intr.fy) * z
        pts[:, 2] = z
        self._cache[key] = pts
        return pts


def prepare_points(depth: np.ndarray, intr: Intrinsics, depth_min: float = 0.1, depth_max: float = 8.0) -> FramePoints:
    """Wrap a depth image (metres) for RO sampling."""
    return FramePoints(depth, intr, depth_min, depth_max)


@dataclass
class ROResult:
    pose: np.ndarray
    """Refined T_world_cam (or the start pose when no iteration succeeded)."""
    fit: float
    """Fitness after the last iteration (mean |tsdf|/trunc in [0, 1]; lower is better)."""
    start_fit: float
    """Fitness of the start pose (particle 0 of the first iteration)."""
    ok: bool
    """At least one iteration succeeded."""
    successes: int
    iterations: int
    start_index: int
    """Which candidate start pose won the first (mix) iteration."""
    start_fits: list[float] = field(default_factory=list)
    coverage: int = 0
    """Points kept (inside the reference frustum and the volume) at the start pose, first iteration."""
    n_points: int = 0
    """Points sampled in the first iteration."""
    lookups: int = 0
    """Total point lookups (K x N summed over iterations), for throughput figures."""


def _deltas(P: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Translation, quaternion vector and scalar parts of particles ``P`` scaled by ``s`` (as the kernel)."""
    dt = P[:, :3] * s[:3]
    qv = P[:, 3:] * s[3:]
    n2 = (qv * qv).sum(1)
    over = n2 > 1.0
    if over.any():
        qv = qv.copy()
        qv[over] /= np.sqrt(n2[over])[:, None]
        n2 = np.minimum(n2, 1.0)
    qw = np.sqrt(np.maximum(0.0, 1.0 - n2))
    return dt, qv, qw


def _quat_rot(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w), Hamilton convention (as the kernel)."""
    return np.array([[1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
                     [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
                     [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)]])


def apply_delta(pose: np.ndarray, dt: np.ndarray, q: np.ndarray) -> np.ndarray:
    """``R' = dR R``, ``t' = t + dt`` with dR from the unit quaternion (x, y, z, w).

    No re-orthonormalisation here: dR is orthonormal to 1e-16, so 20 iterations drift by ~1e-15;
    :meth:`RandomizedOptimizer.optimize` projects its final pose onto SE(3) once.
    """
    out = np.empty((4, 4))
    out[:3, :3] = _quat_rot(*(float(v) for v in q)) @ pose[:3, :3]
    out[:3, 3] = pose[:3, 3] + dt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


class RandomizedOptimizer:
    """RO against one TSDF volume; stateless between frames (the tracker keeps the history)."""

    def __init__(self, volume: TSDFVolume, cfg: TrackingConfig) -> None:
        self.vol = volume
        self.cfg = cfg
        self.levels = [tuple(int(x) for x in lv) for lv in cfg.levels]
        if not self.levels:
            raise ValueError("tracking.levels must not be empty")
        self.sets_np = {k: particle_sets(k, cfg.particle_seed) for k, _ in self.levels}
        self.sets_t = {k: torch.from_numpy(v) for k, v in self.sets_np.items()}
        self._ref_key: tuple | None = None

    def _fitness(self, pts: torch.Tensor, k: int, set_idx: int, s: np.ndarray, pose: np.ndarray,
                 ref_cw: torch.Tensor, ref_intr: torch.Tensor, ref_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        sums, cnts = ops.ro_fitness(
            pts, self.sets_t[k][set_idx], torch.from_numpy(s.astype(np.float32)),
            torch.from_numpy(pose.astype(np.float32)), ref_cw, ref_intr, ref_size,
            self.vol.tsdf, self.vol.dims, self.vol.geom)
        cnt = cnts.numpy().astype(np.int64)
        fit = np.where(cnt > 0, sums.numpy().astype(np.float64) / np.maximum(cnt, 1), 1.0)
        return fit, cnt

    def _step(self, fit: np.ndarray, cnt: np.ndarray, P: np.ndarray, s: np.ndarray, pose: np.ndarray):
        """One RO update from scored particles: (new pose, fit, success, |delta| 6-vector)."""
        f0, c0 = fit[0], cnt[0]
        better = np.flatnonzero((fit[1:] < f0) & (cnt[1:] > c0 / 2))[: self.cfg.max_advantage] + 1
        if better.size == 0:
            return pose, float(f0), False, np.zeros(6)
        w = f0 - fit[better]
        wsum = w.sum()
        dt, qv, qw = _deltas(P[better].astype(np.float64), s)
        dt_m = (w[:, None] * dt).sum(0) / wsum
        q = np.concatenate([(w[:, None] * qv).sum(0) / wsum, [(w * qw).sum() / wsum]])
        q /= np.linalg.norm(q)
        new_fit = float((w * fit[better]).sum() / wsum)
        return apply_delta(pose, dt_m, q), new_fit, True, np.abs(np.concatenate([dt_m, q[:3]]))

    def optimize(self, fp: FramePoints, starts: list[np.ndarray], ref_pose: np.ndarray,
                 ref_intr: Intrinsics) -> ROResult:
        """Refine the best of ``starts`` (list of 4x4 T_world_cam) against the volume."""
        if not starts:
            raise ValueError("at least one start pose is needed")
        cfg = self.cfg
        ref_cw = torch.from_numpy(inv_se3(ref_pose).astype(np.float32))
        ref_i = torch.tensor(ref_intr.as_tuple(), dtype=torch.float32)
        ref_size = (ref_intr.width, ref_intr.height)
        s = np.full(6, cfg.s0)
        level, offset, lookups = 0, 5, 0
        k, stride = self.levels[0]
        pts = torch.from_numpy(fp.sample(stride, offset))
        n0 = int(pts.shape[0])
        if n0 == 0:
            return ROResult(starts[0], 1.0, 1.0, False, 0, 0, 0, [1.0] * len(starts), 0, 0, 0)
        # Iteration 1 from every start pose ("mix"); the lowest fit continues.
        P = self.sets_np[k][0]
        trials = []
        for st in starts:
            fit, cnt = self._fitness(pts, k, 0, s, st, ref_cw, ref_i, ref_size)
            lookups += k * n0
            trials.append((self._step(fit, cnt, P, s, st), fit[0], cnt[0]))
        best = int(np.argmin([t[0][1] for t in trials]))
        (pose, fit_it, ok, delta), start_fit, coverage = trials[best]
        start_fits = [float(t[0][1]) for t in trials]
        successes = int(ok)
        prev_ok, s_prev = False, s
        it = 1
        cycle_start = pose.copy()
        while True:
            # Search-size rule and level schedule after every iteration.
            a = delta + 1e-3
            s_new = cfg.s0 * fit_it * a / np.linalg.norm(a) + 1e-3
            s = 0.9 * s_new + 0.1 * s_prev if (ok and prev_ok) else s_new
            prev_ok, s_prev = ok, s
            if ok:
                if cfg.early_stop and level == len(self.levels) - 1:
                    moved_t = np.linalg.norm(pose[:3, 3] - cycle_start[:3, 3])
                    moved_r = np.degrees(rotation_angle(pose[:3, :3] @ cycle_start[:3, :3].T))
                    if moved_t < cfg.early_stop_trans and moved_r < cfg.early_stop_rot_deg:
                        break
                level = (level + 1) % len(self.levels)
                if level == 0:
                    cycle_start = pose.copy()
            else:
                level = 0
                cycle_start = pose.copy()
            if it >= cfg.iterations:
                break
            offset = (offset + 5) % self.levels[level][1] if self.levels[level][1] > 0 else 0
            k, stride = self.levels[level]
            pts = torch.from_numpy(fp.sample(stride, offset))
            if pts.shape[0] == 0:
                ok, delta = False, np.zeros(6)
                it += 1
                continue
            set_idx = it % N_SETS
            fit, cnt = self._fitness(pts, k, set_idx, s, pose, ref_cw, ref_i, ref_size)
            lookups += k * int(pts.shape[0])
            pose, fit_it, ok, delta = self._step(fit, cnt, self.sets_np[k][set_idx], s, pose)
            successes += int(ok)
            it += 1
        return ROResult(pose=orthonormalize(pose), fit=float(fit_it), start_fit=float(start_fit), ok=successes > 0,
                        successes=successes, iterations=it, start_index=best, start_fits=start_fits,
                        coverage=int(coverage), n_points=n0, lookups=lookups)
