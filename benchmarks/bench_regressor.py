"""Pose-regressor speed on this machine: ms per frame pair, fp32 vs bf16, encoder cache on vs off.

Random weights (speed does not depend on them), 640x480 synthetic RGB-D frames, a stream of
consecutive pairs as the tracker produces them. "cached" encodes each frame once and reuses its
encoder tokens and reference-stack inputs for the next pair; "uncached" runs both views through
the whole network for every pair. Preprocessing (crop/resize/XYZ) is timed separately and
included in the per-pair figures.

    python benchmarks/bench_regressor.py                 # vits, vitb
    python benchmarks/bench_regressor.py --arch vits vitb vitl --pairs 4 --threads 2
"""
from __future__ import annotations

import argparse
import gc
import itertools
import resource
import time

import numpy as np
import torch

from profusion_live.frame import Intrinsics, RGBDFrame
from profusion_live.tracking.regressor import PoseRegressor, build_model, count_parameters, default_dtype, preprocess


def frames(n: int) -> list[RGBDFrame]:
    rng = np.random.default_rng(0)
    intr = Intrinsics(517.3, 516.5, 318.6, 255.3, 640, 480)
    return [RGBDFrame(index=i, timestamp=float(i), depth=(0.5 + 3 * rng.random((480, 640))).astype(np.float32),
                      color=rng.integers(0, 255, (480, 640, 3), dtype=np.uint8), intrinsics=intr) for i in range(n)]


def time_stream(reg: PoseRegressor, fr: list[RGBDFrame], warmup: int = 1) -> float:
    """Median ms per pair over consecutive pairs (after ``warmup`` pairs)."""
    reg.clear_cache()
    ts = []
    for k, (a, b) in enumerate(itertools.pairwise(fr)):
        t0 = time.perf_counter()
        reg.relative_pose(a, b)
        if k >= warmup:
            ts.append((time.perf_counter() - t0) * 1e3)
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arch", nargs="+", default=["vits", "vitb"])
    ap.add_argument("--pairs", type=int, default=5, help="timed pairs per setting (after one warm-up pair)")
    ap.add_argument("--dtypes", nargs="+", default=["fp32", "bf16"])
    ap.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    a = ap.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    fr = frames(a.pairs + 2)
    t0 = time.perf_counter()
    for f in fr:
        preprocess(f)
    pre_ms = (time.perf_counter() - t0) * 1e3 / len(fr)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, default CPU dtype {default_dtype('cpu')}, "
          f"preprocess {pre_ms:.1f} ms/frame (640x480 -> 224x224)")
    rows = []
    for arch in a.arch:
        torch.manual_seed(0)
        model = build_model(arch)
        n = count_parameters(model)
        for dt in a.dtypes:
            dtype = torch.float32 if dt == "fp32" else torch.bfloat16
            model = model.to(dtype)
            ms = {}
            for cached in (False, True):
                reg = PoseRegressor(model, device="cpu", dtype=dtype, cache=cached)
                ms[cached] = time_stream(reg, fr)
            rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
            rows.append((arch, n, dt, ms[False], ms[True], rss))
            print(f"  {arch} {dt}: uncached {ms[False]:.0f} ms, cached {ms[True]:.0f} ms", flush=True)
        del model, reg
        gc.collect()
    print()
    print("| model | params | dtype | uncached ms/pair | cached ms/pair | speed-up | peak RSS so far |")
    print("|---|---|---|---|---|---|---|")
    for arch, n, dt, u, c, rss in rows:
        print(f"| {arch} | {n / 1e6:.0f} M | {dt} | {u:.0f} | {c:.0f} | {u / c:.2f}x | {rss:.1f} GB |")


if __name__ == "__main__":
    main()
