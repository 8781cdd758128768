#!/usr/bin/env bash
# The one prepared GPU check of the CUDA backend (issue 13). Run it once on a machine with a CUDA build of
# torch and nvcc but no internet, from anywhere:
#
#     bash benchmarks/device_check.sh            # logs and JSON under $OUT (default /tmp/profusion_device_check)
#
# 1. builds profusion_live._C as a CUDAExtension through pip (--no-deps --no-build-isolation --no-index: nothing
#    is fetched) into a private folder; small pure-Python wheels the package still needs can be put in .whl/;
# 2. checks the package imports with open3d, foxglove-sdk and evo absent (blocked if installed);
# 3. runs the device tests (CUDA op vs CPU op, opcheck on every op, CPU vs GPU end-to-end ATE) and the
#    compile checks;
# 4. runs benchmarks/bench_gpu.py (per-op times, RO G lookups/s, frames/s of the whole loop with and without the
#    network) and prints its summary table.
# Budget: <= 8 minutes including the build (each step has its own timeout).
# PROFUSION_CUDA=0 bash benchmarks/device_check.sh is a dry run of the same steps on a machine without a GPU
# (CppExtension build, the device tests skip, the benchmark measures the CPU).
set -uo pipefail
REPO=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
OUT=${OUT:-/tmp/profusion_device_check}
PY=${PYTHON:-python3}
WORK=$(mktemp -d /tmp/pf_device.XXXXXX)
SITE=$WORK/site
mkdir -p "$OUT" "$SITE"
exec > >(tee "$OUT/device_check.log") 2>&1
t0=$SECONDS
rc=0
step() { echo; echo "== $* ($((SECONDS - t0)) s)"; }

step "machine"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || echo "nvidia-smi failed"
command -v nvcc >/dev/null && nvcc --version | tail -n 2
"$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda, 'gpu',
torch.cuda.get_device_name(0) if torch.cuda.is_available() else None)" || { echo "torch missing"; exit 1; }

step "build (pip wheel, CUDAExtension)"
export PROFUSION_CUDA=${PROFUSION_CUDA:-1} MAX_JOBS=${MAX_JOBS:-$(nproc)}
REQUIRE=--require-cuda
[ "$PROFUSION_CUDA" = 0 ] && REQUIRE= && echo "PROFUSION_CUDA=0: dry run without CUDA"
if [ -d "$REPO/.whl" ] && ls "$REPO"/.whl/*.whl >/dev/null 2>&1; then
    "$PY" -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$REPO"/.whl/*.whl || rc=1
fi
if ! (cd "$REPO" && timeout 360 "$PY" -m pip wheel -q --no-deps --no-build-isolation --no-index -w "$WORK/wheel" .); then
    echo "BUILD FAILED"; exit 1
fi
"$PY" -m pip install -q --no-index --no-deps --no-compile --target "$SITE" "$WORK"/wheel/profusion_live-*.whl || exit 1
export PYTHONPATH=$SITE${PYTHONPATH:+:$PYTHONPATH}
export PROFUSION_CALIB_DIR=${PROFUSION_CALIB_DIR:-$REPO/calib}  # the camera profiles are not package data
echo "built and installed in $((SECONDS - t0)) s"

step "import without open3d / foxglove-sdk / evo"
cd "$WORK"  # never the checkout: the installed package (with the CUDA _C) must be the one imported
"$PY" - <<'EOF' || exit 1
import importlib.abc, importlib.util, sys
ABSENT = ("open3d", "foxglove", "evo")
print("installed here:", {m: importlib.util.find_spec(m) is not None for m in ABSENT})
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ABSENT:
            raise ImportError(f"{name} blocked by device_check.sh")
sys.meta_path.insert(0, Block())
import profusion_live.cli.main, profusion_live.pipeline.reconstruct, profusion_live.tracking.regressor  # noqa
from profusion_live import ops
print(profusion_live.__file__, "| cuda_built:", ops.cuda_built(), "| backend:", ops.backend())
import os
assert ops.cuda_built() or os.environ["PROFUSION_CUDA"] == "0", "the installed _C has no CUDA kernels"
EOF

step "device tests"
[ "$PROFUSION_CUDA" = 0 ] || export PROFUSION_REQUIRE_CUDA=1  # the CUDA tests fail instead of skipping
timeout 240 "$PY" -m pytest -q -p no:cacheprovider -rs "$REPO/tests/test_ops_device.py" "$REPO/tests/test_cuda_sources.py" \
    "$REPO/tests/test_ops.py" || rc=1

step "benchmark"
timeout 240 "$PY" "$REPO/benchmarks/bench_gpu.py" $REQUIRE --frames 200 --json "$OUT/bench_gpu.json" || rc=1

step "done, exit $rc"
exit $rc
