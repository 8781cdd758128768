"""Live-pipeline throughput on real 640x480 recordings, and the share of frames dropped at 30 FPS input.

Each sequence is replayed as its dataset folder (PNG colour + 16-bit PNG depth: ~13 ms of decoding per
frame on this machine) and as an MCAP recording made from it with ``profusion convert`` (JPEG colour,
zstd-compressed raw depth: what ``profusion scan --record`` writes; ~3 ms of decoding). For each:
  offline   Reconstruction.run over the frames (the baseline: no threads)
  replay    the live pipeline, blocking queue, every frame tracked: end-to-end FPS
  paced     the live pipeline fed at ``--fps`` (like a camera), size-1 latest-frame-wins queue, with the
            default frame budget (RO refinement cut after 75 % of the frame period, ``cut`` frames):
            frames dropped, tracked FPS, end-to-end latency, ATE
  paced-nob the same without a frame budget (the baseline: every frame refined to convergence)

    /work/venv/bin/python benchmarks/bench_live.py                       # fr1_rpy_first40, 7-Scenes kitchen (40)
    /work/venv/bin/python benchmarks/bench_live.py --seq 7scenes_redkitchen_0000-0199 --max-frames 120 --format mcap
    /work/venv/bin/python benchmarks/bench_live.py --seq tum_fr1_desk_first9 --max-frames 9 --json out.json
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from profusion_live import ops
from profusion_live.capture.convert import convert_dataset
from profusion_live.capture.replay import DatasetSource
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.eval.trajectory import ate
from profusion_live.pipeline.live import LiveOptions, LivePipeline
from profusion_live.pipeline.reconstruct import Reconstruction

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DEFAULT_SEQS = ("tum_fr1_rpy_first40", "7scenes_redkitchen_0000-0199")


def _open(path: Path, max_frames: int):
    """The dataset (folder or recording) behind a replay source of ``path``."""
    src = DatasetSource(path, max_frames=max_frames)
    src.open()
    return src.ds


def _ate_cm(rec, ds) -> float:
    gt = ds.groundtruth()
    if gt is None or len(rec.results) < 3:
        return float("nan")
    try:
        t, P = rec.trajectory()
        return 100 * ate(t, P, gt[0], gt[1]).rmse_m
    except Exception:  # noqa: BLE001 - too few matched poses: no figure
        return float("nan")


def bench_seq(name: str, path: Path, fmt: str, max_frames: int, fps: float, offline: bool, cfg) -> list[dict]:
    rows = []
    ds = _open(path, max_frames)
    w, h = ds.intrinsics.width, ds.intrinsics.height
    base = {"sequence": name, "format": fmt, "size": f"{w}x{h}", "frames": len(ds)}
    if offline:
        rec = Reconstruction(cfg, ds.layout)
        t0 = time.perf_counter()
        rec.run(ds.iter_frames(), progress=False)
        el = time.perf_counter() - t0
        rows.append({**base, "mode": "offline", "tracked": len(rec.results), "fps": len(rec.results) / el,
                     "track_ms": float(np.median(rec.frame_ms)), "e2e_ms": float("nan"), "e2e_p95_ms": float("nan"),
                     "dropped": 0, "dropped_pct": 0.0, "budget_cut": 0, "ate_cm": _ate_cm(rec, ds)})
        offline_poses = rec.trajectory()[1]
    for mode in ("replay", "paced", "paced-nobudget"):
        paced = mode != "replay"
        src = DatasetSource(path, realtime=paced, fps=fps if paced else None, max_frames=max_frames)
        opts = LiveOptions(mode="live" if paced else "replay", snapshot_every=0,
                           frame_budget_ms=0 if mode == "paced-nobudget" else None)
        pipe = LivePipeline(src, cfg, layout=ds.layout, progress=False, options=opts)
        pipe.run()
        lv = pipe.report()["live"]
        sm = lv["stage_ms"]
        label = {"replay": "replay", "paced": f"paced@{fps:g}", "paced-nobudget": f"paced@{fps:g}-nob"}[mode]
        row = {**base, "mode": label, "tracked": lv["processed"],
               "fps": lv["fps"], "track_ms": sm["track"]["median"], "e2e_ms": sm["e2e"]["median"],
               "e2e_p95_ms": sm["e2e"]["p95"], "dropped": lv["dropped"]["capture"],
               "dropped_pct": 100 * lv["dropped_share"], "budget_cut": lv["budget_stops"],
               "ate_cm": _ate_cm(pipe.rec, ds)}
        if mode == "replay" and offline:
            row["same_as_offline"] = bool(np.array_equal(pipe.rec.trajectory()[1], offline_poses))
        rows.append(row)
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", action="append", help="sequence folder name under ../shared/data (repeatable)")
    ap.add_argument("--max-frames", type=int, default=40)
    ap.add_argument("--fps", type=float, default=30.0, help="paced input rate")
    ap.add_argument("--no-offline", action="store_true", help="skip the offline baseline")
    ap.add_argument("--iterations", type=int, help="RO iterations (default: the config's)")
    ap.add_argument("--format", choices=("folder", "mcap", "both"), default="both",
                    help="replay the dataset folder, an MCAP recording converted from it, or both (default)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    cfg = load_config(None).with_overrides(tracking={"iterations": a.iterations})
    seqs = a.seq or list(DEFAULT_SEQS)
    # warm-up, untimed: particle sets, caches, first-touch memory of the volume. Measured: the first full run
    # of a process is ~2x slower per frame than the following ones (a 3-frame warm-up was not enough).
    for s in seqs:
        if (DATA / s).is_dir():
            w = open_dataset(DATA / s, max_frames=a.max_frames)
            Reconstruction(cfg, w.layout).run(w.iter_frames(), progress=False)
            break
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_live_") as tmp:
        for s in seqs:
            if not (DATA / s).is_dir():
                print(f"skipping {s}: {DATA / s} not found", file=sys.stderr)
                continue
            if a.format in ("folder", "both"):
                rows.extend(bench_seq(s, DATA / s, "folder", a.max_frames, a.fps, not a.no_offline, cfg))
            if a.format in ("mcap", "both"):
                rec_path = Path(tmp) / f"{s}.mcap"
                convert_dataset(DATA / s, rec_path, max_frames=a.max_frames)
                rows.extend(bench_seq(s, rec_path, "mcap", a.max_frames, a.fps, not a.no_offline, cfg))
    load = os.getloadavg()
    print(f"machine: {os.cpu_count()} cores, load average {load[0]:.1f} (shared machine: timings are noisy); "
          f"kernels {ops.backend()}; torch threads {__import__('torch').get_num_threads()}")
    hdr = (f"{'sequence':30s} {'format':6s} {'size':8s} {'mode':12s} {'frames':>6s} {'tracked':>7s} {'FPS':>6s} {'track ms':>8s} "
           f"{'e2e ms':>7s} {'e2e p95':>7s} {'dropped':>7s} {'drop %':>6s} {'cut':>4s} {'ATE cm':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['sequence']:30s} {r['format']:6s} {r['size']:8s} {r['mode']:12s} {r['frames']:6d} {r['tracked']:7d} {r['fps']:6.2f} "
              f"{r['track_ms']:8.0f} {r['e2e_ms']:7.0f} {r['e2e_p95_ms']:7.0f} {r['dropped']:7d} {r['dropped_pct']:6.1f} "
              f"{r['budget_cut']:4d} {r['ate_cm']:6.2f}"
              + ("" if "same_as_offline" not in r else f"  same trajectory as offline: {r['same_as_offline']}"))
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
