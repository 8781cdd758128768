"""Sparse brick pool vs dense grid, side by side in one run (issue #19).

Kernels (default): TUM fr1/desk frames fused into a dense 512^3 grid at 1 cm and into sparse volumes with the same
window, without and with the RO cache (fusion/ro_cache.py); integrate ms/frame, RO fitness G lookups/s per SIMD level
(one thread, its CPU time, best of ``--reps``; calls interleaved; results asserted bit-identical) and the volume bytes.

End to end (``--e2e``): ``profusion reconstruct`` on the shared sequences with ``--storage dense``, sparse with the
dense grid's fixed window (``volume.grow: false``) with and without the RO cache, and sparse growing, runs
interleaved ``--runs`` times: FPS (median), CPU ms per frame of the whole process (user + system, the least of the
runs; with ``--e2e-threads 1`` that is the work done, robust to a loaded machine), peak RSS of the run, volume
bytes, bricks, ATE, and whether the trajectory equals dense's bit for bit.

    python benchmarks/bench_sparse.py [--reps 15]
    python benchmarks/bench_sparse.py --e2e [--runs 2] [--e2e-threads 1]
    python benchmarks/bench_sparse.py --inproc [--runs 3]     # end to end, one thread, CPU time per frame
    python benchmarks/bench_sparse.py --lockstep [--threads 2]  # RO and fusion of the same frames, call by call

Lock step (``--lockstep``): dense and sparse (the dense grid's window, the RO cache) reconstructions of the shared
sequences advance frame by frame; each RO and refinement call of the sparse run (``ops.ro_step``, ``ops.ro_loop``, ``ops.refine_accumulate``) is run
again at that moment on both volumes, alternately, best of ``--reps`` (same inputs, same map: the trajectories
are bit-identical), and each frame's fusion (``TSDFVolume.integrate``, timed once per run) follows. Alternating
call by call puts both under the same load: the ratio holds on a busy machine where whole runs do not.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from tum_workload import ROOT, SHARED, TUM_INTR, load_frames, ro_fitness_inputs


def kernels(reps: int, threads: int, search: float, ro_cache: float) -> None:
    from profusion_live import ops
    from profusion_live.frame import Intrinsics
    from profusion_live.fusion.volume import TSDFVolume

    # one thread, its CPU time (best of reps): robust to a loaded machine; lookups/s per core
    clock = time.thread_time if threads == 1 else time.perf_counter
    torch.set_num_threads(threads)
    frames, src = load_frames(9)
    K_ = Intrinsics(*TUM_INTR, 640, 480)
    T0 = frames[0][2]
    n, vs = 512, 0.01
    origin = T0[:3, 3] + T0[:3, 2] * 1.5 - n * vs / 2
    vols = {"dense": TSDFVolume((n, n, n), vs, origin, trunc=0.05, depth_max=4.0),
            "sparse": TSDFVolume((n, n, n), vs, origin, trunc=0.05, depth_max=4.0, sparse=True, grow=False),
            "cached": TSDFVolume((n, n, n), vs, origin, trunc=0.05, depth_max=4.0, sparse=True, grow=False,
                                 ro_cache=ro_cache)}
    print(f"backend: {ops.backend()}  threads: {torch.get_num_threads()}  data: {src}  grid {n}^3 at {vs * 100:.0f} cm")
    ts: dict[str, list[float]] = {k: [] for k in vols}
    for depth, color, T in frames:
        for name, v in vols.items():
            t0 = time.perf_counter()
            v.integrate(depth.numpy(), color.numpy(), K_, T)
            ts[name].append((time.perf_counter() - t0) * 1e3)
    for name, v in vols.items():
        print(f"integrate {name:6s}: {statistics.median(ts[name][1:]):6.2f} ms/frame (min {min(ts[name][1:]):.2f})  "
              f"volume {v.memory_bytes / 2**20:7.1f} MiB  bricks {v.n_allocated}")
    d, s = vols["dense"], vols["sparse"]
    assert np.array_equal(d.bricks(np.flatnonzero(d.touched))[0], s.bricks(np.flatnonzero(s.touched))[0])
    pose, ref_cw, work = ro_fitness_inputs(frames)
    intr = torch.tensor(TUM_INTR, dtype=torch.float32)
    print(f"{'ro_fitness':24s} {'simd':7s} {'dense G/s':>10s} {'sparse G/s':>11s} {'sparse/dense':>13s} "
          f"{'cached G/s':>11s} {'cached/dense':>13s}   (cached: sparse + a {ro_cache:g} m RO cache; scalar does not read it)")
    for K, pts, p in work:
        N = len(pts)
        scale = torch.full((6,), float(search))
        for lv in ops.simd_levels():
            calls = {name: (lambda vol=vol: ops.ro_fitness(pts, p, scale, pose, ref_cw, intr, (640, 480), vol.tsdf,
                                                           vol.dims, vol.geom, lv, **vol.ro_args()))
                     for name, vol in vols.items()}
            ref = calls["dense"]()
            for name in ("sparse", "cached"):  # bit-identical sums and counts
                got = calls[name]()
                assert torch.equal(ref[0], got[0]) and torch.equal(ref[1], got[1]), name
            t: dict[str, list[float]] = {k: [] for k in calls}
            for _ in range(reps):  # interleaved: the machine's load hits both alike
                for name, fn in calls.items():
                    t0 = clock()
                    fn()
                    t[name].append(clock() - t0)
            g = {k: K * N / min(x) / 1e9 for k, x in t.items()}
            print(f"K={K:<6d} N={N:<6d}       {ops.SIMD_NAMES[lv]:7s} {g['dense']:10.2f} {g['sparse']:11.2f} "
                  f"{g['sparse'] / g['dense']:13.2f} {g['cached']:11.2f} {g['cached'] / g['dense']:13.2f}")


SEQS = [("tum_fr1_rpy_first40", []), ("7scenes_redkitchen_0000-0199", ["--stride", "2"])]
MODES = [("dense", ["--storage", "dense"]), ("sparse-fixed", ["--storage", "sparse", "--config", "{fixed}"]),
         ("sparse-fixed-nocache", ["--storage", "sparse", "--config", "{nocache}"]),
         ("sparse-grow", ["--storage", "sparse"])]


def e2e(runs: int, threads: int = 0) -> None:
    tmp = Path(tempfile.mkdtemp(prefix="bench_sparse_"))
    fixed = tmp / "fixed.yaml"
    fixed.write_text("volume:\n  grow: false\n")
    nocache = tmp / "nocache.yaml"
    nocache.write_text("volume:\n  grow: false\n  ro_cache: 0\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    if threads:  # one thread: the process CPU time is the work done, whatever the machine's load
        env["OMP_NUM_THREADS"] = str(threads)
    for seq, extra in SEQS:
        if not (SHARED / seq).is_dir():
            print(f"{seq}: not found under {SHARED}, skipped")
            continue
        res: dict[str, list[dict]] = {m: [] for m, _ in MODES}
        for r in range(runs):
            for mode, args in MODES:
                out = tmp / f"{seq}_{mode}_{r}"
                args = [a.replace("{fixed}", str(fixed)).replace("{nocache}", str(nocache)) for a in args]
                cmd = [sys.executable, "-c",
                       "import resource, sys, runpy; sys.argv = sys.argv[1:]; "
                       "from profusion_live.cli.main import main\n"
                       "try:\n    rc = main(sys.argv[1:])\nexcept SystemExit as e:\n    rc = e.code\n"
                       "ru = resource.getrusage(resource.RUSAGE_SELF)\n"
                       "print('PEAK_RSS_KB', ru.ru_maxrss, 'CPU_S', ru.ru_utime + ru.ru_stime, file=sys.stderr)\n"
                       "sys.exit(rc)",
                       "profusion", "reconstruct", str(SHARED / seq), "--out", str(out), *extra, *args]
                p = subprocess.run(cmd, env=env, capture_output=True, text=True)
                if p.returncode != 0:
                    print(f"{seq} {mode}: failed\n{p.stderr[-2000:]}")
                    continue
                rss = int(p.stderr.rsplit("PEAK_RSS_KB", 1)[1].split()[0])
                cpu_s = float(p.stderr.rsplit("CPU_S", 1)[1].split()[0])
                rep = json.loads((out / "report.json").read_text())
                same = (out / "trajectory.txt").read_bytes() == (tmp / f"{seq}_dense_{r}" / "trajectory.txt").read_bytes()
                res[mode].append({"same": same, "fps": rep["fps"], "cpu_ms": cpu_s * 1e3 / rep["frames"],
                                  "rss_mb": rss / 1024, "vol_mb": rep["volume"]["memory_mb"],
                                  "bricks": rep["volume"]["bricks_allocated"],
                                  "ate_cm": rep.get("ate", {}).get("rmse_cm", float("nan")),
                                  "dims": rep["volume"]["dims"]})
        print(f"\n{seq} {' '.join(extra)} ({runs} interleaved runs; FPS median)")
        print(f"{'mode':21s} {'FPS':>6s} {'FPS/dense':>9s} {'CPU ms/frame':>12s} {'CPU/dense':>9s} {'peak RSS MB':>12s} "
              f"{'volume MB':>10s} {'bricks':>7s} {'ATE cm':>14s} {'traj = dense':>12s}  window")
        base = statistics.median([x["fps"] for x in res["dense"]]) if res["dense"] else float("nan")
        base_cpu = min(x["cpu_ms"] for x in res["dense"]) if res["dense"] else float("nan")
        for mode, xs in res.items():
            if not xs:
                continue
            fps = statistics.median([x["fps"] for x in xs])
            cpu = min(x["cpu_ms"] for x in xs)
            ates = " / ".join(f"{x['ate_cm']:.2f}" for x in xs)
            print(f"{mode:21s} {fps:6.2f} {fps / base:9.2f} {cpu:12.1f} {cpu / base_cpu:9.2f} "
                  f"{max(x['rss_mb'] for x in xs):12.0f} {xs[-1]['vol_mb']:10.1f} {xs[-1]['bricks']:7d} {ates:>14s} "
                  f"{'yes' if all(x['same'] for x in xs) else 'no':>12s}  {'x'.join(map(str, xs[-1]['dims']))}")


def inproc(runs: int) -> None:
    """End to end in this process on one thread: the CPU time of ``Reconstruction.run`` per frame (thread CPU time:
    the work done, whatever the machine's load), dense / sparse with the dense grid's window and the RO cache /
    the same without the cache, interleaved, the least of ``runs``; trajectories compared bit for bit."""
    import dataclasses

    from profusion_live.config import load_config
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.reconstruct import Reconstruction

    torch.set_num_threads(1)
    modes = {"dense": {"storage": "dense"}, "sparse-fixed": {"storage": "sparse", "grow": False},
             "sparse-fixed-nocache": {"storage": "sparse", "grow": False, "ro_cache": 0.0}}
    for seq, layout, stride in (("tum_fr1_rpy_first40", "tum", 1), ("7scenes_redkitchen_0000-0199", "7scenes", 2)):
        if not (SHARED / seq).is_dir():
            print(f"{seq}: not found under {SHARED}, skipped")
            continue
        frames = list(open_dataset(SHARED / seq))[::stride]
        ms: dict[str, list[float]] = {m: [] for m in modes}
        traj: dict[str, np.ndarray] = {}
        for _ in range(runs):
            for m, kw in modes.items():
                cfg = load_config(None)
                cfg = dataclasses.replace(cfg, volume=dataclasses.replace(cfg.volume, **kw))
                rec = Reconstruction(cfg, layout)
                t0 = time.thread_time()
                rec.run(iter(frames), progress=False)
                ms[m].append((time.thread_time() - t0) * 1e3 / len(frames))
                traj[m] = rec.trajectory()[1]
        print(f"\n{seq} stride {stride}, {len(frames)} frames, 1 thread, {runs} interleaved runs (thread CPU ms/frame)")
        base = min(ms["dense"])
        for m, x in ms.items():
            same = np.array_equal(traj[m], traj["dense"])
            print(f"{m:21s} {min(x):7.1f} ms/frame  speed vs dense {base / min(x):5.2f}  (runs: "
                  f"{' '.join(f'{v:.1f}' for v in x)})  trajectory = dense: {'yes' if same else 'no'}")


def lockstep(reps: int, threads: int) -> None:
    from profusion_live.datasets import open_dataset

    torch.set_num_threads(threads)
    for seq, layout, stride in (("tum_fr1_rpy_first40", "tum", 1), ("7scenes_redkitchen_0000-0199", "7scenes", 2)):
        if not (SHARED / seq).is_dir():
            print(f"{seq}: not found under {SHARED}, skipped")
            continue
        _lockstep_run(seq, list(open_dataset(SHARED / seq))[::stride], layout, stride, reps, threads)


def _lockstep_run(seq: str, frames: list, layout: str, stride: int, reps: int, threads: int) -> None:
    import dataclasses

    from profusion_live.config import load_config
    from profusion_live.fusion.volume import TSDFVolume
    from profusion_live.pipeline.reconstruct import Reconstruction
    from profusion_live import ops as ops_

    clock = time.thread_time if threads == 1 else time.perf_counter
    names = ("ro_step", "ro_loop", "refine_accumulate")
    real = {op: getattr(ops_, op) for op in names}
    vol_arg = {"ro_step": 7, "ro_loop": 10, "refine_accumulate": 2}  # position of (tsdf, dims, geom) in the args
    real_integrate = TSDFVolume.integrate
    recs = {}
    for name, kw in (("dense", {"storage": "dense"}), ("sparse", {"storage": "sparse", "grow": False})):
        cfg = load_config(None)
        recs[name] = Reconstruction(dataclasses.replace(cfg, volume=dataclasses.replace(cfg.volume, **kw)), layout)
    vols = {n: r.volume for n, r in recs.items()}
    parts = (*names, "fusion")
    ms = {(n, part): 0.0 for n in vols for part in parts}

    def vol_kw(op: str, v) -> dict:
        return {"table": v.table} if op == "refine_accumulate" else v.ro_args()

    def timed(op: str):
        f, vi = real[op], vol_arg[op]

        def call(*args, **kw):
            kw = {k: v for k, v in kw.items() if k not in ("table", "cache")}
            best = {n: float("inf") for n in vols}
            for _ in range(reps):
                for n, v in vols.items():
                    a = list(args)
                    a[vi:vi + 3] = [v.tsdf, v.dims, v.geom]
                    t0 = clock()
                    f(*a, **kw, **vol_kw(op, v))
                    best[n] = min(best[n], clock() - t0)
            for n in vols:
                ms[n, op] += best[n] * 1e3
            return f(*args, **kw, **vol_kw(op, vols["sparse"]))
        return call

    def integrate(self, *a, **kw):
        t0 = clock()
        r = real_integrate(self, *a, **kw)
        ms["dense" if self is vols["dense"] else "sparse", "fusion"] += (clock() - t0) * 1e3
        return r

    TSDFVolume.integrate = integrate
    try:
        for fr in frames:  # the sparse frame first: its RO calls see both maps before this frame is fused
            for op in names:
                setattr(ops_, op, timed(op))
            recs["sparse"].step(fr)
            for op in names:
                setattr(ops_, op, real[op])
            recs["dense"].step(fr)
    finally:
        for op in names:
            setattr(ops_, op, real[op])
        TSDFVolume.integrate = real_integrate
    same = np.array_equal(recs["dense"].trajectory()[1], recs["sparse"].trajectory()[1])
    n = len(frames)
    print(f"\n{seq} stride {stride}, {n} frames, {threads} thread(s), RO calls best of {reps} alternated "
          f"({'thread CPU' if threads == 1 else 'wall'} ms/frame); trajectory = dense: {'yes' if same else 'no'}")
    print(f"{'part':18s} {'dense':>8s} {'sparse':>8s} {'sparse/dense':>13s}")
    for part in (*parts, "total"):
        d, sp = (sum(ms[m, p] for p in (parts if part == "total" else (part,))) for m in ("dense", "sparse"))
        print(f"{part:18s} {d / n:8.2f} {sp / n:8.2f} {sp / max(d, 1e-9):13.3f}")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--threads", type=int, default=1,
                    help="fitness threads (1: thread CPU time, robust to load; else wall time)")
    ap.add_argument("--search", type=float, default=0.02,
                    help="search size of the particles (metres / quaternion units; RO: 0.09 at first, ~0.01 later)")
    ap.add_argument("--ro-cache", type=float, default=4.0, help="side (m) of the cached volume's RO cache")
    ap.add_argument("--inproc", action="store_true",
                    help="end to end in this process on one thread (thread CPU time per frame) instead")
    ap.add_argument("--e2e", action="store_true", help="end-to-end runs of profusion reconstruct instead")
    ap.add_argument("--lockstep", action="store_true",
                    help="RO calls and fusion of dense and sparse runs in lock step, alternated call by call "
                         "(--reps 5 is plenty; --threads as above)")
    ap.add_argument("--runs", type=int, default=2, help="interleaved runs per mode (--e2e)")
    ap.add_argument("--e2e-threads", type=int, default=0,
                    help="OMP_NUM_THREADS of the --e2e runs (0: the default; 1: CPU time = work, robust to load)")
    a = ap.parse_args(argv)
    if a.inproc:
        inproc(max(a.runs, 1))
    elif a.lockstep:
        lockstep(a.reps, a.threads)
    elif a.e2e:
        e2e(a.runs, a.e2e_threads)
    else:
        kernels(a.reps, a.threads, a.search, a.ro_cache)


if __name__ == "__main__":
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    main()
