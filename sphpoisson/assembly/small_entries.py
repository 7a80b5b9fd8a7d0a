"""The preconditioner's copy of CSR rows without their small entries (``solver.pc_drop``).

No PETSc here: :func:`sphpoisson.solver.column_scales` and
:func:`sphpoisson.solver.filtered_from_upper` are the parts that exchange values between ranks.
"""

import numpy as np


def drop_small_entries(indptr, indices, data, row0, tol, engine="compiled", block=1 << 18, scales=None, lumps=None):
    """A copy of CSR rows without their off-diagonal entries ``|a_ij| < tol |a_ii|``.

    The rows are this rank's (global columns, row ``i``'s diagonal in column ``row0 + i``).  The
    entries dropped from a row are added to its diagonal, so every row sum stays (and with it a
    constant null space); a row without a diagonal entry is copied whole.  This is the matrix a
    preconditioner may be built from in place of the operator itself (``solver.pc_drop``): fewer
    entries make the AMG setup and every V-cycle cheaper, at a few more Krylov iterations.

    The test uses each row's own diagonal, so the copy of a symmetric matrix is not symmetric in
    general; given ``scales`` (:func:`~sphpoisson.solver.column_scales`), it is ``|a_ij| < tol sqrt(|a_ii| |a_jj|)``
    instead, the same for ``a_ij`` and ``a_ji``: the copy of a symmetric matrix is symmetric, and
    of a diagonally dominant one diagonally dominant (lumping keeps it so), which CG needs of its
    preconditioner.  ``lumps`` (with ``scales``): ``(col_lump, off_lump)``, float64 arrays of the
    lengths of ``scales``' first two, to which each dropped ``a_ij`` is also added at its column
    ``j`` (rows of an upper triangle, whose mirrored entries go too: :func:`~sphpoisson.solver.filtered_from_upper`).
    ``engine``: ``"compiled"`` (one C pass, int32 columns) or ``"numpy"`` (the reference, by
    blocks of ``block`` rows).  Returns ``(indptr, indices, data)``.
    """
    indices = np.asarray(indices)
    scale, off_cols, off_scale = scales if scales is not None else (None, None, None)
    if engine == "compiled" and indices.dtype == np.int32:
        from ..compiled import drop_small
        return drop_small(indptr, indices, data, row0, tol, scale, off_cols, off_scale, lumps=lumps)
    indptr = np.asarray(indptr, dtype=np.int64)
    data = np.asarray(data, dtype=np.float64)
    m = len(indptr) - 1
    counts = np.empty(m, dtype=np.int64)
    parts_j, parts_v = [], []
    for lo in range(0, m, block):
        hi = min(lo + block, m)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        row = np.repeat(np.arange(lo, hi), np.diff(indptr[lo:hi + 1]))
        cols, vals = indices[p0:p1], data[p0:p1]
        on_diag = cols == row + row0
        diag = np.zeros(hi - lo)
        has_diag = np.zeros(hi - lo, dtype=bool)
        diag[row[on_diag] - lo] = vals[on_diag]
        has_diag[row[on_diag] - lo] = True
        limit = tol * np.abs(diag[row - lo])
        if scale is not None:
            limit = tol * np.sqrt(np.abs(diag[row - lo]) * _column_values(cols, row0, scale, off_cols, off_scale))
        drop = ~on_diag & has_diag[row - lo] & (np.abs(vals) < limit)
        if lumps is not None:
            _add_at_columns(lumps, cols[drop], vals[drop], row0, off_cols)
        lumped = np.bincount(row[drop] - lo, weights=vals[drop], minlength=hi - lo)
        keep = ~drop
        kept_vals = vals[keep]
        kept_vals[on_diag[keep]] += lumped[row[keep & on_diag] - lo]
        parts_j.append(cols[keep])
        parts_v.append(kept_vals)
        counts[lo:hi] = np.bincount(row[keep] - lo, minlength=hi - lo)
    out_ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(counts, out=out_ptr[1:])
    cat = (lambda parts, dtype: np.concatenate(parts) if parts else np.zeros(0, dtype=dtype))
    return out_ptr, cat(parts_j, indices.dtype), cat(parts_v, np.float64)


def _add_at_columns(lumps, cols, vals, row0, off_cols):
    """``lumps[0][j - row0] += v`` for this rank's columns ``j``, ``lumps[1]`` at ``j``'s place in
    the sorted ``off_cols`` for the others (repeated columns summed)."""
    cols = np.asarray(cols, dtype=np.int64)
    local, off_lump = lumps
    mine = (cols >= row0) & (cols < row0 + len(local))
    np.add.at(local, cols[mine] - row0, vals[mine])
    if not mine.all():
        np.add.at(off_lump, np.searchsorted(off_cols, cols[~mine]), vals[~mine])


def _column_values(cols, row0, local, off_cols, off_values):
    """``local[j - row0]`` for the columns ``j`` of this rank, the value at ``j``'s place in the
    sorted ``off_cols`` for the others, 0 for a column in neither."""
    cols = np.asarray(cols, dtype=np.int64)
    out = np.zeros(len(cols))
    mine = (cols >= row0) & (cols < row0 + len(local))
    out[mine] = np.asarray(local)[cols[mine] - row0]
    if len(off_cols):
        at = np.minimum(np.searchsorted(off_cols, cols[~mine]), len(off_cols) - 1)
        found = np.asarray(off_cols)[at] == cols[~mine]
        out[np.flatnonzero(~mine)[found]] = np.asarray(off_values)[at[found]]
    return out


def row_diagonal(indptr, indices, data, row0, engine="compiled", block=1 << 18):
    """``|a_ii|`` of this rank's CSR rows (global columns, row ``i``'s diagonal in column
    ``row0 + i``; 0 for a row without one): the ``diagonal`` of :func:`~sphpoisson.solver.column_scales`.
    ``engine`` as in :func:`drop_small_entries`."""
    indices = np.asarray(indices)
    if engine == "compiled" and indices.dtype == np.int32:
        from ..compiled import abs_diagonal
        return abs_diagonal(indptr, indices, data, row0)
    indptr = np.asarray(indptr, dtype=np.int64)
    m = len(indptr) - 1
    diag = np.zeros(m)
    for lo in range(0, m, block):
        hi = min(lo + block, m)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        row = np.repeat(np.arange(lo, hi), np.diff(indptr[lo:hi + 1]))
        on_diag = indices[p0:p1] == row + row0
        diag[row[on_diag]] = np.abs(np.asarray(data[p0:p1])[on_diag])
    return diag
