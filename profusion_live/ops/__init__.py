"""Thin wrappers over ``torch.ops.profusion.*`` (C++ kernels in ``profusion_live._C``) with a pure-torch fallback.

Backend selection on import:
  * ``PROFUSION_FORCE_REFERENCE=1`` forces the pure-torch reference (:mod:`profusion_live.ops._reference`).
  * otherwise ``import profusion_live._C`` (built by ``pip install --no-build-isolation -e .``);
  * if that fails and ``PROFUSION_JIT=1``, JIT-compile the same sources into ``~/.cache/profusion_live/ext``;
  * else warn once and use the reference.

Volume layout (shared with ``profusion_live.fusion``): 8^3 bricks, ``tsdf`` float16 [nvox + 16] (initial 1.0),
``weight`` uint8 [nvox], ``rgb`` uint8 [nvox, 3]; ``geom`` = float32 (origin_x, origin_y, origin_z, voxel_size),
made by :func:`volume_geom`. Parameters and results with several fields are named (:mod:`profusion_live.ops.structs`:
``RoStep``, ``RoLoopParams``, ``RoLoopResult``, ``RefineTerms``).
Sparse volumes (``table``, every op that reads or writes the volume takes one): the voxels live in a pool of
bricks (``tsdf`` [slots*512 + 16], ``weight`` [slots*512], ``rgb`` [slots*512, 3]) and ``table`` int32
[nbx*nby*nbz] maps each brick of the grid window (``dims``) to its pool slot; slot 0 is the permanent empty
brick (tsdf 1, weight 0, rgb 0) of every unallocated brick, so unobserved space reads exactly as in a dense grid.
Integration writes allocated bricks only: :func:`integrate_mark`, allocate, then :func:`integrate` with ``bricks``.
"""
from __future__ import annotations

import functools
import glob
import logging
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from profusion_live.errors import ConfigError
from profusion_live.ops import _reference
from profusion_live.ops.structs import RefineTerms, RoCache, RoLoopParams, RoLoopResult, RoStep

__all__ = [
    "SIMD_NAMES",
    "RefineTerms",
    "RoCache",
    "RoLoopParams",
    "RoLoopResult",
    "RoStep",
    "advise_hugepage",
    "backend",
    "cuda_built",
    "has_kernel",
    "integrate",
    "integrate_ex",
    "integrate_mark",
    "refine_accumulate",
    "ro_fitness",
    "ro_loop",
    "ro_sample_points",
    "ro_step",
    "simd_levels",
    "volume_geom",
]

log = logging.getLogger(__name__)

SIMD_NAMES = {0: "scalar", 1: "avx2", 2: "avx512"}
_BUILD_HINT = ("build them with `pip install --no-build-isolation -e .` in the repository (torch must be installed), "
               "or set PROFUSION_JIT=1 to JIT-compile them on import")


def _jit_load() -> None:
    from torch.utils import cpp_extension

    root = Path(__file__).resolve().parents[2] / "kernels"
    sources = [s for s in sorted(glob.glob(str(root / "**" / "*.cpp"), recursive=True))
               if not s.endswith("_cuda.cpp")]  # the JIT build is CPU-only (the CUDA build is setup.py's)
    if not sources:
        raise ImportError(f"no kernel sources under {root}")
    from profusion_live.util import cache_dir

    build_dir = cache_dir() / "ext"
    build_dir.mkdir(parents=True, exist_ok=True)
    cpp_extension.load(name="profusion_live_C", sources=sources, extra_include_paths=[str(root)],
                       extra_cflags=["-O3", "-fopenmp", "-fno-math-errno", "-Wno-unused-function"],
                       extra_ldflags=["-fopenmp"], build_directory=str(build_dir), is_python_module=False,
                       verbose=False)


