"""The memory helpers of :mod:`sphpoisson.resources`."""

import os
import sys

import numpy as np
import pytest

import sph_helpers  # noqa: F401  (initialises petsc4py: PETSc loaded, as in every run)
from sphpoisson import resources


def _resident_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim and /proc")
def test_release_freed_memory_returns_a_freed_arrays_pages():
    """A freed 200 MB array leaves the resident set once :func:`release_freed_memory` has run,
    whatever glibc does by itself (with Debian's PETSc loaded it keeps every freed heap page)."""
    from petsc4py import PETSc  # noqa: F401
    big = np.ones(25_000_000)
    above = np.ones(1000)          # allocated after it, above it in the heap: no top to cut off
    with_array = _resident_mib()
    del big
    resources.release_freed_memory()
    assert _resident_mib() < with_array - 150
    del above
