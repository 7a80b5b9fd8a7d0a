"""The CSR rows the assembly produces: the counting-sort CSR of COO triplets, the arrays filled
chunk by chunk, and :class:`Rows`, the result."""

from dataclasses import dataclass

import numpy as np

from ..neighbours import index_type

try:        # scipy's C kernels for the counting sorts (private module: guarded, numpy fallback)
    from scipy.sparse._sparsetools import coo_tocsr as _coo_tocsr, csr_tocsc as _csr_tocsc
except ImportError:      # pragma: no cover - other scipy layouts
    _coo_tocsr = _csr_tocsc = None


def sorted_csr(m, rows, cols, vals, n_cols, indices=None, data=None):
    """CSR ``(indptr, indices, data)`` of COO triplets (no duplicates), columns sorted per row.

    ``0 <= rows < m``, ``0 <= cols < n_cols``.  Two stable O(nnz) counting sorts (by column, then
    by row), so the cost is linear.  ``indices``/``data`` may be given (contiguous arrays of
    length nnz) to receive the result; ``indptr`` is int64.
    """
    nnz = len(vals)
    itype = index_type(max(m, n_cols, nnz) + 1)
    if _coo_tocsr is None or nnz >= 2**31 - 1 or (indices is not None and indices.dtype != itype):
        order = np.lexsort((cols, rows))               # pragma: no cover - fallback
        indptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=m), out=indptr[1:])
        if indices is None:
            return indptr, cols[order], vals[order]
        indices[:] = cols[order]
        data[:] = vals[order]
        return indptr, indices, data
    rows = rows.astype(itype, copy=False)
    cols = cols.astype(itype, copy=False)
    vals = np.asarray(vals, dtype=np.float64)
    by_col_ptr = np.empty(n_cols + 1, dtype=itype)
    by_col_row = np.empty(nnz, dtype=itype)
    by_col_val = np.empty(nnz, dtype=np.float64)
    _coo_tocsr(n_cols, m, nnz, cols, rows, vals, by_col_ptr, by_col_row, by_col_val)
    indptr = np.empty(m + 1, dtype=itype)
    indices = np.empty(nnz, dtype=itype) if indices is None else indices
    data = np.empty(nnz, dtype=np.float64) if data is None else data
    _csr_tocsc(n_cols, m, by_col_ptr, by_col_row, by_col_val, indptr, indices, data)
    return indptr.astype(np.int64), indices, data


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

    @property
    def nnz(self):
        """The entries of these rows; of an upper triangle, twice its entries less the diagonal, which
        summed over the ranks is the whole matrix's count (a rank's rows alone may hold more or
        fewer of the mirrored entries' partners)."""
        stored = int(self.indptr[-1])
        return 2 * stored - (len(self.indptr) - 1) if self.upper else stored


class CsrOutput:
    """The CSR arrays of the rows, filled chunk by chunk without a final concatenation.

    The entry arrays are reserved (``np.empty``: pages are only touched once written) for the
    rows left at the density seen so far, with a margin, and grow by a copy in the rare case
    that this is too little; :meth:`finish` trims them to the entries written (a ``realloc``
    that shrinks in place).
    """

    def __init__(self, m, col_type):
        self.indptr = np.zeros(m + 1, dtype=np.int64)
        self.nnz = 0
        self.indices = np.empty(0, dtype=col_type)     # the type sorted_csr writes (int32)
        self.data = np.empty(0)

    def _reserve(self, need, rows_done):
        if need <= len(self.data):
            return
        rows = len(self.indptr) - 1
        per_row = need / max(rows_done, 1)
        size = max(need, int(per_row * rows * 1.05) + 4096, int(len(self.data) * 1.25))
        for name in ("indices", "data"):
            old = getattr(self, name)
            new = np.empty(size, dtype=old.dtype)
            new[:self.nnz] = old[:self.nnz]
            setattr(self, name, new)
            del old

    def reserve(self, row0, rows, k):
        """Views of the next ``k`` entries (columns, values) for ``rows`` rows from ``row0``."""
        self._reserve(self.nnz + k, row0 + rows)
        return self.indices[self.nnz:self.nnz + k], self.data[self.nnz:self.nnz + k]

    def commit(self, row0, ptr):
        """Record the row pointers of the rows just written (``ptr`` from 0)."""
        rows = len(ptr) - 1
        self.indptr[row0 + 1:row0 + rows + 1] = ptr[1:] + self.nnz
        self.nnz += int(ptr[-1])

    def finish(self):
        for name in ("indices", "data"):
            a = getattr(self, name)
            if len(a) != self.nnz:
                try:
                    a.resize(self.nnz, refcheck=False)     # shrinking: no copy, no zero fill
                except ValueError:                         # pragma: no cover - a view exists
                    setattr(self, name, a[:self.nnz].copy())
        indptr = self.indptr.astype(index_type(self.nnz + 1))
        return indptr, self.indices, self.data


def bincount_into(target, index, weights=None):
    """``target[index] += weights`` (``+= 1`` without weights) for ``0 <= index < len(target)``."""
    if len(index):
        add = np.bincount(index, weights=weights)
        target[:len(add)] += add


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
