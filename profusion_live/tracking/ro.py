"""Randomized optimization (RO) of a camera pose against a TSDF (METHOD.md §3).

Each iteration samples K candidate poses around the current one (a fixed well-spread particle
set scaled by the search size ``s``), scores each by the mean |tsdf| of the frame's sampled depth
points in the volume (``ops.ro_fitness``), and moves to the weighted mean of the improving
particles ("advantage set"). The search size follows the fitness; the (K, pixel stride) level
advances on success and resets on failure.
"""
from __future__ import annotations

import dataclasses
import time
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

    def __init__(self, depth: np.ndarray, intr: Intrinsics, depth_min: float = 0.1, depth_max: float = 8.0,
                 device: str | torch.device = "cpu", upload=None) -> None:
        d = np.asarray(depth, dtype=np.float32)
        self.depth = d
        self.intr = intr
        self.depth_min, self.depth_max = depth_min, depth_max
        self.device = torch.device(device)
        """Where the points are sampled and RO runs (the volume's device)."""
        self._upload = upload  # ops.device.Uploader of the volume (pinned copies), or None
        self._usable: np.ndarray | None = None
        self._dt: torch.Tensor | None = None
        self._cache: dict[tuple[int, int], np.ndarray] = {}
        self._tcache: dict[tuple[int, int], torch.Tensor] = {}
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
        stride, v0, key = self._grid(stride, offset)
        pts = self._cache.get(key)
        if pts is not None:
            return pts
        if self.device.type != "cpu":
            pts = self._cache[key] = self.sample_tensor(stride, offset).cpu().numpy()
            return pts
        pts = self._cache[key] = self.sample_grid(stride, v0)
        return pts

    def sample_grid(self, stride: int, v0: int) -> np.ndarray:
        """Points of the usable pixels on the grid of pixel ``stride`` starting at ``v0`` (no width scaling,
        not cached): the C++ kernel where built, else :meth:`sample_numpy`."""
        if ops.has_kernel("ro_sample_points"):
            it = self.intr
            return ops.ro_sample_points(self.depth_tensor, stride, v0, it.fx, it.fy, it.cx, it.cy, self.depth_min,
                                        self.depth_max).numpy()
        return self.sample_numpy(stride, v0)

    def _grid(self, stride: int, offset: int) -> tuple[int, int, tuple[int, int]]:
        """(stride, first row/column v0, cache key) of a sub-grid given for 640-pixel-wide images."""
        w_img = self.depth.shape[1]
        if w_img != 640:
            s_eff = max(1, round(stride * w_img / 640.0))
            offset, stride = (offset % stride) * s_eff // stride, s_eff
        o = offset % stride
        v0 = max(o, 1) if o >= 1 else o + stride  # first row/column (row 0 has no upper neighbour)
        return stride, v0, (stride, o)

    def sample_tensor(self, stride: int, offset: int) -> torch.Tensor:
        """:meth:`sample` as a float32 tensor on :attr:`device` (on a GPU sampled there, the points never
        leave it; on the CPU it shares memory with :meth:`sample`'s array)."""
        if self.device.type == "cpu":
            return torch.from_numpy(self.sample(stride, offset))
        s_eff, v0, key = self._grid(stride, offset)
        t = self._tcache.get(key)
        if t is None:
            it = self.intr
            t = self._tcache[key] = ops.ro_sample_points(self.depth_tensor, s_eff, v0, it.fx, it.fy, it.cx, it.cy,
                                                         self.depth_min, self.depth_max)
        return t

    def sample_numpy(self, stride: int, v0: int) -> np.ndarray:
        """The numpy implementation of :meth:`sample` for sub-grid origin ``v0`` (fallback and test oracle)."""
        m = self.usable[v0::stride, v0::stride]
        vv, uu = np.nonzero(m)
        z = self.depth[v0::stride, v0::stride][vv, uu]
        u = (uu * stride + v0).astype(np.float32)
        v = (vv * stride + v0).astype(np.float32)
        pts = np.empty((len(z), 3), dtype=np.float32)
        pts[:, 0] = (u - np.float32(self.intr.cx)) / np.float32(self.intr.fx) * z
        pts[:, 1] = (v - np.float32(self.intr.cy)) / np.float32(self.intr.fy) * z
        pts[:, 2] = z
        return pts

    @property
    def depth_tensor(self) -> torch.Tensor:
        """The depth as a float32 torch tensor for the kernels: on the CPU sharing memory with :attr:`depth`, on a
        GPU uploaded once (through the volume's pinned staging buffer when given)."""
        if self._dt is None:
            d = np.ascontiguousarray(self.depth)
            if self.device.type == "cpu":
                self._dt = torch.from_numpy(d)
            elif self._upload is not None:
                self._dt = self._upload("frame_depth", d)
            else:
                self._dt = torch.from_numpy(d).to(self.device)
        return self._dt


