#!/usr/bin/env python3
"""ATE table of the shared real sequences: every start mode x stride, as in the README; or the accuracy ablation.

    python benchmarks/ate_table.py                 # all shared sequences, strides 1 and 3, modes zero and mix
    python benchmarks/ate_table.py --modes zero const_vel mix --strides 1 2 3
    python benchmarks/ate_table.py --modes mix zero reference:zero mix+carve   # the paper's tracker, carving
    python benchmarks/ate_table.py --modes mix --strides 1 --storage dense sparse   # both volumes, side by side

A mode ``reference:<start>`` runs ``tracking.method: reference`` (tracking/reference.py); ``<mode>+carve``
runs our tracker with ``volume.carve_free_space``.
    python benchmarks/ate_table.py --ablation      # RO only / + refinement / + weighting ..., start mix,
                                                   # strides 1 and 3, shared sequences + the synthetic demo sequence

Prints a markdown table (ATE-RMSE cm after SE(3) alignment, orientation RMSE deg, the same at the best clock
offset within +-50 ms (ms: offset), RPE median, untracked frames, FPS, median ms of the refinement step, seconds
of the offline global pass after the first pass — the FPS are the first pass's —, and of the online revision: the
seconds of its reverse pass (a background thread) and the longest stall of the tracking loop for it (offline: waiting
for the pass at the frame where it is applied, and re-integrating; a stream shorter than the window: all of it when
the run closes).
FPS is for this machine at the time of the run; compare ratios only. The synthetic demo sequence (90 frames,
640x480, fast motion, raw sensor, exact ground truth; rendered once into out/bench/) is reconstructed as ``profusion demo`` does: the first camera at
its ground-truth pose in a grid holding the room.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the shared data beside the checkout (../shared/data), or beside its parent for a worktree in a subfolder
SHARED = next((p for p in (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data") if p.is_dir()),
              ROOT.parent / "shared" / "data")
SEQS = ["tum_fr1_rpy_first40", "tum_fr1_desk_first9", "7scenes_redkitchen_0000-0199", "tum_fr3_cabinet_keyframes58"]
SYNTH = "synthetic_demo_fast"
# Ablation variants: name -> config overrides (each adds one component to the previous row).
VARIANTS = {
    "RO only": dict(tracking=dict(refine=False)),
    "+ refinement": dict(tracking=dict(refine=True)),
    "+ refinement + weighting": dict(tracking=dict(refine=True), volume=dict(weighting="depth_angle")),
    # the offline global pass (pipeline/refuse.py): the first 3 s tracked again backwards, the sequence fused again;
    # + pose graph: dense ICP edges between frames solved after it; + re-integration: each frame de-integrated,
    # registered again against all the others and integrated at its new pose
    "+ refinement + global pass": dict(tracking=dict(refine=True, global_pass=True)),
    "+ refinement + global pass + pose graph": dict(tracking=dict(refine=True, global_pass=True,
                                                                  global_pose_graph=True)),
    "+ refinement + global pass + re-integration": dict(tracking=dict(refine=True, global_pass=True,
                                                                      global_retrack=True)),
    # the online revision (pipeline/bootstrap.py): the same reverse pass of the first 3 s, during the run (background
    # thread), re-integrated in the map; "(20 frames)": a window of 20 source frames, so that it also triggers
    # mid-stream on the 40-frame fr1_rpy (at 90 it runs at the end there), beside the global pass over the same window
    "+ online revision": dict(tracking=dict(refine=True, bootstrap_revise=True)),
    "+ online revision (20 frames)": dict(tracking=dict(refine=True, bootstrap_revise=True, global_reverse_frames=20)),
    "+ refinement + global pass (20 frames)": dict(tracking=dict(refine=True, global_pass=True,
                                                                 global_reverse_frames=20)),
}


def _synthetic(cache: Path) -> Path:
    """The demo's input sequence (rendered once)."""
    from profusion_live.pipeline.demo import ROOM
    from profusion_live.synth import generate_sequence

    d = cache / SYNTH
    if not (d / "synth.json").is_file():
        generate_sequence(d, scene_seed=0, room_size=ROOM, motion="fast", n_frames=90, width=640, height=480,
                          overwrite=True)
    return d


def _run_synthetic(seq: Path, cfg, stride: int) -> dict:
    """Reconstruct the synthetic sequence with the demo's volume placement (first camera at its GT pose)."""
    import numpy as np

    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.demo import MARGIN
    from profusion_live.pipeline.reconstruct import reconstruct_dataset

    info = json.loads((seq / "synth.json").read_text())
    ds = open_dataset(seq, stride=stride)
    _, gt_p = ds.groundtruth()
    voxel = cfg.volume.voxel_size or 0.02
    room = np.asarray(info.get("room_size", (4.0, 5.0, 2.7)), dtype=np.float64)
    dims = tuple(int(math.ceil((r + 2 * MARGIN) / voxel / 8) * 8) for r in room)
    first_cam = tuple(float(x) for x in (gt_p[0][:3, 3] + MARGIN) / (np.asarray(dims) * voxel))
    cfg = cfg.with_overrides(volume=dict(voxel_size=voxel, dims=dims, first_cam=first_cam))
    with tempfile.TemporaryDirectory() as td:
        return reconstruct_dataset(ds, td, cfg, progress=False, mesh=False, first_pose=gt_p[0])


