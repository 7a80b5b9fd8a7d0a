"""Assembly of this rank's Poisson rows in CSR form, vectorised over neighbour pairs.

Row i (an interior particle) of ``lap(u) = f`` with a pair-weight Laplacian
``L u_i = sum_j w_ij (u_j - u_i)`` is scaled by ``-V_i`` so that the matrix is symmetric positive
definite for MCG/MEA (``V_i w_ij = V_j w_ji``):

    A_ii = V_i sum_j w_ij            (all neighbours, boundary ones included)
    A_ij = -V_i w_ij                 (interior neighbours j)
    b_i  = -V_i f_i + V_i sum_{j boundary} w_ij u_j     (known boundary values to the right)

Columns are global unknown numbers; the diagonal comes from ``np.bincount`` over pairs.
"""

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from . import laplacian
from .neighbours import DEFAULT_CHUNK, pair_chunks


@dataclass
class Rows:
    """This rank's rows: CSR with global columns, right-hand side and neighbour counts."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    rhs: np.ndarray
    neighbours: np.ndarray
    symmetric: bool

    @property
    def nnz(self):
        return int(self.indptr[-1])


def assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                  chunk=DEFAULT_CHUNK):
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
    m = len(rows)
    radius = kernel.support * h
    row_vol = held.volume[rows]
    rhs = -row_vol * source
    neighbours = np.zeros(m, dtype=np.int32)
    parts = []
    for start, i, j, r in pair_chunks(held.x[rows], rows, held.x, radius, chunk):
        mc = min(chunk, m - start)
        a = row_vol[start + i] * laplacian.weights(sph["laplacian"], kernel, r, h, held.volume[j], sph)
        col = unknown[j]
        inner = col >= 0
        diag = np.bincount(i, weights=a, minlength=mc)
        bnd = ~inner
        rhs[start:start + mc] += np.bincount(i[bnd], weights=a[bnd] * boundary_value[j[bnd]], minlength=mc)
        neighbours[start:start + mc] = np.bincount(i, minlength=mc)
        ii = np.concatenate([i[inner], np.arange(mc, dtype=np.int32)])
        jj = np.concatenate([col[inner], row0 + start + np.arange(mc)])
        vv = np.concatenate([-a[inner], diag])
        del i, j, r, a, col, inner, bnd
        csr = sp.coo_matrix((vv, (ii, jj)), shape=(mc, n_global)).tocsr()
        csr.sort_indices()
        parts.append(csr)
    if parts:
        indptr = np.concatenate([[0]] + [p.indptr[1:] + off for p, off in
                                         zip(parts, np.cumsum([0] + [p.nnz for p in parts[:-1]]))])
        indices = np.concatenate([p.indices for p in parts])
        data = np.concatenate([p.data for p in parts])
    else:
        indptr, indices, data = np.zeros(1, np.int64), np.empty(0, np.int32), np.empty(0)
    return Rows(indptr, indices, data, rhs, neighbours, laplacian.is_symmetric(sph["laplacian"]))
