"""The CUDA backend stays compile-checked where no GPU is: the .cu files share the CPU kernel bodies
(*_impl.h), stay free of torch headers and compile with nvcc (for the archs and flags of the CUDA build);
together they link and define every launcher of common/api_cuda.h; bindings_cuda.cpp passes a syntax check
against torch's headers; every op has a CUDA registration (and a no-CUDA stub in CPU builds).
Each nvcc / g++ check is skipped where the tool or the CUDA headers are absent.
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sysconfig
from pathlib import Path

import pytest

KERNELS = Path(__file__).resolve().parents[1] / "kernels"
CU_FILES = sorted(KERNELS.glob("**/*.cu"))
# Flags of setup.py's CUDA build (NVCC_FLAGS) that matter for the compile check.
NVCC_FLAGS = ["-std=c++17", "--extended-lambda", "--fmad=false", "-O3"]
ARCHS = ["-gencode", "arch=compute_80,code=sm_80", "-gencode", "arch=compute_90,code=sm_90"]
# Ops that are host utilities (no tensors to dispatch on) rather than kernels.
HOST_OPS = {"cpu_simd_level", "advise_hugepage", "cuda_built"}


def _nvcc() -> str | None:
    return shutil.which("nvcc") or next((p for p in ("/usr/local/cuda/bin/nvcc",) if os.path.exists(p)), None)


def _cuda_home() -> Path | None:
    nvcc = _nvcc()
    cands = [os.environ.get("CUDA_HOME"), os.environ.get("CUDA_PATH"), "/usr/local/cuda"]
    if nvcc is not None:
        cands.append(str(Path(os.path.realpath(nvcc)).parents[1]))  # nvcc may also be a wrapper script
    for c in cands:
        if c and (Path(c) / "include" / "cuda_runtime_api.h").is_file():
            return Path(c)
    return None


def _includes(path: Path, seen: set[Path] | None = None) -> set[Path]:
    seen = set() if seen is None else seen
    for inc in re.findall(r'#include\s+"([^"]+)"', path.read_text()):
        p = KERNELS / inc
        if p.is_file() and p not in seen:
            seen.add(p)
            _includes(p, seen)
    return seen


def _need_nvcc() -> str:
    nvcc = _nvcc()
    if nvcc is None:
        pytest.skip("nvcc not installed: the CUDA kernels cannot be compile-checked here")
    return nvcc


def test_cuda_sources_exist_and_reuse_the_cpu_kernel_bodies():
    names = {p.name for p in CU_FILES}
    assert {"ro_fitness_cuda.cu", "ro_loop_cuda.cu", "integrate_cuda.cu", "register_cuda.cu"} <= names
    for cu in CU_FILES:
        incs = _includes(cu)
        assert any(p.name.endswith("_impl.h") for p in incs), f"{cu.name} does not use a shared *_impl.h body"
        for f in [cu, *incs]:
            assert not re.search(r"#include\s+[<\"](torch|ATen|c10)/", f.read_text()), f"{f.name} includes torch headers"


def _op_names(text: str, pattern: str) -> set[str]:
    return set(re.findall(pattern, text))


def test_every_op_has_a_cuda_registration_and_a_no_cuda_stub():
    b = (KERNELS / "bindings.cpp").read_text()
    defined = _op_names(b, r'm\.def\("(\w+)\(') - HOST_OPS
    cuda = (KERNELS / "bindings_cuda.cpp").read_text()
    impl = cuda[cuda.index("TORCH_LIBRARY_IMPL(profusion, CUDA"):]
    assert defined == _op_names(impl, r'm\.impl\("(\w+)"'), "ops without a CUDA implementation in bindings_cuda.cpp"
    stub = b[b.index("TORCH_LIBRARY_IMPL(profusion, CUDA"):]
    stub = stub[:stub.index("}")]
    assert defined == _op_names(stub, r'"(\w+)"'), "ops without the no-CUDA stub in bindings.cpp"


@pytest.mark.parametrize("cu", CU_FILES, ids=lambda p: p.name)
def test_cuda_sources_compile_with_nvcc(cu, tmp_path):
    nvcc = _need_nvcc()
    r = subprocess.run([nvcc, *NVCC_FLAGS, f"-I{KERNELS}", "-c", str(cu), "-o", str(tmp_path / "k.o"), *ARCHS],
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-3000:]


LAUNCHER_MAIN = r"""
#include "common/api_cuda.h"
#include "register/register_cuda_api.h"
// References every launcher so that the link fails if one is missing or defined twice.
int main(int argc, char**) {
    if (argc > 1000) {
        pf::RoFitnessArgs a{};
        pf::RoLoopArgs L{};
        pf::IntegrateArgs g{};
        int dim[3] = {8, 8, 8};
        pf::ro_fitness_cuda(a, nullptr, nullptr, nullptr);
        pf::ro_sample_points_cuda(nullptr, 0, 0, 1, 1, 0, 0, 0, 0, 0, 0, nullptr, nullptr, nullptr);
        pf::ro_step_cuda(a, nullptr, nullptr, 1, nullptr, nullptr, nullptr, nullptr);
        pf::ro_loop_cuda(L, nullptr, nullptr);
        pf::integrate_cuda(g, nullptr, nullptr, nullptr, nullptr);
        pf::RegisterParams rp{};
        pf::register_depth_cuda(rp, nullptr, nullptr, nullptr);
        (void)pf::register_scratch_bytes(1, 1, 1, 1);
        return (int)pf::ro_sample_capacity(1, 1, 1, 1) + (int)pf::integrate_scratch_bytes(dim);
    }
    return 0;
}
"""


def test_cuda_objects_link_and_define_every_launcher(tmp_path):
    nvcc = _need_nvcc()
    objs = []
    for cu in CU_FILES:
        o = tmp_path / (cu.stem + ".o")
        r = subprocess.run([nvcc, *NVCC_FLAGS, f"-I{KERNELS}", "-c", str(cu), "-o", str(o),
                            "-gencode", "arch=compute_90,code=sm_90"], capture_output=True, text=True, timeout=300, check=False)
        assert r.returncode == 0, r.stderr[-3000:]
        objs.append(str(o))
    main = tmp_path / "main.cpp"
    main.write_text(LAUNCHER_MAIN)
    r = subprocess.run([nvcc, "-std=c++17", f"-I{KERNELS}", str(main), *objs, "-o", str(tmp_path / "launchers")],
                       capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-3000:]


def _torch_includes() -> list[str]:
    torch = pytest.importorskip("torch")
    inc = Path(torch.__file__).parent / "include"
    if not (inc / "c10" / "cuda" / "CUDAStream.h").is_file():
        pytest.skip("this torch ships no c10/cuda headers")
    return ["-isystem", str(inc), "-isystem", str(inc / "torch" / "csrc" / "api" / "include"),
            "-isystem", sysconfig.get_paths()["include"]]


@pytest.mark.parametrize("src", ["bindings_cuda.cpp", "bindings.cpp"])
def test_cuda_bindings_pass_a_syntax_check(src):
    cxx = shutil.which("g++") or shutil.which("c++")
    home = _cuda_home()
    if cxx is None or home is None:
        pytest.skip("g++ or the CUDA headers (nvcc's include/) are not installed")
    # C10_CUDA_NO_CMAKE_CONFIGURE_FILE: CPU wheels of torch lack c10/cuda/impl/cuda_cmake_macros.h.
    r = subprocess.run([cxx, "-std=c++20", "-fsyntax-only", "-DPF_WITH_CUDA", "-DC10_CUDA_NO_CMAKE_CONFIGURE_FILE",
                        *_torch_includes(), "-isystem", str(home / "include"), f"-I{KERNELS}",
                        str(KERNELS / src)], capture_output=True, text=True, timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-3000:]


def test_every_kernel_fits_its_launch():
    """A kernel launched with more than 32 threads per block declares __launch_bounds__, so that ptxas keeps its
    registers within what the block size allows (an unbounded 1024-thread kernel fails to launch at run time)."""
    for cu in [*CU_FILES, *KERNELS.glob("**/*.cuh")]:
        text = cu.read_text()
        for m in re.finditer(r"__global__\s+void\s+(__launch_bounds__\([^)]*\)\s+)?(\w+)\s*\(", text):
            bounded, name = m.group(1) is not None, m.group(2)
            if bounded:
                continue
            for blk in re.findall(name + r"<<<[^,]+,\s*([^,>]+)", "\n".join(p.read_text() for p in CU_FILES)):
                assert blk.strip() in ("1", "32"), f"{name} is launched with {blk} threads but has no __launch_bounds__"