def _row(name: str, stride: int, label: str, r: dict) -> str:
    at, rp, bo = r.get("ate", {}), r.get("rpe", {}), r.get("ate_best_offset", {})
    nan = float("nan")
    rm = r.get("stage_ms", {}).get("refine")
    ref_ms = f"{rm['median']:.1f}" if rm else "-"
    gp = r.get("global_pass")
    gp_s = f"{gp['ms']['total'] / 1e3:.1f}" if gp and "ms" in gp else "-"
    bs = r.get("bootstrap")
    bs_s = "-"
    if bs and "reverse_ms" in bs:
        stall = "" if bs.get("at_end_of_stream") else f"{bs.get('stall_ms_max', 0):.0f}"
        if "close_ms" in bs:  # applied (or finished) when the run closed
            stall += f"{', ' if stall else ''}{bs['close_ms']:.0f} at close"
        bs_s = f"{bs['reverse_ms'] / 1e3:.1f} / {stall}" + ("" if bs["state"] == "done" else f" ({bs['state']})")
    best = (f"{bo['offset_ms']:+.0f}: {bo['rmse_cm']:.2f} / {bo['rot_rmse_deg']:.2f}" if bo
            else "- (no clock)")
    return (f"| {name} | {stride} | {label} | {r['frames']} | {at.get('rmse_cm', nan):.2f} | "
            f"{at.get('rot_rmse_deg', nan):.2f} | {best} | {rp.get('trans_median_cm', nan):.2f} / "
            f"{rp.get('rot_median_deg', nan):.2f} | {r['failed'] + r['gated']} | {r['fps']:.1f} | {ref_ms} | {gp_s} | {bs_s} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seqs", nargs="*", default=None, help=f"default: {SEQS} (+ {SYNTH} with --ablation)")
    ap.add_argument("--strides", nargs="*", type=int, default=[1, 3])
    ap.add_argument("--modes", nargs="*", default=None, help="start modes (default: zero mix; mix with --ablation)")
    ap.add_argument("--ablation", action="store_true", help="rows per accuracy component (see VARIANTS)")
    ap.add_argument("--variants", nargs="*", default=list(VARIANTS), help="ablation rows to run")
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench", help="where the synthetic input is kept")
    ap.add_argument("--json", type=Path, help="also write the reports of every run to this JSON file")
    ap.add_argument("--max-frames", type=int, help="first N frames of each sequence (before the stride)")
    ap.add_argument("--storage", nargs="*", choices=["dense", "sparse"], default=None,
                    help="volume.storage of each run (default: the config's); several: one row each, interleaved")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    from profusion_live import ops
    from profusion_live.config import load_config
    from profusion_live.pipeline.reconstruct import reconstruct

    seqs = a.seqs if a.seqs is not None else SEQS + ([SYNTH] if a.ablation else [])
    modes = a.modes or (["mix"] if a.ablation else ["zero", "mix"])
    runs = [(m, v, s) for m in modes for v in (a.variants if a.ablation else [None]) for s in (a.storage or [None])]
    bad = [v for _, v, _ in runs if v is not None and v not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown variant(s) {bad}; known: {list(VARIANTS)}")
    print(f"kernels: {ops.backend()}")
    print("| sequence | stride | " + ("variant (start)" if a.ablation else "start") + " | frames | ATE cm | rot deg | "
          "best offset ms: ATE cm / rot deg | RPE median cm / deg | untracked | FPS | refine ms | global pass s | "
          "online revision: reverse s / stall ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    out = []
    for name in seqs:
        synthetic = name == SYNTH
        seq = _synthetic(a.cache) if synthetic else SHARED / name
        if not seq.is_dir():
            print(f"skip {name}: {seq} not found")
            continue
        for stride in a.strides:
            for mode, variant, storage in runs:
                over = {k: dict(v) for k, v in VARIANTS[variant].items()} if variant else {}
                method, start = ("reference", mode.split(":", 1)[1]) if mode.startswith("reference:") else ("ours", mode)
                carve = start.endswith("+carve")
                start = start.removesuffix("+carve")
                over.setdefault("tracking", {}).update(start=start, method=method)
                if carve:
                    over.setdefault("volume", {})["carve_free_space"] = True
                if storage:
                    over.setdefault("volume", {})["storage"] = storage
                n = None if a.max_frames is None else -(-a.max_frames // stride)  # the same span at every stride
                cfg = load_config().with_overrides(data=dict(stride=stride, max_frames=n), **over)
                if synthetic:
                    r = _run_synthetic(seq, cfg, stride)
                else:
                    with tempfile.TemporaryDirectory() as td:
                        r = reconstruct(seq, td, cfg, progress=False, mesh=False)
                label = (f"{variant} ({mode})" if variant else mode) + (f", {storage}" if storage else "")
                print(_row(name, stride, label, r), flush=True)
                out.append({"sequence": name, "stride": stride, "start": mode, "variant": variant, "storage": storage,
                            **{k: r.get(k) for k in ("frames", "failed", "gated", "fps", "ate", "ate_best_offset",
                                                     "rpe", "stage_ms", "global_pass", "bootstrap", "volume")}})
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
