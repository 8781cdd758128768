"""Dense point-to-TSDF refinement of the RO pose (sub-voxel accuracy), with a rejection rule.

RO is a sampling search with nearest-voxel lookups: its answer is only as fine as its last search size.
This step polishes it with a few Gauss-Newton iterations on the trilinear TSDF: residual = signed
distance of each sampled depth point (``ops.refine_accumulate``: all 8 interpolation corners observed,
Huber loss), coarse to fine over pixel strides. The pose is perturbed on the right, ``T exp(xi)``.

Rejection rule (robustness can never get worse than RO alone): the refined pose is kept only when
- enough points are usable (``refine_min_points`` at the finest stride, at RO's pose),
- the robust cost at the finest stride does not rise: mean Huber cost over the sampled points, where a
  point without a valid interpolation counts as a maximal residual (= trunc), so losing points costs too,
- and the move from RO's pose stays within ``refine_max_trans`` / ``refine_max_rot_deg``.
Each step is restricted to the directions the frame's geometry constrains (eigen-directions of JᵀWJ,
rotation scaled by the mean depth, weaker than ``refine_degenerate`` x the strongest keep RO's estimate),
so that a view of a single wall cannot slide the pose along it.
Otherwise RO's pose is returned unchanged.
"""
from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import torch

from profusion_live import ops
from profusion_live.config import TrackingConfig
from profusion_live.fusion.volume import TSDFVolume
from profusion_live.geometry import orthonormalize, rotation_angle
from profusion_live.tracking.ro import FramePoints

log = logging.getLogger(__name__)

__all__ = ["DenseRefiner", "RefineResult", "refine_enabled", "refine_pose", "se3_exp"]


@dataclass(kw_only=True)
class RefineResult:
    pose: np.ndarray
    """The refined T_world_cam when accepted, else the input (RO) pose, unchanged."""
    accepted: bool
    reason: str
    """'ok', 'few_points' (too little usable depth / overlap), 'cost_rose', 'too_far' or 'singular'."""
    raw_pose: np.ndarray
    """The unguarded Gauss-Newton result (equal to the input when no iteration ran)."""
    cost0: float = math.nan
    """Robust cost at the input pose (finest stride; see the module docstring)."""
    cost1: float = math.nan
    """Robust cost at ``raw_pose``."""
    n0: int = 0
    """Usable points at the input pose (finest stride)."""
    n1: int = 0
    iterations: int = 0
    move: tuple[float, float] = (0.0, 0.0)
    """Distance of ``raw_pose`` from the input: (metres, degrees)."""
    ms: float = 0.0
    """Wall time of the step (milliseconds)."""
    cpu_ms: float = 0.0
    """CPU time of the calling thread in the step (milliseconds): what it costs on an idle core."""


def refine_enabled(cfg: TrackingConfig) -> bool:
    """The refinement runs in our method when ``tracking.refine`` is set (never in ``method: reference``)."""
    return bool(getattr(cfg, "refine", False)) and getattr(cfg, "method", "ours") != "reference"


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """4x4 exp of the twist xi = (rho, omega) (SE(3): Rodrigues rotation and its left Jacobian)."""
    rho, w = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    th = float(np.linalg.norm(w))
    K = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    if th < 1e-9:
        R = np.eye(3) + K
        V = np.eye(3) + 0.5 * K
    else:
        a, b = math.sin(th) / th, (1 - math.cos(th)) / th ** 2
        R = np.eye(3) + a * K + b * K @ K
        V = np.eye(3) + b * K + (1 - a) / th ** 2 * K @ K
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ rho
    return T


