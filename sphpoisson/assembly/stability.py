"""Stability measures of the assembled rows: how far the matrix is from an M-matrix.

The rows are those of ``A = -V L`` (:mod:`sphpoisson.assembly`): a stable discretisation of
``-lap`` has a positive diagonal, non-positive off-diagonal entries and, with its boundary
columns moved to the right-hand side, rows whose diagonal is at least the sum of the magnitudes
of their off-diagonal entries (weak diagonal dominance).  Such an M-matrix has a positive inverse
and obeys a discrete maximum principle, whatever the particle disorder; MCG and MEA with a kernel
whose derivative does not change sign are M-matrices by construction.  Corrected forms trade the
sign pattern for consistency: a few broken rows are harmless, but a form whose diagonals turn
negative on a share of the rows has lost the sign of the operator there, and its solution can be
dominated by spurious modes (Fatehi & Manzari 2011 compare the corrected forms' robustness; see
docs/guide/robustness.md).

For row ``i`` with diagonal ``d_i``, off-diagonal magnitude sum ``q_i = sum_j |a_ij|`` and
wrong-signed sum ``p_i = sum_j max(a_ij, 0)``:

* ``sign_pattern``: rows with ``p_i > 0``, and the worst ``p_i / q_i`` (the share of the row's
  off-diagonal weight with the wrong sign);
* ``dominance``: rows with ``q_i > d_i`` (beyond rounding), and the worst ratio ``d_i / q_i``
  (1 on an interior row of a consistent M-matrix, above 1 next to a Dirichlet wall);
* ``diagonal``: rows with ``d_i <= 0`` (``nonpositive``) and with ``0 < d_i <= 10^-3 q_i``
  (``tiny``).
"""

import numpy as np

#: A diagonal at most this fraction of its row's off-diagonal magnitude counts as tiny.
TINY_DIAGONAL = 1e-3
#: Relative slack of the dominance test: rows of an exactly zero row sum are dominant.
DOMINANCE_ROUNDING = 1e-10


def _row_sums(indptr, indices, data, row0, mirror=False, block=1 << 18):
    """``(d, q, p)`` of CSR rows with global columns: the diagonal and the off-diagonal magnitude
    and wrong-signed sums.  ``mirror``: the rows are an upper triangle, and each off-diagonal
    entry also counts in its column's row where that row is one of these.  One C pass for int32
    columns; else numpy blocked over rows (the per-entry temporaries stay a block's size)."""
    indptr = np.asarray(indptr, dtype=np.int64)
    indices, data = np.asarray(indices), np.asarray(data)
    if indices.dtype == np.int32:
        from ..compiled import sign_sums
        return sign_sums(indptr, indices, data, row0, mirror)
    m = len(indptr) - 1
    d, q, p = np.zeros(m), np.zeros(m), np.zeros(m)
    for lo in range(0, m, block):
        hi = min(lo + block, m)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        row = np.repeat(np.arange(lo, hi), np.diff(indptr[lo:hi + 1]))
        col, a = indices[p0:p1].astype(np.int64) - row0, data[p0:p1]
        on_diag = col == row
        d[row[on_diag]] = a[on_diag]
        off = ~on_diag
        parts = [(row[off], off)]
        if mirror:
            local = off & (col >= 0) & (col < m)
            parts.append((col[local], local))
        for target, keep in parts:
            q += np.bincount(target, np.abs(a[keep]), minlength=m)
            p += np.bincount(target, np.maximum(a[keep], 0.0), minlength=m)
    return d, q, p


def _remote_entries(indptr, indices, data, row0, block=1 << 22):
    """The entries of an upper triangle's rows whose columns lie beyond this rank's rows, as
    ``(column, |a|, max(a, 0))`` rows (float64): the lower-triangle halves of other ranks' rows."""
    indices, data = np.asarray(indices), np.asarray(data)
    end = row0 + len(indptr) - 1
    out = []
    for lo in range(0, len(indices), block):
        col, a = indices[lo:lo + block], data[lo:lo + block]
        far = col >= end
        out.append(np.column_stack([col[far].astype(np.float64), np.abs(a[far]), np.maximum(a[far], 0.0)]))
    return np.concatenate(out) if out else np.empty((0, 3))


def _add_mirrored(comm, entries, row0, m, q, p):
    """Add other ranks' upper-triangle entries ``(column, |a|, max(a, 0))`` to the rows of their
    columns, each sent to the rank that owns the column.  Collective."""
    from ..partition import exchange
    starts = np.array(comm.allgather(row0), dtype=np.int64)
    col = entries[:, 0].astype(np.int64)
    dest = np.searchsorted(starts, col, side="right") - 1
    got = exchange(comm, entries, dest)
    local = got[:, 0].astype(np.int64) - row0
    q += np.bincount(local, got[:, 1], minlength=m)[:m]
    p += np.bincount(local, got[:, 2], minlength=m)[:m]


def row_stability(comm, indptr, indices, data, row0, upper=False):
    """The stability measures of this rank's CSR rows (see the module), reduced over the ranks.

    Collective.  ``upper``: the rows hold only their entries at or above the diagonal of a
    symmetric matrix; each entry then also counts in its column's row.

    Returns
    -------
    dict
        ``{"rows", "sign_pattern": {"rows", "worst"}, "dominance": {"rows_lost", "worst"},
        "diagonal": {"nonpositive", "tiny"}}``: counts over every rank; ``worst`` is None where
        no row has an off-diagonal entry.
    """
    from mpi4py import MPI
    m = len(indptr) - 1
    d, q, p = _row_sums(indptr, indices, data, row0, mirror=upper)
    if upper:
        _add_mirrored(comm, _remote_entries(indptr, indices, data, row0), row0, m, q, p)
    has_off = q > 0
    wrong = np.max(p[has_off] / q[has_off]) if has_off.any() else -np.inf
    dominant = np.min(d[has_off] / q[has_off]) if has_off.any() else np.inf
    counts = np.array([m, np.sum(p > 0), np.sum(q > d * (1 + DOMINANCE_ROUNDING)), np.sum(d <= 0),
                       np.sum((d > 0) & (d <= TINY_DIAGONAL * q))], dtype=np.int64)
    comm.Allreduce(MPI.IN_PLACE, counts, op=MPI.SUM)
    wrong, dominant = comm.allreduce(float(wrong), op=MPI.MAX), comm.allreduce(float(dominant), op=MPI.MIN)
    rows, sign_rows, lost, nonpositive, tiny = (int(c) for c in counts)
    return {"rows": rows,
            "sign_pattern": {"rows": sign_rows, "worst": wrong if np.isfinite(wrong) else None},
            "dominance": {"rows_lost": lost, "worst": dominant if np.isfinite(dominant) else None},
            "diagonal": {"nonpositive": nonpositive, "tiny": tiny}}