def _select_backend() -> tuple[bool, str]:
    if os.environ.get("PROFUSION_FORCE_REFERENCE", "0") == "1":
        warnings.warn("profusion_live.ops: PROFUSION_FORCE_REFERENCE=1, using the slow pure-torch reference kernels",
                      RuntimeWarning, stacklevel=3)
        return False, "PROFUSION_FORCE_REFERENCE=1"
    err: Exception | None = None
    try:
        import profusion_live._C  # noqa: F401  (registers torch.ops.profusion.*)
        return True, ""
    except ImportError as e:
        err = e
    if os.environ.get("PROFUSION_JIT", "0") == "1":
        try:
            _jit_load()
            return True, ""
        except Exception as e:  # noqa: BLE001  (compiler missing, build error, ...: any failure means the fallback)
            err = e
    warnings.warn(f"profusion_live.ops: fast C++ kernels unavailable ({err}); using the slow pure-torch reference. "
                  f"To get them, {_BUILD_HINT}.", RuntimeWarning, stacklevel=3)
    return False, str(err)


_HAVE_EXT, _WHY = _select_backend()
if _HAVE_EXT and hasattr(torch.library, "register_fake"):
    from profusion_live.ops import _fake  # noqa: F401  (shapes for opcheck / FakeTensor / torch.compile)
_SIMD_MAX = int(torch.ops.profusion.cpu_simd_level()) if _HAVE_EXT else -1


def cuda_built() -> bool:
    """Whether ``profusion_live._C`` was built with its CUDA kernels (setup.py's CUDAExtension)."""
    return _HAVE_EXT and has_kernel("cuda_built") and bool(torch.ops.profusion.cuda_built())


def _check_device(t: torch.Tensor, op: str) -> None:
    """One clear error when a CUDA tensor reaches kernels that cannot run it."""
    if t.device.type != "cpu" and not cuda_built():
        from profusion_live.errors import BackendError
        why = "the C++ kernels are unavailable" if not _HAVE_EXT else "profusion_live._C was built without CUDA"
        raise BackendError(f"ops.{op}: got a tensor on {t.device} but {why}; rebuild with PROFUSION_CUDA=1 "
                           f"pip install --no-build-isolation -e . where torch has CUDA, or use --device cpu")


def backend() -> str:
    """"C++ avx512" / "C++ avx2" / "C++ scalar" (best level used by simd=-1) or "torch reference"."""
    return f"C++ {SIMD_NAMES[_SIMD_MAX]}" if _HAVE_EXT else "torch reference"


def simd_levels() -> list[int]:
    """SIMD levels the C++ kernels support on this CPU (0 scalar, 1 avx2, 2 avx512); empty for the reference."""
    return list(range(_SIMD_MAX + 1)) if _HAVE_EXT else []


@functools.cache
def has_kernel(name: str) -> bool:
    """Whether the C++ extension provides ``torch.ops.profusion.<name>`` (False on the reference backend)."""
    if not _HAVE_EXT:
        return False
    try:
        getattr(torch.ops.profusion, name)
        return True
    except (AttributeError, RuntimeError):
        return False


def ro_sample_points(depth: torch.Tensor, stride: int, v0: int, fx: float, fy: float, cx: float, cy: float,
                     depth_min: float, depth_max: float) -> torch.Tensor:
    """Camera-frame points [N,3] float32 (raster order) of the pixels (v0 + i*stride, v0 + j*stride) whose depth
    and 4-neighbour depths lie in (depth_min, depth_max]. C++ only: callers fall back to numpy
    (:meth:`profusion_live.tracking.ro.FramePoints.sample_numpy`, the oracle) where :func:`has_kernel` is False."""
    _check_device(depth, "ro_sample_points")
    return torch.ops.profusion.ro_sample_points(depth, int(stride), int(v0), float(fx), float(fy), float(cx),
                                                float(cy), float(depth_min), float(depth_max))


