"""The CUDA kernels share the CPU kernel bodies (*_impl.h) and stay free of torch headers.

No GPU here: the .cu files are compile-checked with nvcc when it is installed (skipped otherwise).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

KERNELS = Path(__file__).resolve().parents[1] / "kernels"
CU_FILES = sorted(KERNELS.glob("*/*.cu"))


def _nvcc() -> str | None:
    return shutil.which("nvcc") or next((p for p in ("/usr/local/cuda/bin/nvcc",) if os.path.exists(p)), None)


def _includes(path: Path, seen: set[Path] | None = None) -> set[Path]:
    seen = set() if seen is None else seen
    for inc in re.findall(r'#include\s+"([^"]+)"', path.read_text()):
        p = KERNELS / inc
        if p.is_file() and p not in seen:
            seen.add(p)
            _includes(p, seen)
    return seen


def test_cuda_sources_exist_and_reuse_the_cpu_kernel_bodies():
    names = {p.name for p in CU_FILES}
    assert {"ro_fitness_cuda.cu", "integrate_cuda.cu"} <= names
    for cu in CU_FILES:
        incs = _includes(cu)
        assert any(p.name.endswith("_impl.h") for p in incs), f"{cu.name} does not use a shared *_impl.h body"
        for f in [cu, *incs]:
            assert not re.search(r"#include\s+[<\"](torch|ATen|c10)/", f.read_text()), f"{f.name} includes torch headers"


@pytest.mark.parametrize("cu", CU_FILES, ids=lambda p: p.name)
def test_cuda_sources_compile_with_nvcc(cu, tmp_path):
    nvcc = _nvcc()
    if nvcc is None:
        pytest.skip("nvcc not installed: the CUDA kernels cannot be compile-checked here")
    r = subprocess.run([nvcc, "-std=c++17", "--extended-lambda", f"-I{KERNELS}", "-c", str(cu), "-o",
                        str(tmp_path / "k.o"), "-gencode", "arch=compute_80,code=sm_80"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
