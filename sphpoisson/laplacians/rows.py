"""What the row-dependent Laplacians share: the pairs of a set of rows, the block size of their
moment sums, and the MCG weights their singular rows fall back to."""

import numpy as np

from ..neighbours import pair_chunks
from .pairwise import mcg

PAIR_BLOCK = 1 << 16   # pairs per block of the moment sums


def pairs_of_rows(held, rows, kernel, h, chunk):
    """Chunks of pairs without the self pair: ``(start, m, i, j, r, x_ij, e, g)``."""
    row_x = held.x[rows]
    for start, i, j, r in pair_chunks(row_x, held.x, kernel.support * h, chunk):
        m = min(chunk, len(rows) - start)
        keep = r > 0
        i, j, r = i[keep], j[keep], r[keep]
        x_ij = row_x[start + i] - held.x[j]
        e = x_ij / r[:, None]
        g = kernel.dW(r, h)[:, None] * e
        yield start, m, i, j, r, x_ij, e, g


def mcg_where(fallback, w, kernel, h, sph, r, vol_j, vol_i=None):
    """``w`` with MCG's weights (times ``vol_i`` if given) at the pairs where ``fallback``: the
    substitution every row-dependent form makes for its singular rows."""
    fb = np.flatnonzero(fallback)
    if len(fb):
        w_mcg = mcg(kernel, r[fb], h, vol_j[fb], sph)
        w[fb] = w_mcg if vol_i is None else vol_i[fb] * w_mcg
    return w


def mcg_fallback(form, num, fallback, a, b, r, s, t):
    """Put MCG's ``V_a w_ab`` / ``V_b w_ba`` into ``s`` / ``t`` where row ``a`` / ``b`` falls back
    (``fallback`` by numbered index).  For the row-dependent assembly forms."""
    for side, row, nbr in ((s, a, b), (t, b, a)):
        mcg_where(fallback[row], side, form.kernel, form.h, form.sph, r, num.vol[nbr], num.vol[row])

