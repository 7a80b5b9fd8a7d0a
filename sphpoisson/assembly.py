"""Assembly of this rank's Poisson rows in CSR form, vectorised over neighbour pairs.

Row i (an interior particle) of ``lap(u) = f`` with a pair-weight Laplacian
``L u_i = sum_j w_ij (u_j - u_i)`` is scaled by ``-V_i`` so that the matrix is symmetric positive
definite for MCG/MEA (``V_i w_ij = V_j w_ji``):

    A_ii = V_i sum_j w_ij            (all neighbours, boundary ones included)
    A_ij = -V_i w_ij                 (interior neighbours j)
    b_i  = -V_i f_i + V_i sum_{j boundary} w_ij u_j     (known boundary values to the right)

Columns are global unknown numbers; the diagonal comes from ``np.bincount`` over pairs.
"""

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import laplacian
from . import neighbours as neighbour_search
from .neighbours import pair_chunks


def _to_csr(m, i, j, v):
    """CSR of COO triplets without duplicates, by an O(nnz) counting sort on the row.

    Columns stay unsorted within a row: PETSc's CSR preallocation inserts row by row and sorts
    (checked by tests/test_assembly.py), so the O(nnz log) sort of scipy's canonical format is
    skipped.  Falls back to scipy's public conversion if the private kernel is missing.
    """
    itype = np.int32 if max(int(j.max(initial=0)), len(v)) < 2**31 - 1 else np.int64
    try:
        from scipy.sparse._sparsetools import coo_tocsr
    except ImportError:      # pragma: no cover - older/newer scipy layouts
        c = sp.coo_matrix((v, (i, j)), shape=(m, int(j.max(initial=0)) + 1)).tocsr()
        return c.indptr, c.indices, c.data
    indptr = np.empty(m + 1, dtype=itype)
    indices = np.empty(len(v), dtype=itype)
    data = np.empty(len(v), dtype=np.float64)
    coo_tocsr(m, int(j.max(initial=0)) + 1, len(v), i.astype(itype, copy=False),
              j.astype(itype, copy=False), np.asarray(v, dtype=np.float64), indptr, indices, data)
    return indptr, indices, data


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

    @property
    def nnz(self):
        return int(self.indptr[-1])


def assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                  chunk=None):
    """Build the CSR rows of the owned interior particles.  Not collective.

    Parameters
    ----------
    held : Particles
        Every particle this rank holds (owned first, then halo copies).
    unknown : ndarray
        Global unknown number of each held particle, -1 for boundary particles.
    boundary_value : ndarray
        Value carried by each held particle (only read for boundary particles).
    rows : ndarray
        Indices into ``held`` of the owned interior particles, in unknown order (``row0 + k``).
    kernel, h : the kernel and smoothing length
    sph : dict
        The case's ``[sph]`` table (``laplacian``, ``regularization``).
    source : ndarray
        ``f`` at the rows.
    """
    chunk = chunk or neighbour_search.DEFAULT_CHUNK
    m = len(rows)
    radius = kernel.support * h
    row_vol = held.volume[rows]
    rhs = -row_vol * source
    neighbours = np.zeros(m, dtype=np.int32)
    parts = []
    search = time.perf_counter
    t_search = 0.0
    chunks = pair_chunks(held.x[rows], held.x, radius, chunk)
    while True:
        t = search()
        item = next(chunks, None)
        t_search += search() - t
        if item is None:
            break
        start, i, j, r = item
        mc = min(chunk, m - start)
        # Self pairs (r == 0, exactly one per row) are kept: they become the diagonal entries,
        # which saves compressing every pair array once more.
        is_self = r == 0
        a = laplacian.weights(sph["laplacian"], kernel, np.where(is_self, 1.0, r), h, held.volume[j], sph)
        a *= row_vol[start + i]
        a[is_self] = 0.0
        col = unknown[j]
        inner = col >= 0
        diag = np.bincount(i, weights=a, minlength=mc)
        bnd = ~inner
        rhs[start:start + mc] += np.bincount(i[bnd], weights=a[bnd] * boundary_value[j[bnd]], minlength=mc)
        neighbours[start:start + mc] = np.bincount(i, minlength=mc) - 1
        a[is_self] = -diag[i[is_self]]
        parts.append(_to_csr(mc, i[inner], col[inner], np.negative(a[inner])))
        del i, j, r, a, col, inner, bnd, is_self, item
    if parts:
        offsets = np.cumsum([0] + [len(p[1]) for p in parts[:-1]])
        indptr = np.concatenate([[0]] + [p[0][1:] + off for p, off in zip(parts, offsets)])
        indices = np.concatenate([p[1] for p in parts])
        data = np.concatenate([p[2] for p in parts])
    else:
        indptr, indices, data = np.zeros(1, np.int64), np.empty(0, np.int32), np.empty(0)
    return Rows(indptr, indices, data, rhs, neighbours, laplacian.is_symmetric(sph["laplacian"]), t_search)