def ro_loop(depth: torch.Tensor, intr, depth_min: float, depth_max: float, sets: Sequence[torch.Tensor],
            strides: Sequence[int], start: RoStep, ref_cam_world: torch.Tensor, ref_intr: torch.Tensor,
            ref_size: tuple[int, int], tsdf: torch.Tensor, dims: tuple[int, int, int], geom: torch.Tensor,
            params: RoLoopParams, table: torch.Tensor | None = None, cache: RoCache | None = None) -> RoLoopResult:
    """RO iterations after the first sweep, in C++ (mirrors ``RandomizedOptimizer._loop``, the oracle; C++ only).

    ``depth`` [H,W] float32 and ``intr`` (fx, fy, cx, cy attributes) of the frame, sampled in (depth_min,
    depth_max]; ``sets[l]`` float32 [n_sets, K_l, 6] (n_sets >= 1) with pixel stride ``strides[l]``; ``start``:
    the first sweep's :class:`RoStep` (pose, delta, fit, ok); the reference camera and volume as
    :func:`ro_fitness`; ``params``: the schedule; ``cache``: as :func:`ro_fitness`."""
    dims = _dims3(dims)
    _check_device(depth, "ro_loop")
    if not sets or len(sets) != len(strides):
        raise ConfigError(f"ops.ro_loop: one particle set tensor per level is needed, got {len(sets)} for "
                          f"{len(strides)} strides")
    if any(s.dim() != 3 or s.shape[0] < 1 for s in sets):
        raise ConfigError(f"ops.ro_loop: sets[l] must be [n_sets >= 1, K, 6], got "
                          f"{[tuple(s.shape) for s in sets]}")
    dev = depth.device
    p = params
    o = torch.ops.profusion.ro_loop(
        depth, float(intr.fx), float(intr.fy), float(intr.cx), float(intr.cy), float(depth_min), float(depth_max),
        list(sets), [int(x) for x in strides], _f64(start.pose, dev), _f64(start.delta, dev), float(start.fit),
        bool(start.ok), ref_cam_world, ref_intr, int(ref_size[0]), int(ref_size[1]), tsdf, dims[0], dims[1], dims[2],
        geom, s0=float(p.s0), iterations=int(p.iterations), early_stop=bool(p.early_stop),
        early_trans=float(p.early_trans), early_rot_deg=float(p.early_rot_deg), max_advantage=int(p.max_advantage),
        simd=int(p.simd), budget_s=float(p.budget_s), budget_min_iterations=int(p.budget_min_iterations), table=table,
        **_cache_kw(cache))
    return RoLoopResult.unpack(o.cpu().numpy())


def volume_geom(origin, voxel_size: float, device: str | torch.device = "cpu") -> torch.Tensor:
    """The ``geom`` argument of the volume ops: float32 (origin_x, origin_y, origin_z, voxel_size) on ``device``.
    A voxel size that is not a finite number > 0 raises :class:`ConfigError` (the kernels divide by it)."""
    vs = float(voxel_size)
    if not (math.isfinite(vs) and vs > 0):
        raise ConfigError(f"voxel size must be a finite number > 0, got {voxel_size!r}")
    o = [float(x) for x in np.asarray(origin, dtype=np.float64).reshape(3)]
    if not all(math.isfinite(x) for x in o):
        raise ConfigError(f"volume origin must be finite, got {o}")
    return torch.tensor([*o, vs], dtype=torch.float32, device=device)


def _f64(a: np.ndarray, device: torch.device) -> torch.Tensor:
    """A float64 numpy array as a tensor on ``device`` (shares memory on the CPU)."""
    t = torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))
    return t if device.type == "cpu" else t.to(device, non_blocking=True)


def _cache_kw(cache: RoCache | None) -> dict:
    """``cache`` / ``cache_box`` of the C++ RO and integration ops."""
    return {} if cache is None else {"cache": cache.tsdf, "cache_box": [int(x) for x in cache.box]}


def _no_ref_cache(cache: RoCache | None) -> None:
    if cache is not None:  # volumes keep an RO cache only with the C++ kernels (fusion/ro_cache.py)
        raise RuntimeError(f"integration into an RO cache needs the C++ kernels ({_WHY})")


def _dims3(dims) -> tuple[int, int, int]:
    if len(dims) != 3:
        raise ValueError(f"dims must be (X, Y, Z), got {dims!r}")
    return int(dims[0]), int(dims[1]), int(dims[2])


