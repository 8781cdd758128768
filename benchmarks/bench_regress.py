"""Wall time of a 12-recording regression suite: --jobs 1 vs --jobs 2 vs a local Ray (2 CPUs).

    python benchmarks/bench_regress.py [--work out/bench/regress] [--frames 30] [--width 160 --height 120]

Makes the suite itself (``profusion synth``: 6 dataset folders and 6 converted to MCAP, four motions, six
scenes), records a baseline (in this process), then times ``run_suite`` for each mode (worker start-up and
Ray start-up included) and checks that every mode gives the same verdicts and values (timings aside).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from profusion_live.regress import RunOptions, load_suite, run_suite

MOTIONS = ("smooth", "shake", "fast", "fast_rotation")


def make_suite(work: Path, frames: int, width: int, height: int) -> Path:
    from profusion_live.capture.convert import convert_dataset
    from profusion_live.synth import generate_sequence

    rec = work / "recordings"
    rec.mkdir(parents=True, exist_ok=True)
    entries = []
    for i in range(12):
        motion = MOTIONS[i % len(MOTIONS)]
        name = f"s{i:02d}_{motion}"
        folder = (work / "src" / name) if i % 2 else rec / name
        if not folder.exists():
            generate_sequence(folder, scene_seed=i // 2, motion=motion, n_frames=frames, width=width, height=height,
                              seed=i)
        if i % 2:
            mcap = rec / f"{name}.mcap"
            if not mcap.exists():
                convert_dataset(folder, mcap)
            entries.append(f"recordings/{name}.mcap")
        else:
            entries.append(f"recordings/{name}")
    manifest = work / "suite.yaml"
    manifest.write_text(yaml.safe_dump({
        "name": "bench12",
        "defaults": {"config": {"volume": {"voxel_size": 0.02, "dims": [160, 128, 160]}}},
        "recordings": entries}, sort_keys=False))
    return manifest


def comparable(run) -> dict:
    return {o["name"]: (o["status"], {c["metric"]: c["value"] for c in o["checks"] if c["metric"] != "fps"})
            for o in run.outcomes}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="out/bench/regress")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--repeat", type=int, default=1, help="time each mode this many times (alternating)")
    ap.add_argument("--no-ray", action="store_true")
    a = ap.parse_args()
    work = Path(a.work)
    suite = load_suite(make_suite(work, a.frames, a.width, a.height))
    base = work / "baseline.json"
    run_suite(suite, work / "base", baseline=base, options=RunOptions(jobs=0), update_baseline=True)
    modes = [("--jobs 1", RunOptions(jobs=1)), ("--jobs 2", RunOptions(jobs=2))]
    if not a.no_ray:
        modes.append(("--ray (local, 2 CPUs)", RunOptions(ray="local", jobs=2)))
    rows, ref = [], None
    for rep in range(a.repeat):
        for label, opts in modes:
            t0 = time.perf_counter()
            run = run_suite(suite, work / label.split()[0].strip("-"), baseline=base, options=opts)
            wall = time.perf_counter() - t0
            c = comparable(run)
            ref = ref or c
            rows.append({"mode": label, "wall_s": round(wall, 1), "same_as_jobs1": c == ref,
                         "statuses": sorted({o["status"] for o in run.outcomes}),
                         "sum_recording_s": round(sum(o["wall_s"] for o in run.outcomes), 1),
                         "load_avg": round(os.getloadavg()[0], 1)})
            print(json.dumps(rows[-1]), flush=True)
    (work / "timings.json").write_text(json.dumps(rows, indent=1))
    print("\n| mode | wall s | sum of per-recording s | same values as --jobs 1 | 1-min load |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['wall_s']} | {r['sum_recording_s']} | {r['same_as_jobs1']} | {r['load_avg']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
