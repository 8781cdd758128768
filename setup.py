"""Builds only the C++ extension ``profusion_live._C`` (everything else is in pyproject.toml).

Kernels live in ``kernels/<op>/``: ``*_impl.h`` holds each kernel body once (host/device macro),
``*_cpu.cpp`` compiles it for the CPU with OpenMP and run-time selected SIMD (AVX-512 / AVX2 /
scalar via ``__attribute__((target))``, never ``-march=native``), and ``kernels/bindings.cpp``
registers the torch ops. Build with ``pip install --no-build-isolation -e .`` after torch is
installed. Set ``PROFUSION_NO_EXT=1`` to skip the extension (the pure-torch reference is used).
"""
import glob
import os

from setuptools import setup

ext_modules = []
cmdclass = {}
if os.environ.get("PROFUSION_NO_EXT", "0") != "1":
    try:
        from torch.utils.cpp_extension import BuildExtension, CppExtension
    except ImportError:  # pragma: no cover - depends on the build environment
        print("profusion-live: torch not importable at build time; building without profusion_live._C "
              "(install torch first and use `pip install --no-build-isolation .`)")
    else:
        here = os.path.dirname(os.path.abspath(__file__))
        sources = sorted(glob.glob(os.path.join("kernels", "**", "*.cpp"), recursive=True))
        ext_modules.append(
            CppExtension(
                name="profusion_live._C",
                sources=sources,
                include_dirs=[os.path.join(here, "kernels")],
                extra_compile_args=["-O3", "-fopenmp", "-fno-math-errno", "-Wno-unused-function"],
                extra_link_args=["-fopenmp"],
            )
        )
        cmdclass["build_ext"] = BuildExtension.with_options(use_ninja=True)

setup(ext_modules=ext_modules, cmdclass=cmdclass)
