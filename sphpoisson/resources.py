"""The memory a case will need, estimated before any particle exists, against what the ranks have.

The peak of a run is set by the pairs of neighbours (search, assembly, the matrix and the AMG
hierarchy all scale with them), so the estimate is ``N * (BASE + PER_NEIGHBOUR * m)`` with ``m``
the lattice sites inside one support radius (``2R``, ``pi R^2``, ``4/3 pi R^3`` for
``R = support * h/dx``) and ``N`` the unknowns.  The constants are a lower bound of the peak
resident memory per unknown of 2D and 3D runs on 2 ranks (docs/dev/performance.md).  The
finite-difference reference has a stencil of ``2 dim + 1``.  A case is refused only when even
this lower bound exceeds the physical memory of the hosts the ranks run on: it could never
run, and would otherwise die after minutes with a MemoryError naming no key.
"""

import math
import mmap
import os

import numpy as np

from .errors import CaseError

BASE = 200                 # bytes per unknown independent of the neighbours (vectors, ids, output)
PER_NEIGHBOUR = 12         # bytes per unknown and neighbour (pairs, weights, matrix, hierarchy)
PER_RANK = 50 << 20        # the interpreter, numpy, PETSc and MPI of one rank


def release_freed_memory():
    """Hand the pages of freed heap blocks back to the OS (glibc's ``malloc_trim``; elsewhere a no-op).

    Not collective.  Once PETSc is loaded, glibc neither maps large blocks apart nor trims the
    heap by itself: Debian's PETSc links ``libsuperlu_dist``, whose CombBLAS static initialiser
    sets ``M_MMAP_MAX = 0`` and ``M_TRIM_THRESHOLD = -1`` for the whole process, so a freed
    array stays resident until this call.  Every array then comes from the heap, so the pages
    that the particles, halo and search of a run free would be counted again under the matrix;
    ``malloc_trim`` returns every free page, not only the top's.  The chunk-sized temporaries of
    the assembly gain from it: reused heap blocks take no page faults (docs/dev/performance.md).
    """
    global _TRIM
    if _TRIM is None:
        try:
            import ctypes
            _TRIM = ctypes.CDLL("libc.so.6").malloc_trim
            _TRIM.argtypes, _TRIM.restype = [ctypes.c_size_t], ctypes.c_int
        except (OSError, AttributeError):
            _TRIM = False
    if _TRIM:
        _TRIM(0)


_TRIM = None


def outside_heap(a):
    """A copy of the array ``a`` in memory mapped on its own, apart from the heap.  Not collective.

    For arrays that must outlive the KSP setup but are made after the matrix: in the heap they
    split the blocks the stages before freed, and BoomerAMG's setup, which frees and takes blocks
    as it goes (and is never trimmed meanwhile), then grows the heap past them; mapped apart
    they cost only their own size (docs/dev/performance.md).  The mapping is unmapped when the
    last array on it goes.
    """
    a = np.asarray(a)
    if a.nbytes == 0:
        return a.copy()
    mapping = mmap.mmap(-1, a.nbytes, flags=mmap.MAP_PRIVATE)       # anonymous, private
    out = np.frombuffer(mapping, dtype=a.dtype, count=a.size).reshape(a.shape)
    out[...] = a
    return out


def neighbours(dim, radius):
    """Lattice sites within ``radius`` (in lattice spacings) of a site, as a continuous volume."""
    return (2.0 * radius, math.pi * radius ** 2, 4.0 / 3.0 * math.pi * radius ** 3)[dim - 1]


def estimate_bytes(case, ranks=1):
    """A lower bound of the peak memory of a run of ``case`` on ``ranks`` ranks (all ranks together)."""
    n = math.prod(case["particles"]["n"])
    dim = case["domain"]["dim"]
    if case["method"] == "fd":
        m = 2 * dim + 1
    else:
        from . import kernels
        m = neighbours(dim, kernels.get(case["sph"]["kernel"], dim).support * case["sph"]["h_over_dx"])
    return n * (BASE + PER_NEIGHBOUR * m) + ranks * PER_RANK


def host_memory(comm):
    """Physical memory of the hosts the ranks of ``comm`` run on, each host once.  Collective.

    Returns None where ``/proc/meminfo`` cannot be read on some host.
    """
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            total = next(int(ln.split()[1]) * 1024 for ln in fh if ln.startswith("MemTotal:"))
    except (OSError, StopIteration, ValueError):
        total = None
    hosts = dict(comm.allgather((os.uname().nodename, total)))
    return None if None in hosts.values() else sum(hosts.values())


def check_memory(case, available, ranks):
    """Refuse (``CaseError`` naming ``particles.n``) a case that cannot fit in ``available`` bytes.

    Not collective.  ``available`` None (unknown) accepts every case.
    """
    if case["particles"]["file"]:
        return              # the estimate counts a lattice (particles.n); a scene's size is its file's
    need = estimate_bytes(case, ranks)
    if available is not None and need > available:
        n = case["particles"]["n"]
        raise CaseError(f"particles.n: {n} gives {math.prod(n):,} unknowns, which need at least "
                        f"{_size(need)} of memory (estimated from the measured bytes per unknown); the "
                        f"{ranks} rank(s) have {_size(available)} on their host(s)")


def _size(b):
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if b < 1024 or unit == "PiB":
            return f"{b:.1f} {unit}"
        b /= 1024.0

