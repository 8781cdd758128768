#!/usr/bin/env python3
"""ATE table of the shared real sequences: every start mode x stride, as in the README.

    python benchmarks/ate_table.py                 # all shared sequences, strides 1 and 3, modes zero and mix
    python benchmarks/ate_table.py --modes zero const_vel mix --strides 1 2 3
    python benchmarks/ate_table.py --modes mix zero reference:zero mix+carve   # the paper's tracker, carving

A mode ``reference:<start>`` runs ``tracking.method: reference`` (tracking/reference.py); ``<mode>+carve``
runs our tracker with ``volume.carve_free_space``.

Prints a markdown table (ATE-RMSE cm after SE(3) alignment, orientation RMSE deg, RPE median,
untracked frames, FPS). FPS is for this machine at the time of the run; compare ratios only.
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "data"
SEQS = ["tum_fr1_rpy_first40", "tum_fr1_desk_first9", "7scenes_redkitchen_0000-0199", "tum_fr3_cabinet_keyframes58"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="*", default=SEQS)
    ap.add_argument("--strides", nargs="*", type=int, default=[1, 3])
    ap.add_argument("--modes", nargs="*", default=["zero", "mix"])
    ap.add_argument("--max-frames", type=int, help="first N frames of each sequence (before the stride)")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from profusion_live import ops
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct

    print(f"kernels: {ops.backend()}")
    print("| sequence | stride | start | frames | ATE cm | rot deg | RPE median cm / deg | untracked | FPS |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name in a.seqs:
        seq = SHARED / name
        if not seq.is_dir():
            print(f"skip {name}: {seq} not found")
            continue
        for stride in a.strides:
            for mode in a.modes:
                method, start = ("reference", mode.split(":", 1)[1]) if mode.startswith("reference:") else ("ours", mode)
                carve = start.endswith("+carve")
                start = start.removesuffix("+carve")
                n = None if a.max_frames is None else -(-a.max_frames // stride)  # the same span at every stride
                cfg = load_config().with_overrides(data=dict(stride=stride, max_frames=n),
                                                   tracking=dict(start=start, method=method),
                                                   volume=dict(carve_free_space=carve or None))
                with tempfile.TemporaryDirectory() as td:
                    r = reconstruct(seq, td, cfg, progress=False, mesh=False)
                at, rp = r.get("ate", {}), r.get("rpe", {})
                print(f"| {name} | {stride} | {mode} | {r['frames']} | {at.get('rmse_cm', float('nan')):.2f} | "
                      f"{at.get('rot_rmse_deg', float('nan')):.2f} | {rp.get('trans_median_cm', float('nan')):.2f} / "
                      f"{rp.get('rot_median_deg', float('nan')):.2f} | {r['failed'] + r['gated']} | {r['fps']:.1f} |",
                      flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
