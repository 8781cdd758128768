"""Benchmark torch.ops.profusion kernels: RO fitness (ms/call, G lookups/s) per SIMD level and the torch
reference, integrate (ms/frame, 640x480) and the dense refinement terms (refine_accumulate, ms/call at the
refinement strides and per frame for the default schedule), on TUM fr1/desk frames (or a synthetic plane scene
if absent).

    python benchmarks/bench_kernels.py [--voxel 0.01] [--reps 20]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time

import numpy as np
import torch
from tum_workload import SIZES, TUM_INTR, load_frames, ro_fitness_inputs

from profusion_live import ops
from profusion_live.ops import _reference as ref

HUGEPAGES = True


def timeit(fn, reps, warmup=2, clock=time.perf_counter):
    """(median, min) ms; the min is the better estimate on a shared, noisy 2-core VM. ``clock=time.thread_time``
    measures the CPU time of the calling thread instead (for single-threaded calls on a loaded machine)."""
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(reps):
        t0 = clock()
        fn()
        ts.append(clock() - t0)
    return statistics.median(ts) * 1e3, min(ts) * 1e3


def make_volume(T0, vs, n):
    centre = T0[:3, 3] + T0[:3, 2] * 1.5
    origin = centre - n * vs / 2
    dims = (n, n, n)
    nvox = n ** 3
    vol = (torch.empty(nvox + 16, dtype=torch.float16), torch.empty(nvox, dtype=torch.uint8),
           torch.empty(nvox, 3, dtype=torch.uint8))
    for t in vol:
        if HUGEPAGES:
            ops.advise_hugepage(t)
    vol[0].fill_(1.0), vol[1].zero_(), vol[2].zero_()
    return dims, torch.tensor([*origin, vs], dtype=torch.float32), vol


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--voxel", type=float, default=0.01, help="voxel size of the fitness volume (m), default 0.01")
    ap.add_argument("--grid", type=int, default=512, help="voxels per axis of the fitness volume, default 512")
    ap.add_argument("--reps", type=int, default=15, help="timed repetitions per cell (median reported)")
    ap.add_argument("--no-reference", action="store_true", help="skip the torch reference column")
    ap.add_argument("--no-hugepages", action="store_true", help="do not madvise(MADV_HUGEPAGE) the volumes")
    args = ap.parse_args(argv)
    global HUGEPAGES
    HUGEPAGES = not args.no_hugepages

    frames, src = load_frames(9)
    intr = torch.tensor(TUM_INTR, dtype=torch.float32)
    print(f"backend: {ops.backend()}  levels: {ops.simd_levels()}  threads: {torch.get_num_threads()}  data: {src}  "
          f"hugepages: {HUGEPAGES}")
    levels = ops.simd_levels()
    names = [f"C++ {ops.SIMD_NAMES[lv]}" for lv in levels] + ([] if args.no_reference else ["torch ref"])

    # --- integrate: fuse all frames into the fitness volume (timed), 2 cm volume timed separately
    rows = []
    for vs, n in [(args.voxel, args.grid), (0.02, 256)]:
        dims, geom, vol = make_volume(frames[0][2], vs, n)
        ts = []
        for depth, color, T in frames:
            cw = torch.from_numpy(np.linalg.inv(T)).float()
            t0 = time.perf_counter()
            touched = ops.integrate(depth, color, intr, cw, *vol, dims, geom, 0.05 if vs < 0.015 else 0.08, 40, 4.0,
                                    2)
            ts.append((time.perf_counter() - t0) * 1e3)
        med = statistics.median(ts[1:])
        best = f"C++ {ops.SIMD_NAMES[max(levels)]}" if levels else "torch ref"
        cells = {best: f"{med:.2f} ({min(ts[1:]):.2f}) ms"}
        if not args.no_reference and vs >= 0.02:
            d0, c0, T0 = frames[0]
            v2 = tuple(t.clone() for t in vol)
            cw0 = torch.from_numpy(np.linalg.inv(T0)).float()
            t0 = time.perf_counter()
            ref.integrate(d0, c0, intr, cw0, *v2, dims, geom, 0.08, 40, 4.0, 2)
            cells["torch ref"] = f"{(time.perf_counter() - t0) * 1e3:.1f}"
        rows.append((f"integrate 640x480 {vs * 100:.0f}cm ms/frame ({len(touched)} bricks)", cells))
        if vs == args.voxel:
            fit_dims, fit_geom, fit_tsdf = dims, geom, vol[0]
        else:
            del vol

    # --- RO fitness
    depth, _, T = frames[-1]
    pose, ref_cw, work = ro_fitness_inputs(frames, SIZES)
    fx, fy, cx, cy = TUM_INTR
    for K, pts, p in work:
        N = len(pts)
        scale = torch.full((6,), 0.02)
        cells = {}
        for lv, name in zip(levels, names):
            ms, mn = timeit(lambda: ops.ro_fitness(pts, p, scale, pose, ref_cw, intr, (640, 480), fit_tsdf, fit_dims,
                                                   fit_geom, lv), args.reps)
            cells[name] = f"{ms:.2f} ({mn:.2f}) ms {K * N / ms / 1e6:.2f} G/s"
        if not args.no_reference and K * N <= 3.2e6:
            ms, _ = timeit(lambda: ref.ro_fitness(pts, p, scale, pose, ref_cw, intr, (640, 480), fit_tsdf, fit_dims,
                                                  fit_geom), 3, 1)
            cells["torch ref"] = f"{ms:.1f} ms {K * N / ms / 1e6:.3f} G/s"
        rows.append((f"ro_fitness K={K} N={N}", cells))

    # --- dense refinement terms (refine_accumulate) at the refinement strides, and the per-frame schedule
    from profusion_live.config import TrackingConfig

    sched = TrackingConfig().refine_levels
    T64 = np.asarray(T, dtype=np.float64)
    per_stride: dict[str, dict[int, float]] = {}
    for stride in sorted({s for s, _ in sched}, reverse=True):
        H, W = depth.shape
        v, u = torch.meshgrid(torch.arange(stride, H, stride), torch.arange(stride, W, stride), indexing="ij")
        d = depth[v, u]
        ok = d > 0
        d, uu, vv = d[ok], u[ok].float(), v[ok].float()
        pts = torch.stack([(uu - cx) / fx * d, (vv - cy) / fy * d, d], 1).contiguous()
        cells = {}
        n_obs = 0
        for lv, name in zip(levels, names):
            # single-threaded below 64k points (kernels/refine/refine_cpu.cpp): thread CPU time is robust to load
            ms, mn = timeit(lambda: ops.refine_accumulate(pts, T64, fit_tsdf, fit_dims, fit_geom, 0.05, 0.01, lv),
                            args.reps, clock=time.thread_time)
            n_obs = ops.refine_accumulate(pts, T64, fit_tsdf, fit_dims, fit_geom, 0.05, 0.01, lv).n
            cells[name] = f"{ms:.3f} ({mn:.3f}) ms"
            per_stride.setdefault(name, {})[stride] = mn
        if not args.no_reference:
            ms, _ = timeit(lambda: ref.refine_accumulate(pts, T64, fit_tsdf, fit_dims, fit_geom, 0.05, 0.01), 3, 1)
            cells["torch ref"] = f"{ms:.1f} ms"
            per_stride.setdefault("torch ref", {})[stride] = ms
        rows.append((f"refine_accumulate stride {stride} N={len(pts)} ({n_obs} used)", cells))
    fine = sched[-1][0]
    cells = {n: f"{sum(k * t[s] for s, k in sched) + 2 * t[fine]:.2f} ms" for n, t in per_stride.items()}
    rows.append((f"refinement kernels per frame ({'+'.join(f'{k}x{s}' for s, k in sched)} + 2 cost evals)", cells))
    # the whole step (sampling, kernels, Gauss-Newton algebra) on a frame of the fused volume, thread CPU time
    from types import SimpleNamespace

    from profusion_live.frame import Intrinsics
    from profusion_live.tracking.refine import DenseRefiner
    from profusion_live.tracking.ro import prepare_points

    # the refiner reads tsdf / dims / geom / trunc only: the benchmark volume as is (no second allocation)
    vol = SimpleNamespace(tsdf=fit_tsdf, dims=fit_dims, geom=fit_geom, trunc=0.05, table=None)
    refiner = DenseRefiner(vol, TrackingConfig())  # type: ignore[arg-type]
    intr_o = Intrinsics(fx, fy, cx, cy, depth.shape[1], depth.shape[0])
    ms, mn = timeit(lambda: refiner.refine(prepare_points(depth.numpy(), intr_o), T64), args.reps,
                    clock=time.thread_time)
    best = f"C++ {ops.SIMD_NAMES[max(levels)]}" if levels else "torch ref"
    rows.append(("refinement step per frame (DenseRefiner.refine, CPU ms)", {best: f"{ms:.2f} ({mn:.2f}) ms"}))

    w0 = max(len(r[0]) for r in rows) + 2
    w = max(22, *(len(c) for _, cells in rows for c in cells.values())) + 2
    print("cells: median (min) over repetitions; G/s = K*N lookups / median time. integrate uses the best level. "
          "refine rows: CPU time of the (single) calling thread.")
    print("".ljust(w0) + "".join(n.ljust(w) for n in names))
    for label, cells in rows:
        print(label.ljust(w0) + "".join(cells.get(n, "-").ljust(w) for n in names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
