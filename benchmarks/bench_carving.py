#!/usr/bin/env python3
"""Cost of free-space carving (``volume.carve_free_space``) per 640x480 frame: integrate with and without.

Fuses the ground-truth-posed frames of the shared real sequences into their default volume (TUM: 1 cm,
512^3; 7-Scenes: 2 cm) twice, interleaved frame by frame (carving off / on, separate volumes), and prints
the median integration time of each and the bricks updated. Timings are for this machine at the time of
the run; the difference is what carving costs.

    python benchmarks/bench_carving.py --frames 20
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="*", default=["tum_fr1_desk_first9", "7scenes_redkitchen_0000-0199"])
    ap.add_argument("--frames", type=int, default=20)
    a = ap.parse_args()
    from profusion_live import ops
    from profusion_live.config import load_config, resolve_volume
    from profusion_live.datasets import open_dataset
    from profusion_live.fusion.volume import TSDFVolume

    print(f"kernels: {ops.backend()}")
    print("| sequence | voxel | frames | integrate ms (median) | with carving ms | extra ms | bricks | with carving |")
    print("|---|---|---|---|---|---|---|---|")
    for name in a.seqs:
        ds = open_dataset(SHARED / name, max_frames=a.frames)
        v = resolve_volume(load_config().volume, ds.layout)
        frames = [f for f in ds if f.T_world_cam_gt is not None]
        P0 = frames[0].T_world_cam_gt
        vols = [TSDFVolume.around_camera(v.dims, v.voxel_size, v.first_cam, P0, trunc=v.trunc,
                                         depth_max=v.depth_max, mark_stride=v.mark_stride) for _ in range(2)]
        ms = [[], []]
        nb = [[], []]
        for f in frames:
            for k in (0, 1):
                t0 = time.perf_counter()
                nb[k].append(vols[k].integrate(f.depth, f.color, f.intrinsics, f.T_world_cam_gt, carve=bool(k)))
                ms[k].append((time.perf_counter() - t0) * 1e3)
        m0, m1 = np.median(ms[0]), np.median(ms[1])
        print(f"| {name} | {v.voxel_size * 100:.0f} cm | {len(frames)} | {m0:.1f} | {m1:.1f} | {m1 - m0:.1f} | "
              f"{int(np.median(nb[0]))} | {int(np.median(nb[1]))} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
