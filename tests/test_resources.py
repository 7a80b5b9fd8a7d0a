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


def _mapping_of(address):
    """The line of /proc/self/maps whose range holds ``address``."""
    with open("/proc/self/maps") as f:
        for line in f:
            lo, hi = (int(v, 16) for v in line.split()[0].split("-"))
            if lo <= address < hi:
                return line
    raise AssertionError(f"no mapping holds {address:#x}")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/self/maps")
@pytest.mark.parametrize("shape, dtype", [((1000,), np.float64), ((300, 3), np.float64), ((7,), np.int32),
                                          ((0,), np.float64)])
def test_outside_heap_copies_an_array_into_a_mapping_of_its_own(shape, dtype):
    """The copy holds the same values, shape and dtype, is writable, and lives in an anonymous
    mapping apart from the heap (while PETSc is loaded glibc serves even large arrays from the
    heap: the copy beside it must not be)."""
    from petsc4py import PETSc  # noqa: F401
    a = (np.arange(int(np.prod(shape))) * 3 + 1).astype(dtype).reshape(shape)
    b = resources.outside_heap(a)
    assert b.shape == a.shape and b.dtype == a.dtype
    np.testing.assert_array_equal(b, a)
    if a.size == 0:
        return
    assert "[heap]" in _mapping_of(np.ones(1_000_000).ctypes.data)        # the heap, for comparison
    where = _mapping_of(b.ctypes.data)
    assert "[heap]" not in where and len(where.split()) == 5              # anonymous: no path
    b[...] = 0
    assert not np.any(b) and np.all(a == (np.arange(a.size) * 3 + 1).astype(dtype).reshape(shape))
