"""The one compiled part of sphpoisson: the assembly's pair loops (sphpoisson/_pairloops.c).

Everything else is declared in pyproject.toml; setuptools needs this file only for the
extension, which uses Python.h alone (Debian's python3-dev) and no numpy headers.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("sphpoisson._pairloops", ["sphpoisson/_pairloops.c"],
                             extra_compile_args=["-O3", "-std=c99", "-Wall", "-Wno-unused-parameter"])])
