"""Boundary rows: substitute the links of boundary particles into the assembled Poisson rows.

A boundary particle ``j`` linked to an unknown, ``u_j = s_j u[l_j] + b_j`` (mirror images,
periodic images, Neumann extrapolations; :mod:`sphpoisson.boundary.links`), enters row ``i`` of
``-V_i L u = -V_i f`` as

    A_ii += V_i w_ij,    A_{i, l_j} -= V_i w_ij s_j,    rhs_i += V_i w_ij b_j.

The assembly (:mod:`sphpoisson.assembly`) already treats every boundary particle as a known
value ``b_j``, which gives the diagonal and right-hand side terms; this stage adds the coupling
``-V_i w_ij s_j`` for the linked ones.  Only the rows within the support of a linked particle
(a band along the walls) take part, so the cost is that of the boundary, not of the volume.
The coupling may fall on an existing entry (or on the diagonal, for a particle's own image):
duplicates are summed.
"""

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .. import laplacians
from ..particles import INTERIOR


def linked(held, links):
    """Indices of the held boundary particles whose value depends on an unknown."""
    return np.flatnonzero(links.linked() & (held.kind != INTERIOR))


def add_couplings(indptr, indices, data, n_global, held, links, rows, kernel, h, sph, weights=None):
    """Return ``(indptr, indices, data)`` with the couplings of the linked boundary particles.

    ``weights(i, j, r)`` gives ``w_ij`` of row ``rows[i]`` and held particle ``j`` for a form
    whose weights are not a function of the pair alone (default: the pair form ``sph``).

    Not collective.  Columns come back sorted within each row, duplicates summed.
    """
    b = linked(held, links)
    m = len(rows)
    if not len(b) or not m:
        return indptr, indices, data
    tree_rows = cKDTree(held.x[rows])
    pairs = cKDTree(held.x[b]).sparse_distance_matrix(tree_rows, kernel.support * h, output_type="ndarray")
    r = pairs["v"]
    keep = r > 0          # an image exactly at its own source is a wall particle: no direction
    jb, i, r = b[pairs["i"][keep]], pairs["j"][keep], r[keep]
    w = weights(i, jb, r) if weights is not None else laplacians.weights(sph["laplacian"], kernel, r, h,
                                                                      held.volume[jb], sph)
    a = -held.volume[rows][i] * w
    pair, term = links.terms(jb)                    # every term of every pair's particle
    base = sp.csr_matrix((data, indices, indptr), shape=(m, n_global))
    extra = sp.csr_matrix((a[pair] * links.scale[term], (i[pair], links.link[term])), shape=(m, n_global))
    total = (base + extra).tocsr()
    total.sum_duplicates()
    total.sort_indices()
    return total.indptr, total.indices, total.data
