"""Builds only the C++/CUDA extension ``profusion_live._C`` (everything else is in pyproject.toml).

Kernels live in ``kernels/<op>/``: ``*_impl.h`` holds each kernel body once (``PF_HOST_DEVICE``), ``*_cpu.cpp``
compiles it for the CPU with OpenMP and run-time selected SIMD (AVX-512 / AVX2 / scalar via
``__attribute__((target))``, never ``-march=native``), ``*_cuda.cu`` for CUDA (torch-free launchers), and
``kernels/bindings.cpp`` (+ ``kernels/bindings_cuda.cpp`` in the CUDA build) registers the torch ops.

Build with ``pip install --no-build-isolation -e .`` after torch is installed. The build switch (the pattern of
PyTorch's extension-cpp example): a ``CUDAExtension`` with the ``.cu`` files when the installed torch has CUDA
(``torch.version.cuda``) and nvcc is found, else a ``CppExtension`` over the ``.cpp`` files as before.
``PROFUSION_CUDA=0|1`` forces it (1 fails loudly where CUDA cannot be built). The CUDA arch list comes from
``TORCH_CUDA_ARCH_LIST``; unset, it defaults to the visible GPU's arch plus PTX (or ``8.0;9.0+PTX`` when no GPU
is visible at build time). Set ``PROFUSION_NO_EXT=1`` to skip the extension (the pure-torch reference is used).
"""
import glob
import os
import shutil

from setuptools import setup

ext_modules = []
cmdclass = {}

CXX_FLAGS = ["-O3", "-fopenmp", "-fno-math-errno", "-Wno-unused-function"]
# --fmad=false: no FMA contraction, so the CUDA kernels compute exactly what the scalar CPU path and the torch
# reference compute (same float32 operation order, see kernels/*/*_impl.h).
NVCC_FLAGS = ["-O3", "--extended-lambda", "--fmad=false", "-lineinfo"]


def _nvcc_found() -> bool:
    from torch.utils.cpp_extension import CUDA_HOME

    return shutil.which("nvcc") is not None or (CUDA_HOME is not None and
                                                os.path.exists(os.path.join(CUDA_HOME, "bin", "nvcc")))


def _want_cuda(torch) -> bool:
    force = os.environ.get("PROFUSION_CUDA", "")
    if force not in ("", "0", "1"):
        raise SystemExit(f"PROFUSION_CUDA must be 0 or 1, got {force!r}")
    have = bool(torch.version.cuda) and _nvcc_found()
    if force == "1" and not have:
        raise SystemExit("PROFUSION_CUDA=1 but CUDA cannot be built here: torch.version.cuda="
                         f"{torch.version.cuda!r}, nvcc found={_nvcc_found()} (install a CUDA build of torch and "
                         "the CUDA toolkit, or set CUDA_HOME)")
    return have if force == "" else force == "1"


def _default_arch_list(torch) -> str:
    try:
        if torch.cuda.is_available():
            major, minor = torch.cuda.get_device_capability(0)
            return f"{major}.{minor}+PTX"
    except (RuntimeError, AssertionError) as e:  # pragma: no cover - driver problems at build time
        print(f"profusion-live: no GPU arch from torch.cuda ({e}); using the default arch list")
    return "8.0;9.0+PTX"


if os.environ.get("PROFUSION_NO_EXT", "0") != "1":
    try:
        import torch
        from torch.utils.cpp_extension import BuildExtension, CppExtension, CUDAExtension
    except ImportError:  # pragma: no cover - depends on the build environment
        print("profusion-live: torch not importable at build time; building without profusion_live._C "
              "(install torch first and use `pip install --no-build-isolation .`)")
    else:
        here = os.path.dirname(os.path.abspath(__file__))
        cpp = sorted(glob.glob(os.path.join("kernels", "**", "*.cpp"), recursive=True))
        cpu_sources = [s for s in cpp if not s.endswith("_cuda.cpp")]
        include_dirs = [os.path.join(here, "kernels")]
        if _want_cuda(torch):
            os.environ.setdefault("TORCH_CUDA_ARCH_LIST", _default_arch_list(torch))
            print(f"profusion-live: building profusion_live._C with CUDA "
                  f"(TORCH_CUDA_ARCH_LIST={os.environ['TORCH_CUDA_ARCH_LIST']})")
            cu = sorted(glob.glob(os.path.join("kernels", "**", "*.cu"), recursive=True))
            ext_modules.append(
                CUDAExtension(
                    name="profusion_live._C",
                    sources=cpp + cu,
                    include_dirs=include_dirs,
                    define_macros=[("PF_WITH_CUDA", "1")],
                    extra_compile_args={"cxx": CXX_FLAGS, "nvcc": NVCC_FLAGS},
                    extra_link_args=["-fopenmp"],
                )
            )
        else:
            ext_modules.append(
                CppExtension(
                    name="profusion_live._C",
                    sources=cpu_sources,
                    include_dirs=include_dirs,
                    extra_compile_args=CXX_FLAGS,
                    extra_link_args=["-fopenmp"],
                )
            )
        cmdclass["build_ext"] = BuildExtension.with_options(use_ninja=True)

setup(ext_modules=ext_modules, cmdclass=cmdclass)
