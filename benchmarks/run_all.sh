#!/usr/bin/env bash
# Runs every benchmark in sequence and keeps their outputs in out/bench/ (for the README figures).
# Usage: bash benchmarks/run_all.sh [python]   (about 45 min on 2 idle cores, most of it the robustness suite)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv/bin/python}
mkdir -p out/bench
echo "== $(date -u +%FT%TZ) $(nproc) cores, load: $(cut -d' ' -f1-3 /proc/loadavg)" | tee out/bench/machine.txt
$PY benchmarks/bench_kernels.py 2>&1 | tee out/bench/kernels.txt
$PY benchmarks/bench_vs_open3d.py --modes zero mix 2>&1 | grep -v "Open3D WARNING" | tee out/bench/vs_open3d.txt
$PY benchmarks/ate_table.py 2>&1 | tee out/bench/ate_table.md
$PY benchmarks/bench_tracking.py 2>&1 | tee out/bench/tracking.txt
$PY benchmarks/bench_live.py 2>&1 | tee out/bench/live.txt
$PY benchmarks/bench_mcap.py 2>&1 | tee out/bench/mcap.txt
$PY benchmarks/robustness.py --write-results --no-progress 2>&1 | tail -40 | tee out/bench/robustness.txt
