#!/usr/bin/env python3
"""The online revision of the first seconds (``tracking.bootstrap_revise``) in the live pipeline: its cost to the
tracking loop, side by side with the same run without it.

    python benchmarks/bench_bootstrap.py                       # kitchen 0-199, live (30 FPS, newest frame wins) + replay
    python benchmarks/bench_bootstrap.py --modes replay --seq tum_fr1_rpy_first40 --window 20

Each row: one run of the threaded live pipeline (pipeline/live.py) over a shared sequence, either ``live`` (frames
delivered at 30 FPS, the tracker takes the newest; the frame budget applies) or ``replay`` (every frame, as fast as
possible). Columns: frames tracked, frames dropped, the tracking loop's median / p95 / max ms per frame (the
re-integration runs inside it, between frames), the revision's reverse pass (seconds, background thread), its
re-integration (ms in all, the longest stall of the loop for it; "at close": the part done when the run closed,
waiting for the pass included), and ATE. Off and on alternate (``--repeat``) so the load of a shared
machine falls on both; compare ratios only.
"""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = next((p for p in (ROOT.parent / "shared" / "data", ROOT.parents[1] / "shared" / "data") if p.is_dir()),
              ROOT.parent / "shared" / "data")


def run(seq: Path, mode: str, on: bool, window: int, per_step: int, fps: float) -> dict:
    import numpy as np

    from profusion_live.capture.replay import DatasetSource
    from profusion_live.config import load_config
    from profusion_live.datasets import open_dataset
    from profusion_live.pipeline.live import LiveOptions, LivePipeline

    cfg = load_config().with_overrides(tracking=dict(bootstrap_revise=on, global_reverse_frames=window,
                                                     bootstrap_frames_per_step=per_step))
    ds = open_dataset(seq)
    src = DatasetSource(ds, fps=fps) if mode == "live" else DatasetSource(ds)
    pipe = LivePipeline(src, cfg, layout=ds.layout, options=LiveOptions(mode=mode), progress=False)
    pipe.run()
    rep = pipe.report(groundtruth=ds.groundtruth())
    ms = np.asarray(pipe.rec.frame_ms)
    return {"frames": rep["frames"], "dropped": rep["live"]["dropped"]["capture"],
            "median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "max": float(ms.max()),
            "ate": rep.get("ate", {}).get("rmse_cm", float("nan")), "bootstrap": rep.get("bootstrap")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", default="7scenes_redkitchen_0000-0199")
    ap.add_argument("--modes", nargs="*", default=["live", "replay"], choices=["live", "replay"])
    ap.add_argument("--window", type=int, default=90, help="tracking.global_reverse_frames")
    ap.add_argument("--per-step", type=int, nargs="*", default=[0], help="tracking.bootstrap_frames_per_step values")
    ap.add_argument("--fps", type=float, default=30.0, help="live mode: the source's frame rate")
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING)
    seq = SHARED / a.seq
    if not seq.is_dir():
        raise SystemExit(f"{seq} not found")
    print(f"{a.seq}, window {a.window} source frames")
    print("| mode | revision | frames tracked | dropped | ms per frame median / p95 / max | reverse s | "
          "re-integration ms / longest stall ms | ATE cm |")
    print("|---|---|---|---|---|---|---|---|")
    for mode in a.modes:
        for _ in range(a.repeat):
            for label, on, per in [("off", False, 0)] + [(f"on, {p or 'all'} per step", True, p) for p in a.per_step]:
                r = run(seq, mode, on, a.window, per, a.fps)
                b = r["bootstrap"] or {}
                rev = f"{b['reverse_ms'] / 1e3:.1f}" if "reverse_ms" in b else "-"
                rein = (f"{b['reintegrate_ms']:.0f} / {b['stall_ms_max']:.0f}" if "stall_ms_max" in b else "-") + \
                    (f" ({b['close_ms']:.0f} at close)" if "close_ms" in b else "") + \
                    ("" if not b or b.get("state") == "done" else f" ({b.get('state')})")
                print(f"| {mode} | {label} | {r['frames']} | {r['dropped']} | {r['median']:.0f} / "
                      f"{r['p95']:.0f} / {r['max']:.0f} | {rev} | {rein} | {r['ate']:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
