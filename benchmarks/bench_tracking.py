"""Tracking + fusion cost per frame on preloaded real frames (no decoding), with its breakdown, optionally
side by side with another checkout of the project (an earlier commit) in the same run.

Each measurement runs in its own process (fresh volume, warm-up frames untimed); with ``--baseline`` the
baseline checkout and this one alternate ``--reps`` times, so both see the same machine load.

    /work/venv/bin/python benchmarks/bench_tracking.py                            # kitchen 100 frames, fr1_rpy 40
    git worktree add /tmp/base <commit> && (cd /tmp/base && python setup.py build_ext --inplace)
    /work/venv/bin/python benchmarks/bench_tracking.py --baseline /tmp/base --reps 3

Columns: FPS over the timed frames, ms per frame, RO kernel ms per frame (``ro_fitness`` / ``ro_step`` /
``ro_loop`` calls: fitness, update, and the C++ loop), RO iterations per frame, G point lookups/s inside those calls, the rest of the RO phase
(Python glue, quality probe), the dense refinement after RO (``refine``: wall ms, ``cpu``: its thread CPU ms,
``acc.``: share of frames whose refined pose was accepted) and everything else (integration,
start poses, keyframes). ``--config LABEL=YAML`` adds rows of this checkout run with another config (e.g. the
refinement off: ``tracking: {refine: false}``), alternating with the others in every repetition.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
DEFAULT = (("7scenes_redkitchen_0000-0199", 100), ("tum_fr1_rpy_first40", 40))

_CHILD = r"""
import json, sys, time
import numpy as np
from pathlib import Path
from profusion_live import ops
import profusion_live.tracking.ro as ro
from profusion_live.config import load_config
from profusion_live.datasets import open_dataset
from profusion_live.pipeline.reconstruct import Reconstruction
seq, n, warm = sys.argv[1], int(sys.argv[2]), 3
ds = open_dataset(Path(sys.argv[3]), max_frames=n)
frames = list(ds.iter_frames())
acc = {"t": 0.0, "n": 0, "lk": 0}
def wrap(fn):
    def w(*a, **k):
        t0 = time.perf_counter(); r = fn(*a, **k)
        acc["t"] += time.perf_counter() - t0; acc["n"] += 1; acc["lk"] += int(a[0].shape[0]) * int(a[1].shape[0])
        return r
    return w
for name in ("ro_fitness", "ro_step"):
    if hasattr(ro.ops, name):
        setattr(ro.ops, name, wrap(getattr(ops, name)))
if hasattr(ops, "ro_loop"):  # the C++ loop after the first sweep: its iterations and lookups
    _loop = ops.ro_loop
    def loop(*a, **k):
        t0 = time.perf_counter(); r = _loop(*a, **k)
        acc["t"] += time.perf_counter() - t0; acc["n"] += r.iterations - 1; acc["lk"] += r.lookups
        return r
    ro.ops.ro_loop = loop
rec = Reconstruction(load_config(sys.argv[4] if len(sys.argv) > 4 else None), ds.layout)
rec.run(iter(frames[:warm]), progress=False)
acc.update(t=0.0, n=0, lk=0)
t0 = time.perf_counter()
rec.run(iter(frames[warm:]), progress=False)
el = time.perf_counter() - t0
m = len(frames) - warm
ro_ms = float(np.mean([r.ms.get("ro", 0.0) for r in rec.results[warm:]]))
refine_ms = float(np.mean([r.ms.get("refine", 0.0) for r in rec.results[warm:]]))
refine_cpu = float(np.mean([r.ms.get("refine_cpu", 0.0) for r in rec.results[warm:]]))
acc_ok = [r.stats.get("refine") for r in rec.results[warm:] if r.stats.get("refine")]
print(json.dumps({"fps": m / el, "frame_ms": el / m * 1e3, "kernel_ms": acc["t"] / m * 1e3, "calls": acc["n"] / m,
                  "gls": acc["lk"] / max(acc["t"], 1e-9) / 1e9, "ro_glue_ms": ro_ms - acc["t"] / m * 1e3,
                  "other_ms": el / m * 1e3 - ro_ms - refine_ms, "refine_ms": refine_ms, "refine_cpu_ms": refine_cpu,
                  "refine_accepted": sum(x == "ok" for x in acc_ok) / max(1, len(acc_ok)),
                  "backend": ops.backend()}))
"""


def measure(tree: Path | None, seq: str, n: int, config: Path | None = None) -> dict:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    cmd = [sys.executable, "-c", _CHILD, seq, str(n), str(DATA / seq)] + ([str(config.resolve())] if config else [])
    out = subprocess.run(cmd, env=env, capture_output=True,
                         text=True, timeout=900, cwd=str(tree or ROOT))
    if out.returncode != 0:
        raise SystemExit(f"measurement failed ({tree or 'this checkout'}, {seq}):\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seq", action="append", help="NAME[:FRAMES] under ../shared/data (repeatable)")
    ap.add_argument("--baseline", type=Path, help="another checkout of the project with its _C built in place")
    ap.add_argument("--config", action="append", default=[], metavar="LABEL=YAML",
                    help="also measure this checkout with a config file (repeatable), e.g. ro_only=norefine.yaml")
    ap.add_argument("--reps", type=int, default=2, help="measurements per checkout and sequence")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    a = ap.parse_args()
    seqs = [(s.split(":")[0], int(s.split(":")[1]) if ":" in s else 40) for s in a.seq] if a.seq else list(DEFAULT)
    trees = ([("baseline", a.baseline.resolve(), None)] if a.baseline else []) + [("this", None, None)]
    for spec in a.config:
        label, _, path = spec.partition("=")
        trees.append((label, None, Path(path)))
    rows = []
    hdr = (f"{'sequence':30s} {'checkout':9s} {'FPS':>6s} {'ms/frame':>8s} {'kernel':>7s} {'calls':>6s} "
           f"{'G/s':>5s} {'RO glue':>7s} {'refine':>6s} {'cpu':>5s} {'acc.':>5s} {'other':>6s}")
    print(hdr)
    print("-" * len(hdr))
    for seq, n in seqs:
        if not (DATA / seq).is_dir():
            print(f"skipping {seq}: {DATA / seq} not found", file=sys.stderr)
            continue
        for rep in range(a.reps):
            for label, tree, config in trees:
                r = {"sequence": seq, "frames": n, "checkout": label, "rep": rep, **measure(tree, seq, n, config)}
                rows.append(r)
                print(f"{seq:30s} {label:9s} {r['fps']:6.1f} {r['frame_ms']:8.1f} {r['kernel_ms']:7.1f} "
                      f"{r['calls']:6.1f} {r['gls']:5.2f} {r['ro_glue_ms']:7.1f} {r['refine_ms']:6.2f} {r['refine_cpu_ms']:5.2f} "
                      f"{r['refine_accepted']:5.2f} {r['other_ms']:6.1f}",
                      flush=True)
        if a.baseline:
            import statistics as st
            fb = st.median(r["frame_ms"] for r in rows if r["sequence"] == seq and r["checkout"] == "baseline")
            ft = st.median(r["frame_ms"] for r in rows if r["sequence"] == seq and r["checkout"] == "this")
            print(f"{seq}: this checkout {fb / ft:.2f}x the baseline's speed (median ms/frame {ft:.1f} vs {fb:.1f})")
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
