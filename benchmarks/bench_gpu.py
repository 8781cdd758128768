"""GPU benchmark of the profusion ops and the whole frame loop (run by benchmarks/device_check.sh).

Per-op times (CUDA events, median), RO fitness G lookups/s at the paper's level sizes, and frames/s of the
whole tracking + fusion loop on preloaded frames (the shipped 20-frame TUM fr1/rpy slice played forwards and
backwards, so the motion stays continuous), without and with the pose regressor on every frame pair
(random weights: no checkpoint is shipped; bf16 network). Prints one summary table and writes JSON.

    python benchmarks/bench_gpu.py [--device auto|cuda|cpu] [--frames 200] [--arch vitl] [--json out.json]

Without a usable GPU it says why and, unless --require-cuda, measures the same rows on the CPU with small
counts (so the script stays runnable everywhere).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from profusion_live import ops
from profusion_live.ops.device import cuda_usable, resolve_device

ROOT = Path(__file__).resolve().parents[1]
SEQ = ROOT / "tests" / "data" / "tum_fr1_rpy_first20"
LEVELS = [(10240, 32), (3072, 16), (1024, 8)]  # (K, pixel stride) of the paper schedule


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def time_op(fn, dev: torch.device, reps: int, warmup: int = 3) -> float:
    """Median ms of fn() (CUDA events on a GPU, perf_counter on the CPU)."""
    for _ in range(warmup):
        fn()
    _sync(dev)
    ts = []
    for _ in range(reps):
        if dev.type == "cuda":
            a, b = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            a.record()
            fn()
            b.record()
            b.synchronize()
            ts.append(a.elapsed_time(b))
        else:
            t0 = time.perf_counter()
            fn()
            ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts)


def load_frames():
    from profusion_live.datasets import open_dataset

    if not SEQ.is_dir():
        sys.exit(f"bench_gpu: the shipped sequence {SEQ} is missing")
    ds = open_dataset(SEQ)
    return ds, list(ds.iter_frames())


def ping_pong(frames, n: int):
    """n frames: 0..19, 18..0, 1..19, ... (continuous motion), each a distinct object with its own index."""
    order = list(range(len(frames))) + list(range(len(frames) - 2, 0, -1))
    return [dataclasses.replace(frames[order[i % len(order)]], index=i) for i in range(n)]


def bench_ops(dev: torch.device, frames, reps: int) -> list[dict]:
    from profusion_live.config import load_config, resolve_volume
    from profusion_live.fusion.volume import TSDFVolume
    from profusion_live.geometry import inv_se3
    from profusion_live.tracking.particles import particle_sets

    v = resolve_volume(load_config().volume, "tum")
    T0 = frames[0].T_world_cam_gt if frames[0].T_world_cam_gt is not None else np.eye(4)
    vol = TSDFVolume.around_camera(v.dims, v.voxel_size, v.first_cam, T0, trunc=v.trunc, device=dev)
    fr = [f for f in frames if f.T_world_cam_gt is not None][:6]
    for f in fr[:5]:
        vol.integrate(f.depth, f.color, f.intrinsics, f.T_world_cam_gt)
    f = fr[5]
    it = f.intrinsics
    depth = torch.from_numpy(f.depth).to(dev)
    color = torch.from_numpy(np.ascontiguousarray(f.color)).to(dev)
    ref_T = fr[4].T_world_cam_gt
    ref_cw = torch.from_numpy(inv_se3(ref_T).astype(np.float32)).to(dev)
    intr = torch.tensor(it.as_tuple(), dtype=torch.float32, device=dev)
    pose32 = torch.from_numpy(f.T_world_cam_gt.astype(np.float32)).to(dev)
    rows: list[dict] = []

    def row(name, shape, ms, lookups=0):
        r = {"op": name, "shape": shape, "ms": round(ms, 4)}
        if lookups:
            r["G_lookups_per_s"] = round(lookups / (ms * 1e-3) / 1e9, 2)
        rows.append(r)
        print(f"  {name:<18} {shape:<22} {ms:9.3f} ms" + (f"  {r['G_lookups_per_s']:7.2f} G lookups/s" if lookups else ""),
              flush=True)

    row("ro_sample_points", "stride 8", time_op(lambda: ops.ro_sample_points(
        depth, 8, 5, it.fx, it.fy, it.cx, it.cy, 0.1, 8.0), dev, reps))
    sets = {k: torch.from_numpy(particle_sets(k, 2026)).to(dev) for k, _ in LEVELS}
    scale = torch.full((6,), 0.02, device=dev)
    for k, st in LEVELS + [(10240, 8)]:
        pts = ops.ro_sample_points(depth, st, 5, it.fx, it.fy, it.cx, it.cy, 0.1, 8.0)
        n = int(pts.shape[0])
        ms = time_op(lambda pts=pts, k=k: ops.ro_fitness(pts, sets[k][0], scale, pose32, ref_cw, intr,
                                                         (it.width, it.height), vol.tsdf, vol.dims, vol.geom),
                     dev, reps)
        row("ro_fitness", f"K={k} N={n}", ms, k * n)
    pts = ops.ro_sample_points(depth, 32, 5, it.fx, it.fy, it.cx, it.cy, 0.1, 8.0)
    n = int(pts.shape[0])
    row("ro_step", f"K=10240 N={n}", time_op(lambda: ops.ro_step(
        pts, sets[10240][0], np.full(6, 0.02), f.T_world_cam_gt, ref_cw, intr, (it.width, it.height), vol.tsdf,
        vol.dims, vol.geom, 200), dev, reps), 10240 * n)
    tr = load_config().tracking
    out = {}

    def loop():
        out["r"] = ops.ro_loop(depth, it, 0.1, 8.0, [sets[k] for k, _ in LEVELS], [s for _, s in LEVELS], start,
                               ref_cw, intr, (it.width, it.height), vol.tsdf, vol.dims, vol.geom, params)
    start = ops.RoStep(f.T_world_cam_gt, 0.3, True, np.full(6, 0.01), 0.3, 0, 0)
    params = ops.RoLoopParams(tr.s0, tr.iterations, False, 0.0, 0.0, tr.max_advantage)
    ms = time_op(loop, dev, reps)
    row("ro_loop", f"{tr.iterations} it, no early stop", ms, out["r"].lookups)
    tsdf, w, rgb = vol.tsdf.clone(), vol.weight.clone(), vol.rgb.clone()
    cw = torch.from_numpy(inv_se3(f.T_world_cam_gt).astype(np.float32)).to(dev)
    row("integrate", f"{it.width}x{it.height} colour", time_op(lambda: ops.integrate(
        depth, color, intr, cw, tsdf, w, rgb, vol.dims, vol.geom, vol.trunc, 40, 8.0, 2), dev, reps))
    return rows


def bench_loop(dev: torch.device, frames, n: int, regressor_arch: str | None) -> dict:
    from profusion_live.config import load_config
    from profusion_live.eval.trajectory import ate
    from profusion_live.pipeline.reconstruct import Reconstruction

    cfg = load_config().with_overrides(volume={"device": str(dev)},
                                       tracking={"regressor_policy": "always"} if regressor_arch else {})
    seq = ping_pong(frames, n)
    rec = Reconstruction(cfg, "tum", first_pose=seq[0].T_world_cam_gt)
    if regressor_arch:
        from profusion_live.tracking.regressor import PoseRegressor, build_model
        dtype = torch.bfloat16 if dev.type == "cuda" else None
        rec.tracker.regressor = PoseRegressor(build_model(regressor_arch, device=dev), device=dev, dtype=dtype)
    warm = min(10, n // 4)
    for fr in seq[:warm]:
        rec.step(fr)
    _sync(dev)
    t0 = time.perf_counter()
    for fr in seq[warm:]:
        rec.step(fr)
    _sync(dev)
    dt = time.perf_counter() - t0
    res = {"frames": n - warm, "fps": round((n - warm) / dt, 1), "ms_per_frame": round(dt / (n - warm) * 1e3, 2),
           "regressor": regressor_arch or "none"}
    poses = np.stack([r.pose for r in rec.results])
    gt = [f.T_world_cam_gt for f in seq[:len(poses)]]
    if all(g is not None for g in gt) and not regressor_arch:
        t = np.arange(len(poses), dtype=np.float64)  # ping-pong repeats timestamps: match by position
        res["ate_cm"] = round(ate(t, poses, t, np.stack(gt)).rmse_m * 100, 3)
    print(f"  loop {res['regressor']:<6} {res['frames']} frames: {res['fps']} frames/s ({res['ms_per_frame']} ms/frame)"
          + (f", ATE {res['ate_cm']} cm" if "ate_cm" in res else ""), flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="auto")
    ap.add_argument("--frames", type=int, default=200, help="frames of the whole-loop runs (GPU)")
    ap.add_argument("--reps", type=int, default=50)
    ap.add_argument("--arch", default="vitl", help="regressor size for the run with the network ('' skips it)")
    ap.add_argument("--require-cuda", action="store_true", help="exit 2 instead of measuring on the CPU")
    ap.add_argument("--json", help="write the results here")
    a = ap.parse_args(argv)
    ok, why = cuda_usable() if ops.has_kernel("ro_fitness") else (False, "profusion_live._C is not built")
    if a.device in ("auto", "cuda") and not ok:
        msg = f"bench_gpu: no usable CUDA ({why})"
        if a.require_cuda or a.device == "cuda":
            print(msg, file=sys.stderr)
            return 2
        print(msg + "; measuring on the CPU with small counts instead", flush=True)
        a.device, a.frames, a.reps = "cpu", min(a.frames, 24), min(a.reps, 3)
        a.arch = a.arch and "tiny"
    dev = resolve_device(a.device)
    name = torch.cuda.get_device_name(dev) if dev.type == "cuda" else f"CPU ({ops.backend()})"
    print(f"bench_gpu on {name}, torch {torch.__version__}", flush=True)
    _ds, frames = load_frames()
    with torch.inference_mode():
        rows = bench_ops(dev, frames, a.reps)
        loops = [bench_loop(dev, frames, a.frames, None)]
        if a.arch:
            loops.append(bench_loop(dev, frames, a.frames, a.arch))
    print("\n| what | shape | ms | G lookups/s |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['op']} | {r['shape']} | {r['ms']:.3f} | {r.get('G_lookups_per_s', '')} |")
    for lp in loops:
        extra = f", ATE {lp['ate_cm']} cm" if "ate_cm" in lp else ""
        print(f"| whole loop, regressor {lp['regressor']} | {lp['frames']} frames 640x480 | "
              f"{lp['ms_per_frame']:.2f} per frame | {lp['fps']} frames/s{extra} |")
    if a.json:
        Path(a.json).write_text(json.dumps({"device": name, "torch": torch.__version__, "host": platform.node(),
                                            "ops": rows, "loops": loops}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
