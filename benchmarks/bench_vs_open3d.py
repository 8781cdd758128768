#!/usr/bin/env python3
"""Side by side on the same frames in one run: profusion_live vs Open3D dense SLAM (CPU).

Both get the same preloaded frames (decoding is not timed for either), the same voxel size and
the same depth range. Prints FPS (frames / processing wall time) and ATE (SE(3)-aligned,
translation cm and orientation deg) per method and the FPS ratio.

    python benchmarks/bench_vs_open3d.py                       # shared sequences, stride 1
    python benchmarks/bench_vs_open3d.py --stride 3 --modes zero mix
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
DEFAULT_SEQS = ["tum_fr1_rpy_first40", "tum_fr1_desk_first9", "7scenes_redkitchen_0000-0199"]


def load(seq: Path, stride: int, max_frames: int | None):
    from profusion_live.datasets import open_dataset

    ds = open_dataset(seq, stride=stride, max_frames=max_frames)
    frames = list(ds)
    return ds, frames


def run_ours(ds, frames, voxel: float, depth_max: float, mode: str, storage: str | None = None):
    from profusion_live.config import load_config
    from profusion_live.eval.trajectory import ate
    from profusion_live.pipeline.reconstruct import Reconstruction

    vol = dict(voxel_size=voxel, depth_max=depth_max) | ({"storage": storage} if storage else {})
    cfg = load_config().with_overrides(volume=vol, tracking=dict(start=mode))
    rec = Reconstruction(cfg, ds.layout)
    rec.run(frames, total=len(frames), progress=False)
    t, p = rec.trajectory()
    gt = ds.groundtruth()
    a = ate(t, p, *gt) if gt is not None else None
    fps = len(frames) / rec.wall_s
    fails = sum(r.state in ("failed", "gated") for r in rec.results)
    return fps, a, fails


def run_open3d(ds, frames, voxel: float, depth_max: float):
    from profusion_live.eval.trajectory import ate
    from profusion_live.util import import_open3d

    o3d = import_open3d()  # the one door: loads a libusb first (a fresh machine has none)
    o3c = o3d.core

    dev = o3c.Device("CPU:0")
    intr = ds.intrinsics
    K = o3c.Tensor(intr.K, o3c.float64)
    T = o3c.Tensor(np.eye(4))
    depth_scale = 1000.0
    model = o3d.t.pipelines.slam.Model(voxel, 16, 30000, T, dev)
    h, w = frames[0].depth.shape
    inp = o3d.t.pipelines.slam.Frame(h, w, K, dev)
    ray = o3d.t.pipelines.slam.Frame(h, w, K, dev)
    imgs = [(o3d.t.geometry.Image(np.ascontiguousarray(np.round(f.depth * depth_scale).astype(np.uint16))),
             o3d.t.geometry.Image(np.ascontiguousarray(f.color))) for f in frames]
    poses = []
    t0 = time.perf_counter()
    for i, (d, c) in enumerate(imgs):
        inp.set_data_from_image("depth", d)
        inp.set_data_from_image("color", c)
        if i > 0:
            res = model.track_frame_to_model(inp, ray, depth_scale, depth_max, 0.07)
            T = T @ res.transformation
        poses.append(T.cpu().numpy())
        model.update_frame_pose(i, T)
        model.integrate(inp, depth_scale, depth_max, 8.0)
        model.synthesize_model_frame(ray, depth_scale, 0.1, depth_max, 8.0, False)
    wall = time.perf_counter() - t0
    t = np.array([f.timestamp for f in frames])
    gt = ds.groundtruth()
    a = ate(t, np.array(poses), *gt) if gt is not None else None
    return len(frames) / wall, a


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="*", default=DEFAULT_SEQS, help="sequence folders (names under ../shared/data or paths)")
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--max-frames", type=int, default=None)
    ap.add_argument("--voxel", type=float, default=0.01, help="voxel size for both methods (m)")
    ap.add_argument("--depth-max", type=float, default=3.0, help="depth range for both methods (m)")
    ap.add_argument("--modes", nargs="*", default=["zero", "mix"], help="our start modes to run")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--storage", nargs="*", default=[None], choices=["dense", "sparse"],
                    help="our volume.storage, one row each (default: the config's)")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from profusion_live import ops

    print(f"kernels: {ops.backend()}; voxel {a.voxel} m, depth <= {a.depth_max} m, stride {a.stride}")
    rows = []
    for name in a.seqs:
        seq = Path(name) if Path(name).exists() else SHARED / name
        if not seq.exists():
            print(f"skip {name}: not found ({seq})")
            continue
        ds, frames = load(seq, a.stride, a.max_frames)
        o3d_fps = None
        if not a.no_open3d:
            o3d_fps, oa = run_open3d(ds, frames, a.voxel, a.depth_max)
            rows.append((ds.name, len(frames), "open3d slam", o3d_fps, oa, None, 1.0))
        for mode in a.modes:
            for st in a.storage:
                fps, pa, fails = run_ours(ds, frames, a.voxel, a.depth_max, mode, st)
                label = f"ours ({mode}{', ' + st if st else ''})"
                rows.append((ds.name, len(frames), label, fps, pa, fails, fps / o3d_fps if o3d_fps else None))
    print()
    print("| sequence | frames | method | FPS | x Open3D | ATE cm | rot deg | untracked |")
    print("|---|---|---|---|---|---|---|---|")
    for name, n, m, fps, at, fails, ratio in rows:
        ate_s = f"{at.rmse_m * 100:.2f}" if at else "-"
        rot_s = f"{at.rot_rmse_rotalign_deg:.2f}" if at else "-"
        print(f"| {name} | {n} | {m} | {fps:.1f} | {ratio:.2f} | {ate_s} | {rot_s} | {'-' if fails is None else fails} |"
              if ratio is not None else f"| {name} | {n} | {m} | {fps:.1f} | - | {ate_s} | {rot_s} | - |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
