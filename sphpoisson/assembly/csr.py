"""The CSR rows the assembly produces (:class:`Rows`), their upper triangle, and the checks and
copies of CSR rows that the matrices of :mod:`sphpoisson.solver` need (no PETSc here)."""

from dataclasses import dataclass

import numpy as np


@dataclass
class Rows:
    """This rank's rows: CSR with global columns, right-hand side and neighbour counts."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    rhs: np.ndarray
    neighbours: np.ndarray
    symmetric: bool
    search_seconds: float = 0.0   # of which spent in the neighbour search
    moments: dict = None          # the kernel moments of the rows, when asked (RowMoments.sums)
    moment_seconds: float = 0.0   # of which spent summing them
    upper: bool = False           # only the entries at or above the diagonal (a symmetric matrix)
    boundary_coupling: object = None   # the boundary values' part of rhs as a matrix, when asked

    @property
    def nnz(self):
        """The entries of these rows; of an upper triangle, twice its entries less the diagonal, which
        summed over the ranks is the whole matrix's count (a rank's rows alone may hold more or
        fewer of the mirrored entries' partners)."""
        stored = int(self.indptr[-1])
        return 2 * stored - (len(self.indptr) - 1) if self.upper else stored


def upper_triangle(indptr, indices, data, row0):
    """``(indptr, indices, data)`` of the entries of CSR rows in columns ``>= row0 + i`` of their
    row ``i`` (global columns), with new int64 row pointers: in place (one C pass, the arrays
    shrunk) where ``indices`` (int32) and ``data`` (float64) own their memory, a copy otherwise
    (numpy; the reference engine's rows)."""
    owned = all(isinstance(a, np.ndarray) and a.flags.owndata and a.flags.c_contiguous and a.flags.writeable
                for a in (indices, data))
    if owned and indices.dtype == np.int32 and data.dtype == np.float64:
        from ..compiled import keep_upper
        indptr = np.array(indptr, dtype=np.int64)
        kept = keep_upper(indptr, indices, data, row0)
        try:
            indices.resize(kept, refcheck=False)
            data.resize(kept, refcheck=False)
        except ValueError:        # pragma: no cover - a view of the arrays exists
            pass
        return indptr, indices, data
    indptr = np.asarray(indptr, dtype=np.int64)
    row = np.repeat(np.arange(len(indptr) - 1, dtype=np.int64), np.diff(indptr)) + row0
    upper = np.asarray(indices) >= row
    ptr = np.zeros(len(indptr), dtype=np.int64)
    np.cumsum(np.bincount(row[upper] - row0, minlength=len(indptr) - 1), out=ptr[1:])
    return ptr, np.asarray(indices)[upper], np.asarray(data)[upper]


def rows_are_sorted(indptr, indices, block=1 << 20):
    """True if the column indices increase strictly within every row (CSR).

    One C pass for int32 columns in contiguous arrays; otherwise numpy, by blocks of entries,
    so that the temporaries stay small.
    """
    indices = np.asarray(indices)
    if indices.dtype == np.int32 and indices.flags.c_contiguous:
        from ..compiled import rows_sorted
        return rows_sorted(indptr, indices)
    n = len(indices)
    if n < 2:
        return True
    starts = np.asarray(indptr[1:-1])
    starts = starts[(starts > 0) & (starts < n)]          # a row may start below the last one
    for lo in range(1, n, block):
        hi = min(lo + block, n)
        up = indices[lo:hi] > indices[lo - 1:hi - 1]
        first, last = np.searchsorted(starts, [lo, hi])
        up[starts[first:last] - lo] = True
        if not up.all():
            return False
    return True


def sorted_copy(indptr, indices, data):
    """A copy of the CSR with columns sorted within rows (scipy's canonical format)."""
    import scipy.sparse as sp
    n_cols = int(np.max(indices, initial=0)) + 1
    c = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1, n_cols))
    c.sort_indices()
    return c.indptr, c.indices, c.data
