"""The compiled parts of sphpoisson: the assembly's pair loops (sphpoisson/_pairloops.c) and the
Fatehi-Manzari and GMLS forms' (sphpoisson/_fmloops.c, sphpoisson/_gmlsloops.c), which share sphpoisson/_buffers.h.

Everything else is declared in pyproject.toml; setuptools needs this file only for the
extensions, which use Python.h alone (Debian's python3-dev) and no numpy headers.
"""

from setuptools import Extension, setup

_FLAGS = ["-O3", "-std=c99", "-Wall", "-Wno-unused-parameter", "-fopenmp-simd"]

setup(ext_modules=[Extension(f"sphpoisson.{name}", [f"sphpoisson/{name}.c"], depends=["sphpoisson/_buffers.h"],
                             extra_compile_args=_FLAGS)
                   for name in ("_pairloops", "_fmloops", "_gmlsloops")])