class DenseRefiner:
    """Refines poses against one volume with the schedule of a :class:`TrackingConfig`."""

    def __init__(self, volume: TSDFVolume, cfg: TrackingConfig, simd: int = -1) -> None:
        self.vol = volume
        self.levels = tuple((int(s), int(n)) for s, n in cfg.refine_levels)
        if not self.levels or any(s < 1 or n < 0 for s, n in self.levels):
            raise ValueError(f"tracking.refine_levels must be (stride >= 1, iterations >= 0) pairs, got "
                             f"{cfg.refine_levels!r}")
        self.huber = float(cfg.refine_huber)
        self.max_trans = float(cfg.refine_max_trans)
        self.max_rot = float(cfg.refine_max_rot_deg)
        self.min_points = int(cfg.refine_min_points)
        self.degenerate = float(cfg.refine_degenerate)
        self.simd = simd

    def _terms(self, pts: torch.Tensor, pose: np.ndarray) -> ops.RefineTerms:
        v = self.vol
        return ops.refine_accumulate(pts, pose, v.tsdf, v.dims, v.geom, v.trunc, self.huber, self.simd,
                                     table=v.table)

    def _cost(self, pts: torch.Tensor, pose: np.ndarray) -> tuple[float, int]:
        """Mean robust cost over all sampled points (a point without valid interpolation: residual = trunc)."""
        v = self.vol
        acc = ops.refine_accumulate(pts, pose, v.tsdf, v.dims, v.geom, v.trunc, self.huber, self.simd, table=v.table)
        c, n, m = acc.cost, acc.n, len(pts)
        d, tr = self.huber, self.vol.trunc
        worst = d * (tr - 0.5 * d) if tr > d else 0.5 * tr * tr
        return (c + worst * (m - n)) / max(m, 1), n

    def _step(self, H: np.ndarray, g: np.ndarray, L: float) -> np.ndarray | None:
        """Gauss-Newton step restricted to the directions the geometry constrains (degeneracy-aware):
        eigen-directions of H (rotation scaled by the mean depth ``L``) weaker than ``degenerate`` x the
        strongest keep RO's estimate. None when H is empty or not finite."""
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
            return None
        S = np.array([1.0, 1.0, 1.0, 1.0 / L, 1.0 / L, 1.0 / L])
        w, V = np.linalg.eigh(H * S[:, None] * S[None, :])
        if not (w[-1] > 0):
            return None
        keep = w >= self.degenerate * w[-1]
        gs = V[:, keep].T @ (S * g)
        return -S * (V[:, keep] @ (gs / w[keep]))

    def refine(self, fp: FramePoints, pose: np.ndarray) -> RefineResult:
        t0, c0 = time.perf_counter(), time.thread_time()
        pose = np.asarray(pose, dtype=np.float64)
        samples = {s: torch.from_numpy(fp.sample(s, 0)) for s, _ in self.levels}
        fine = samples[self.levels[-1][0]]
        cost0, n0 = self._cost(fine, pose)
        res = RefineResult(pose=pose, accepted=False, reason="few_points", raw_pose=pose, cost0=cost0, n0=n0)
        if n0 < self.min_points:
            res.ms, res.cpu_ms = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
            return res
        T = pose.copy()
        it = 0
        z = fine[:, 2]
        scale = float(z.mean()) if len(z) else 1.0  # rotation in units of the mean depth: comparable eigenvalues
        for stride, n_it in self.levels:
            pts = samples[stride]
            for _ in range(n_it):
                H, g, _, n = self._terms(pts, T)
                if n < 6:
                    break
                xi = self._step(H, g, scale)
                if xi is None:
                    res.reason = "singular"
                    res.ms, res.cpu_ms = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
                    return res
                T = T @ se3_exp(xi)  # exact rotations: re-orthonormalised once at the end
                it += 1
        T = orthonormalize(T)
        cost1, n1 = self._cost(fine, T)
        dt = float(np.linalg.norm(T[:3, 3] - pose[:3, 3]))
        dr = float(np.degrees(rotation_angle(T[:3, :3] @ pose[:3, :3].T)))
        res.raw_pose, res.cost1, res.n1, res.iterations, res.move = T, cost1, n1, it, (dt, dr)
        if dt > self.max_trans or dr > self.max_rot:
            res.reason = "too_far"
        elif not (cost1 <= cost0):
            res.reason = "cost_rose"
        else:
            res.pose, res.accepted, res.reason = T, True, "ok"
        res.ms, res.cpu_ms = (time.perf_counter() - t0) * 1e3, (time.thread_time() - c0) * 1e3
        return res


def refine_pose(volume: TSDFVolume, fp: FramePoints, pose: np.ndarray, cfg: TrackingConfig,
                simd: int = -1) -> RefineResult:
    """One-shot :meth:`DenseRefiner.refine` of ``pose`` (T_world_cam) against ``volume``."""
    return DenseRefiner(volume, cfg, simd).refine(fp, pose)