def _check_ref_args(tsdf: torch.Tensor, dims: tuple[int, int, int], geom: torch.Tensor,
                    table: torch.Tensor | None = None) -> None:
    nvox = dims[0] * dims[1] * dims[2]
    if any(d <= 0 or d % 8 for d in dims):
        raise ValueError(f"volume dims must be positive multiples of 8, got {dims}")
    if table is not None:
        if table.dtype != torch.int32 or table.dim() != 1 or table.numel() != nvox // 512:
            raise ValueError(f"table must be 1-D int32 of length {nvox // 512} (bricks of the window), got "
                             f"{table.dtype} {tuple(table.shape)}")
        if tsdf.dtype != torch.float16 or tsdf.dim() != 1 or tsdf.numel() < 512 + 16 or (tsdf.numel() - 16) % 512:
            raise ValueError(f"tsdf of a sparse volume must be 1-D float16 of length slots * 512 + 16, got "
                             f"{tsdf.dtype} {tuple(tsdf.shape)}")
    elif tsdf.dtype != torch.float16 or tsdf.dim() != 1 or tsdf.numel() != nvox + 16:
        raise ValueError(f"tsdf must be 1-D float16 of length nvox + 16 = {nvox + 16}, got {tsdf.dtype} "
                         f"{tuple(tsdf.shape)}")
    if geom.numel() != 4:
        raise ValueError(f"geom must be [4] float32 (origin xyz, voxel size), got {tuple(geom.shape)}")