def prepare_points(depth: np.ndarray, intr: Intrinsics, depth_min: float = 0.1, depth_max: float = 8.0,
                   device: str | torch.device = "cpu", upload=None) -> FramePoints:
    """Wrap a depth image (metres) for RO sampling on ``device`` (the volume's)."""
    return FramePoints(depth, intr, depth_min, depth_max, device, upload)


@dataclass(kw_only=True)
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
    budget_stop: bool = False
    """Stopped by the time budget (live frame budget) before converging."""


class RandomizedOptimizer:
    """RO against one TSDF volume; stateless between frames (the tracker keeps the history)."""

    def __init__(self, volume: TSDFVolume, cfg: TrackingConfig) -> None:
        self.vol = volume
        self.cfg = cfg
        self.levels = [tuple(int(x) for x in lv) for lv in cfg.levels]
        if not self.levels:
            raise ValueError("tracking.levels must not be empty")
        self.sets_np = {k: particle_sets(k, cfg.particle_seed) for k, _ in self.levels}
        dev = getattr(volume, "device", torch.device("cpu"))
        self.sets_t = {k: torch.from_numpy(v).to(dev) for k, v in self.sets_np.items()}
        if any(st < 1 for _, st in self.levels):
            raise ValueError(f"tracking.levels strides must be >= 1, got {self.levels}")
        self.use_kernel_loop = True
        """Run the iterations after the first sweep in C++ (``ops.ro_loop``) when built; False: the Python loop."""

    def _step(self, pts: torch.Tensor, k: int, set_idx: int, s: np.ndarray, pose: np.ndarray,
              ref_cw: torch.Tensor, ref_intr: torch.Tensor, ref_size: tuple[int, int]) -> ops.RoStep:
        """One RO iteration (``ops.ro_step``) with particle set ``set_idx`` of level size ``k``."""
        return ops.ro_step(pts, self.sets_t[k][set_idx], s, pose, ref_cw, ref_intr, ref_size,
                           self.vol.tsdf, self.vol.dims, self.vol.geom, self.cfg.max_advantage, **self.vol.ro_args())

    def optimize(self, fp: FramePoints, starts: list[np.ndarray], ref_pose: np.ndarray,
                 ref_intr: Intrinsics, deadline: float | None = None) -> ROResult:
        """Refine the best of ``starts`` (list of 4x4 T_world_cam) against the volume.

        ``deadline`` (a ``time.perf_counter()`` time, live mode): after the first sweep and one full level
        cycle, the iterations stop once it has passed (``ROResult.budget_stop``); None: no time limit."""
        if not starts:
            raise ValueError("at least one start pose is needed")
        cfg = self.cfg
        dev = self.vol.geom.device
        ref_cw = torch.from_numpy(inv_se3(ref_pose).astype(np.float32)).to(dev)
        ref_i = torch.tensor(ref_intr.as_tuple(), dtype=torch.float32).to(dev)
        ref_size = (ref_intr.width, ref_intr.height)
        s = np.full(6, cfg.s0)
        lookups = 0
        k, stride = self.levels[0]
        pts = fp.sample_tensor(stride, 5)  # the first sweep's offset (then +5 per iteration)
        n0 = int(pts.shape[0])
        if n0 == 0:
            return ROResult(pose=starts[0], fit=1.0, start_fit=1.0, ok=False, successes=0, iterations=0,
                            start_index=0, start_fits=[1.0] * len(starts))
        # Iteration 1 from every start pose ("mix"); the lowest fit continues. Within one frame the trials and
        # whole runs are memoised on ``fp`` (same volume, same points): re-scoring a candidate set with one more
        # start (the tracker's on-demand feature retry) costs one sweep, and nothing more when it does not win.
        ref_key = (ref_pose.tobytes(), ref_intr.as_tuple(), ref_size)
        trials = []
        for st in starts:
            tkey = ("trial", ref_key, st.tobytes())
            t = fp.ro_cache.get(tkey)
            if t is None:
                t = fp.ro_cache[tkey] = self._step(pts, k, 0, s, st, ref_cw, ref_i, ref_size)
                lookups += k * n0
            trials.append(t)
        best = int(np.argmin([t.fit for t in trials]))
        start_fits = [float(t.fit) for t in trials]
        rkey = ("run", ref_key, starts[best].tobytes())
        done = fp.ro_cache.get(rkey)
        if done is not None:
            return dataclasses.replace(done, start_index=best, start_fits=start_fits, lookups=lookups)
        start = trials[best]
        budget = 0.0 if deadline is None else max(1e-6, deadline - time.perf_counter())
        min_it = 1 + len(self.levels)  # the first sweep and one full level cycle before a budget stop
        params = ops.RoLoopParams(cfg.s0, cfg.iterations, cfg.early_stop, cfg.early_stop_trans, cfg.early_stop_rot_deg,
                                  cfg.max_advantage, budget_s=budget, budget_min_iterations=min_it)
        if ops.has_kernel("ro_loop") and self.use_kernel_loop:
            loop = ops.ro_loop(
                fp.depth_tensor, fp.intr, fp.depth_min, fp.depth_max, [self.sets_t[kl] for kl, _ in self.levels],
                [st for _, st in self.levels], start, ref_cw, ref_i, ref_size, self.vol.tsdf, self.vol.dims,
                self.vol.geom, params, **self.vol.ro_args())
        else:
            loop = self._loop(fp, start, ref_cw, ref_i, ref_size, params)
        successes = int(start.ok) + loop.successes
        res = ROResult(pose=orthonormalize(loop.pose), fit=float(loop.fit), start_fit=float(start.fit0),
                       ok=successes > 0, successes=successes, iterations=loop.iterations, start_index=best,
                       start_fits=start_fits, coverage=int(start.count0), n_points=n0, lookups=lookups + loop.lookups,
                       budget_stop=loop.budget_stop)
        if not loop.budget_stop:  # a budget-stopped run is not the run the same start would give again
            fp.ro_cache[rkey] = res
        return res

    def _loop(self, fp: FramePoints, start: ops.RoStep, ref_cw: torch.Tensor, ref_i: torch.Tensor,
              ref_size: tuple[int, int], params: ops.RoLoopParams) -> ops.RoLoopResult:
        """The iterations after the first sweep, in Python (the C++ ``ops.ro_loop`` mirrors it, same arguments
        and result; fallback and oracle)."""
        p = params
        t_start = time.perf_counter()
        bstop = False
        s = np.full(6, p.s0)
        level, offset, lookups = 0, 5, 0
        pose, fit_it, ok, delta = start.pose, start.fit, start.ok, start.delta
        successes = 0
        prev_ok, s_prev = False, s
        it = 1
        cycle_start = pose.copy()
        while True:
            # Search-size rule and level schedule after every iteration.
            a = delta + 1e-3
            s_new = p.s0 * fit_it * a / np.linalg.norm(a) + 1e-3
            s = 0.9 * s_new + 0.1 * s_prev if (ok and prev_ok) else s_new
            prev_ok, s_prev = ok, s
            if ok:
                if p.early_stop and level == len(self.levels) - 1:
                    moved_t = np.linalg.norm(pose[:3, 3] - cycle_start[:3, 3])
                    moved_r = np.degrees(rotation_angle(pose[:3, :3] @ cycle_start[:3, :3].T))
                    if moved_t < p.early_trans and moved_r < p.early_rot_deg:
                        break
                level = (level + 1) % len(self.levels)
                if level == 0:
                    cycle_start = pose.copy()
            else:
                level = 0
                cycle_start = pose.copy()
            if it >= p.iterations:
                break
            if p.budget_s > 0 and it >= p.budget_min_iterations and time.perf_counter() - t_start >= p.budget_s:
                bstop = True
                break
            offset = (offset + 5) % self.levels[level][1] if self.levels[level][1] > 0 else 0
            k, stride = self.levels[level]
            pts = fp.sample_tensor(stride, offset)
            if pts.shape[0] == 0:
                ok, delta = False, np.zeros(6)
                it += 1
                continue
            set_idx = it % N_SETS
            st = self._step(pts, k, set_idx, s, pose, ref_cw, ref_i, ref_size)
            pose, fit_it, ok, delta = st.pose, st.fit, st.ok, st.delta
            lookups += k * int(pts.shape[0])
            successes += int(ok)
            it += 1
        return ops.RoLoopResult(pose, float(fit_it), successes, it, lookups, bstop)
