"""bf16 vs fp32 output of the pose-regression network on a real frame pair (issue 11).

The transformer runs in bf16 (as on CPUs with native bf16), the pose head always in fp32 on fp32 tokens;
the reference is the whole network in fp32. Without released weights (``--weights``) the network is
randomly initialised (seeded): the figures then say how much bf16 moves the output of *this* architecture,
not how accurate the pose is.

    python benchmarks/regressor_precision.py                                  # ViT-L, random init
    python benchmarks/regressor_precision.py --weights profusion_pr.pth --pairs 0:4 2:8
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from profusion_live.datasets import open_dataset
from profusion_live.geometry import rotation_angle
from profusion_live.tracking.regressor import PoseRegressor, build_model, load_regressor

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(SHARED / "tum_fr1_desk_first9"))
    ap.add_argument("--pairs", nargs="+", default=["0:4"], help="frame index pairs prev:cur")
    ap.add_argument("--arch", default="vitl")
    ap.add_argument("--weights", help="released weights (default: random init, seed 0)")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    ds = open_dataset(a.data)
    if a.weights:
        m32 = load_regressor(a.weights, a.arch, device="cpu", dtype=torch.float32).model
        what = f"weights {a.weights}"
    else:
        torch.manual_seed(0)
        m32 = build_model(a.arch)
        what = "random init (seed 0): no released weights on this machine"
    sd = m32.state_dict()
    r32 = PoseRegressor(m32, device="cpu", dtype=torch.float32, cache=False)
    m16 = build_model(a.arch)
    m16.load_state_dict(sd)
    r16 = PoseRegressor(m16, device="cpu", dtype=torch.bfloat16, cache=False)
    head_dtype = next(r16.model.pose_downstream_head2.parameters()).dtype
    print(f"{a.arch} ({what}); bf16 run: transformer {next(r16.model.enc_blocks.parameters()).dtype}, "
          f"pose head {head_dtype}")
    for pr in a.pairs:
        i, j = (int(x) for x in pr.split(":"))
        f0, f1 = ds[i], ds[j]
        t0 = time.perf_counter()
        T32 = r32.relative_pose(f0, f1)
        t1 = time.perf_counter()
        T16 = r16.relative_pose(f0, f1)
        t2 = time.perf_counter()
        dR = np.abs(T16[:3, :3] - T32[:3, :3]).max()
        ang = np.degrees(rotation_angle(T16[:3, :3].T @ T32[:3, :3]))
        dt = np.linalg.norm(T16[:3, 3] - T32[:3, 3])
        print(f"pair {i}:{j}: max|dR| {dR:.2e} ({ang:.3f} deg), |dt| {dt * 1000:.3f} mm "
              f"(|t| fp32 {np.linalg.norm(T32[:3, 3]):.3f} m); fp32 {t1 - t0:.1f} s, bf16 {t2 - t1:.1f} s")


if __name__ == "__main__":
    main()
