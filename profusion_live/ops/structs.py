"""Named parameters and results of the ops: one definition each.

The C++ ops return their results packed in one float64 tensor (one device-to-host copy on a GPU); the layouts
are written once in C++ (``ro_step_pack`` / ``ro_loop_pack`` in ``kernels/ro/ro_step_impl.h``, the refine terms
in ``kernels/refine/refine_cpu.cpp``) and decoded once here (the ``unpack`` class methods). Callers only see the
named fields.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from profusion_live.errors import ConfigError

if TYPE_CHECKING:
    import torch

__all__ = ["REFINE_PACKED", "RO_LOOP_PACKED", "RO_STEP_PACKED", "RefineTerms", "RoCache", "RoLoopParams",
           "RoLoopResult", "RoStep"]

RO_STEP_PACKED = 27  # = kRoStepPacked (kernels/ro/ro_step_impl.h)
RO_LOOP_PACKED = 21  # = kRoLoopPacked
REFINE_PACKED = 29   # refine_accumulate's output (kernels/refine/refine_cpu.cpp)


class RoCache(NamedTuple):
    """The RO cache of a sparse volume (``cache=`` of the RO ops; :meth:`TSDFVolume.ro_args`,
    :mod:`profusion_live.fusion.ro_cache`): a dense float16 copy of the pool's TSDF over a box of the window, which
    the CPU AVX2 / AVX-512 fitness paths read instead of going through the brick table
    (``kernels/ro/ro_fitness_cpu.cpp``). It holds the same values, so results are bit-identical with and without
    it; the scalar path, other backends and the reference ignore it."""

    tsdf: torch.Tensor
    """float16 [prod(dims) + 16], bricked like a dense grid of ``box[3:]``."""
    box: tuple[int, int, int, int, int, int]
    """Corner in window voxels (multiples of 8, may lie outside the window), then the dims (multiples of 8)."""


class RoStep(NamedTuple):
    """One RO iteration (``ops.ro_step``; METHOD.md section 3)."""

    pose: np.ndarray
    """New T_world_cam (4x4 float64); the input pose when the iteration failed."""
    fit: float
    """Weighted fitness of the advantage set, or the fitness of particle 0 when the iteration failed."""
    ok: bool
    """The advantage set was not empty."""
    delta: np.ndarray
    """|mean dt|, |mean quaternion vector part| (6, float64; zeros when the iteration failed)."""
    fit0: float
    """Fitness of particle 0 (the input pose)."""
    count0: int
    """Points kept by particle 0."""
    n_better: int
    """Size of the advantage set."""

    @classmethod
    def unpack(cls, o: np.ndarray) -> RoStep:
        """From the op's float64 [27]: pose (16, row-major), fit, ok, |delta| (6), fit0, count0, n_better."""
        return cls(o[:16].reshape(4, 4).copy(), float(o[16]), bool(o[17]), o[18:24].copy(), float(o[24]),
                   int(o[25]), int(o[26]))


@dataclass(frozen=True)
class RoLoopParams:
    """The schedule of the RO iterations after the first sweep (``ops.ro_loop``; the fields of the C++
    ``pf::RoLoopParams`` and the op's arguments of the same names)."""

    s0: float
    """Initial search size (``tracking.s0``)."""
    iterations: int
    """Iterations in all, the first sweep included (>= 1)."""
    early_stop: bool
    """Stop once a full level cycle moved less than ``early_trans`` / ``early_rot_deg``."""
    early_trans: float
    early_rot_deg: float
    max_advantage: int
    """Largest advantage set (>= 1)."""
    simd: int = -1
    """-1 auto, 0 scalar, 1 avx2, 2 avx512 (ignored on CUDA)."""
    budget_s: float = 0.0
    """> 0: stop once this many seconds have passed (live frame budget) ..."""
    budget_min_iterations: int = 4
    """... but not before this many iterations."""

    def __post_init__(self) -> None:
        if self.iterations < 1 or self.max_advantage < 1:
            raise ConfigError(f"RO iterations and max_advantage must be >= 1, got {self.iterations} and "
                              f"{self.max_advantage}")


class RoLoopResult(NamedTuple):
    """The state after the RO loop (``ops.ro_loop``)."""

    pose: np.ndarray
    """T_world_cam (4x4 float64)."""
    fit: float
    successes: int
    """Successful iterations in the loop (the first sweep not included)."""
    iterations: int
    """Iterations in all, the first sweep included."""
    lookups: int
    """Point lookups in the loop (K x N summed)."""
    budget_stop: bool
    """Stopped by ``RoLoopParams.budget_s``."""

    @classmethod
    def unpack(cls, o: np.ndarray) -> RoLoopResult:
        """From the op's float64 [21]: pose (16, row-major), fit, successes, iterations, lookups, budget stop."""
        return cls(o[:16].reshape(4, 4).copy(), float(o[16]), int(o[17]), int(o[18]), int(o[19]), bool(o[20]))


def _sym_index() -> np.ndarray:
    """6x6 index of the row-major upper triangle (21 entries) into a symmetric matrix."""
    idx = np.zeros((6, 6), dtype=np.int64)
    q = 0
    for a in range(6):
        for b in range(a, 6):
            idx[a, b] = idx[b, a] = q
            q += 1
    return idx


_SYM = _sym_index()


class RefineTerms(NamedTuple):
    """Gauss-Newton terms of the dense point-to-TSDF refinement (``ops.refine_accumulate``)."""

    H: np.ndarray
    """sum w J J^T (6x6 symmetric, float64)."""
    g: np.ndarray
    """sum w J r (6, float64)."""
    cost: float
    """Huber cost summed over the points."""
    n: int
    """Points with a valid trilinear interpolation."""

    @classmethod
    def unpack(cls, acc: np.ndarray) -> RefineTerms:
        """From the op's float64 [29]: H upper triangle (21, row-major), g (6), Huber cost, point count."""
        return cls(acc[_SYM], np.asarray(acc[21:27], dtype=np.float64), float(acc[27]), round(float(acc[28])))