def ro_fitness(points: torch.Tensor, particles: torch.Tensor, scale: torch.Tensor, pose: torch.Tensor,
               ref_cam_world: torch.Tensor, ref_intr: torch.Tensor, ref_size: tuple[int, int], tsdf: torch.Tensor,
               dims: tuple[int, int, int], geom: torch.Tensor, simd: int = -1,
               table: torch.Tensor | None = None, cache: RoCache | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """RO fitness of K candidate poses on N camera-frame points.

    Candidate k = base ``pose`` (T_world_cam) perturbed by ``particles[k] * scale`` (dt, quaternion vector part).
    A point counts if it projects into the reference camera (``ref_cam_world`` = T_cam_world, ``ref_intr``,
    ``ref_size`` = (W, H)) with z > 0 and its nearest voxel is inside the grid.
    Returns (sum of |tsdf| [K] float32, count [K] int32); fitness = sum / count.
    ``simd``: -1 auto, 0 scalar, 1 avx2, 2 avx512 (an unsupported level raises). ``table``: brick table of a
    sparse volume (module docstring); ``cache``: its RO cache (:class:`RoCache`: the same values, read faster by
    the AVX2 / AVX-512 paths; ignored by the other paths and the reference).
    """
    dims = _dims3(dims)
    W, H = int(ref_size[0]), int(ref_size[1])
    _check_device(points, "ro_fitness")
    if _HAVE_EXT:
        return torch.ops.profusion.ro_fitness(points, particles, scale, pose, ref_cam_world, ref_intr, W, H, tsdf,
                                              dims[0], dims[1], dims[2], geom, int(simd), table, **_cache_kw(cache))
    if simd not in (-1, 0):
        raise RuntimeError(f"simd level {simd} requested but the C++ kernels are unavailable ({_WHY})")
    _check_ref_args(tsdf, dims, geom, table)
    return _reference.ro_fitness(points, particles, scale, pose, ref_cam_world, ref_intr, (W, H), tsdf, dims, geom,
                                 table=table)


def ro_step(points: torch.Tensor, particles: torch.Tensor, scale: np.ndarray,
               pose: np.ndarray, ref_cam_world: torch.Tensor, ref_intr: torch.Tensor, ref_size: tuple[int, int],
               tsdf: torch.Tensor, dims: tuple[int, int, int], geom: torch.Tensor, max_advantage: int,
               simd: int = -1, table: torch.Tensor | None = None, cache: RoCache | None = None) -> RoStep:
    """One RO iteration: :func:`ro_fitness` of every particle, then the update of METHOD.md section 3.

    ``scale`` (6) and ``pose`` (4x4 T_world_cam) are float64 numpy; the kernel scores candidates with their
    float32 copies, the update is computed in double (the reference: :func:`ro_fitness` +
    :func:`profusion_live.ops._reference.ro_update`).
    """
    dims = _dims3(dims)
    W, H = int(ref_size[0]), int(ref_size[1])
    _check_device(points, "ro_step")
    s64, p64 = _f64(scale, points.device), _f64(pose, points.device)
    if _HAVE_EXT:
        o = torch.ops.profusion.ro_step(points, particles, s64, p64,
                                           ref_cam_world, ref_intr, W, H, tsdf, dims[0], dims[1], dims[2], geom,
                                           int(max_advantage), int(simd), table, **_cache_kw(cache)).cpu().numpy()
        return RoStep.unpack(o)
    sums, counts = ro_fitness(points, particles, s64.float(), p64.float(), ref_cam_world, ref_intr, (W, H), tsdf,
                              dims, geom, simd, table)
    return _reference.ro_update(sums.numpy(), counts.numpy(), particles.numpy(), scale, pose, max_advantage)


_EMPTY_U8 = torch.empty(0, dtype=torch.uint8)


def integrate(depth: torch.Tensor, color: torch.Tensor | None, intr: torch.Tensor, cam_world: torch.Tensor,
              tsdf: torch.Tensor, weight: torch.Tensor, rgb: torch.Tensor, dims: tuple[int, int, int],
              geom: torch.Tensor, trunc: float, max_weight: int = 40, depth_max: float = 8.0,
              mark_stride: int = 2, carve_stride: int = 0, table: torch.Tensor | None = None,
              bricks: torch.Tensor | None = None, cache: RoCache | None = None) -> torch.Tensor:
    """Fuse one depth (+ colour) frame into the bricked volume in place.

    ``depth`` [H,W] float32 metres (0/NaN/> depth_max invalid), ``color`` [H,W,3] uint8 RGB or None/empty,
    ``intr`` (fx, fy, cx, cy), ``cam_world`` = T_cam_world. Returns the touched brick ids (int64, ascending).
    ``carve_stride`` > 0: free-space carving — the bricks between the camera and each truncation band (rays of
    every ``carve_stride``-th pixel) are updated too, as integrating the whole frustum does.
    Sparse volume: ``table`` (bricks on slot 0 are not written) and ``bricks`` = the frame's bricks from
    :func:`integrate_mark`, allocated by the caller (None: marked here); ``cache``: its RO cache (CPU), into which
    every updated brick inside the cache's box is copied.
    """
    dims = _dims3(dims)
    if color is None:
        color = _EMPTY_U8
    _check_device(depth, "integrate")
    if _HAVE_EXT:
        return torch.ops.profusion.integrate(depth, color, intr, cam_world, tsdf, weight, rgb, dims[0], dims[1],
                                             dims[2], geom, float(trunc), int(max_weight), float(depth_max),
                                             int(mark_stride), int(carve_stride), table, bricks, **_cache_kw(cache))
    _no_ref_cache(cache)
    _check_ref_args(tsdf, dims, geom, table)
    if depth.dim() != 2 or depth.dtype != torch.float32:
        raise ValueError(f"depth must be HxW float32, got {depth.dtype} {tuple(depth.shape)}")
    if mark_stride < 1:
        raise ValueError(f"mark_stride must be >= 1, got {mark_stride}")
    if carve_stride < 0:
        raise ValueError(f"carve_stride must be >= 0 (0 = no carving), got {carve_stride}")
    return _reference.integrate(depth, color, intr, cam_world, tsdf, weight, rgb, dims, geom, trunc, max_weight,
                                depth_max, mark_stride, carve_stride=carve_stride, table=table, bricks=bricks)


def integrate_mark(depth: torch.Tensor, intr: torch.Tensor, cam_world: torch.Tensor, dims: tuple[int, int, int],
                   geom: torch.Tensor, trunc: float, depth_max: float = 8.0, mark_stride: int = 2,
                   carve_stride: int = 0) -> torch.Tensor:
    """The bricks (int64 ids in the grid ``dims``, ascending) that :func:`integrate` would update for this frame,
    reading no volume: a sparse volume allocates their slots, then integrates them (``bricks=``)."""
    dims = _dims3(dims)
    _check_device(depth, "integrate_mark")
    if has_kernel("integrate_mark"):
        return torch.ops.profusion.integrate_mark(depth, intr, cam_world, dims[0], dims[1], dims[2], geom,
                                                  float(trunc), float(depth_max), int(mark_stride),
                                                  int(carve_stride))
    return _reference.integrate_mark(depth, intr, cam_world, dims, geom, trunc, depth_max, mark_stride, carve_stride)


def refine_accumulate(points: torch.Tensor, pose: np.ndarray, tsdf: torch.Tensor, dims: tuple[int, int, int],
                      geom: torch.Tensor, trunc: float, huber: float = 0.01, simd: int = -1,
                      table: torch.Tensor | None = None) -> RefineTerms:
    """Gauss-Newton terms of the dense point-to-TSDF refinement of ``pose`` (4x4 float64 T_world_cam).

    ``points`` [N,3] float32 camera frame. A point counts where all 8 trilinear corners are observed inside the
    truncation band (|tsdf| < 1); residual = trunc * trilinear tsdf (metres), Huber threshold ``huber`` (metres).
    ``simd``: -1 auto, 0 scalar, 1 avx2, 2 avx512.
    """
    dims = _dims3(dims)
    p64 = np.ascontiguousarray(pose, dtype=np.float64)
    if has_kernel("refine_accumulate"):
        return RefineTerms.unpack(torch.ops.profusion.refine_accumulate(
            points, torch.from_numpy(p64), tsdf, dims[0], dims[1], dims[2], geom, float(trunc), float(huber),
            int(simd), table).numpy())
    if simd not in (-1, 0):
        raise RuntimeError(f"simd level {simd} requested but the C++ kernels are unavailable ({_WHY})")
    _check_ref_args(tsdf, dims, geom, table)
    return _reference.refine_accumulate(points, p64, tsdf, dims, geom, trunc, huber, table)


def integrate_ex(depth: torch.Tensor, color: torch.Tensor | None, intr: torch.Tensor, cam_world: torch.Tensor,
                 tsdf: torch.Tensor, weight: torch.Tensor, rgb: torch.Tensor, dims: tuple[int, int, int],
                 geom: torch.Tensor, trunc: float, max_weight: int = 40, depth_max: float = 8.0,
                 mark_stride: int = 2, pix_weight: torch.Tensor | None = None, weight_units: int = 1,
                 deintegrate: bool = False, table: torch.Tensor | None = None,
                 bricks: torch.Tensor | None = None, cache: RoCache | None = None) -> torch.Tensor:
    """:func:`integrate` with per-pixel weights and/or de-integration.

    ``pix_weight`` [H,W] float32 in (0, 1] (None: every pixel 1): each observation adds
    ``round(w * weight_units)`` (at least 1) to the voxel weight, capped at ``max_weight * weight_units``, and
    the TSDF/colour keep the weighted running average. ``deintegrate``: subtract the frame's contribution
    instead (a voxel whose weight reaches 0 is unobserved again) — call it with the same depth, pose and
    weights the frame was fused with. Returns the touched brick ids. ``table`` / ``bricks`` / ``cache``: as
    :func:`integrate`.
    """
    dims = _dims3(dims)
    if color is None:
        color = _EMPTY_U8
    pw = torch.empty(0, dtype=torch.float32) if pix_weight is None else pix_weight
    if has_kernel("integrate_ex"):
        return torch.ops.profusion.integrate_ex(depth, color, intr, cam_world, tsdf, weight, rgb, dims[0], dims[1],
                                                dims[2], geom, float(trunc), int(max_weight), float(depth_max),
                                                int(mark_stride), pw, int(weight_units), bool(deintegrate), table,
                                                bricks, **_cache_kw(cache))
    _no_ref_cache(cache)
    _check_ref_args(tsdf, dims, geom, table)
    return _reference.integrate(depth, color, intr, cam_world, tsdf, weight, rgb, dims, geom, trunc, max_weight,
                                depth_max, mark_stride, pix_weight, int(weight_units), bool(deintegrate),
                                table=table, bricks=bricks)


def advise_hugepage(t: torch.Tensor) -> bool:
    """Ask for transparent huge pages on a large CPU tensor (madvise). Call on ``torch.empty`` storage before
    filling it (e.g. ``tsdf = torch.empty(n, dtype=torch.float16); advise_hugepage(tsdf); tsdf.fill_(1)``).
    Returns False (and does nothing) without the C++ extension or where the kernel refuses."""
    if not _HAVE_EXT or t.device.type != "cpu":
        return False
    return bool(torch.ops.profusion.advise_hugepage(t))
