"""The renormalized Laplacian: MCG's pair weights, the source divided by a per-row factor.

* ``renormalized`` (moment-renormalised MCG): ``L' u_i = s_i L_MCG u_i`` with
  ``s_i = 2d / sum_j w_ij r_ij^2``, so that the operator is exact for ``|x - x_i|^2`` at every
  particle.  The equation ``s_i (L u)_i = f_i`` is assembled as ``(L u)_i = f_i / s_i``: the
  matrix stays MCG's (symmetric positive definite), only the right-hand side is rescaled.
  On a lattice ``s_i = 1/kappa``, which removes the lattice floor; under disorder it does not
  restore consistency (floors of a few %; docs/guide/theory.md §7.2).
"""

import numpy as np

from ..assembly import pair_sides
from ..neighbours import DEFAULT_CHUNK
from .pairwise import PairForm, mcg
from .registry import register
from .rows import pairs_of_rows


class RenormalizedForm(PairForm):
    """``renormalized`` in the assembly: MCG's weights, the source divided by ``s_i``.

    :meth:`prepare` sums ``sum_j w_ij r_ij^2`` over the unordered pairs (both rows of each) and
    keeps them for the assembly, so the pairs are searched once.
    """

    keeps_pairs = True

    def prepare(self, num, pairs, chunk):
        super().prepare(num, pairs, chunk)
        d = num.x.shape[1]
        g_lo, g_hi = num.g_lo, num.g_hi
        acc = np.zeros(g_hi - g_lo)
        kept, later = [], []
        for start, a, b, r, sides in pair_sides(num, pairs, chunk, kept, later):
            # w_ij r^2 = -2 V_j (dW/dr) r: symmetric in the pair but for the volume.
            t = -2.0 * self.kernel.dW(r, self.h) * r
            lo, n = sides.lo, sides.n
            for rows, other, sel in ((a, b, sides.a_rows), (b, a, sides.b_near)):
                idx = rows[sel] - (g_lo + lo)
                if len(idx):
                    acc[lo:lo + n] += np.bincount(idx, weights=t[sel] * num.vol[other[sel]], minlength=n)
        if later:
            ib, a, r = (np.concatenate(x) for x in zip(*later))
            acc += np.bincount(ib, weights=-2.0 * self.kernel.dW(r, self.h) * r * num.vol[a], minlength=len(acc))
        with np.errstate(divide="ignore"):
            s = 2.0 * d / acc
        bad = ~np.isfinite(s) | (acc <= 0)
        s[bad] = 1.0
        self.source_divisor = s
        self.fallback_rows = bad
        return kept


def renormalisation(held, rows, kernel, h, sph, chunk=DEFAULT_CHUNK):
    """``s_i = 2d / sum_j w_ij r_ij^2`` of the MCG weights.  Not collective."""
    d = held.x.shape[1]
    acc = np.zeros(len(rows))
    for start, m, i, j, r, x_ij, e, g in pairs_of_rows(held, rows, kernel, h, chunk):
        w = mcg(kernel, r, h, held.volume[j], sph)
        acc[start:start + m] += np.bincount(i, weights=w * r * r, minlength=m)
    with np.errstate(divide="ignore"):
        s = 2.0 * d / acc
    bad = ~np.isfinite(s) | (acc <= 0)
    s[bad] = 1.0
    return s, bad


register("renormalized", mcg, True,
         "MCG scaled per row by 2d / sum_j w_ij r_ij^2 (exact for |x - x_i|^2); the matrix stays MCG's, "
         "the source is rescaled", kind="renormalized",
         assembler=RenormalizedForm)
