"""Batched small linear systems, one per particle: the singularity test every correction uses.

The renormalised gradient (:mod:`sphpoisson.operators`), the corrected Laplacians
(:mod:`sphpoisson.laplacians`) and CSPM/FPM/inverse kernels (:mod:`sphpoisson.operators.corrections`)
each solve a small system per particle; a particle with too few or badly placed neighbours
makes it singular.  They share one test so that "singular" means the same everywhere.
"""

import numpy as np

SINGULAR_CONDITION = 1e10


def singular(det, frobenius, k):
    """The test of :func:`singular_rows` from each matrix's determinant and Frobenius norm."""
    with np.errstate(all="ignore"):
        proxy = frobenius ** k / np.abs(det)
    return ~np.isfinite(proxy) | (proxy > SINGULAR_CONDITION)


def singular_rows(A):
    """Rows of the stack ``A`` (m, k, k) singular to working precision, or not finite.

    ``||A||_F^k / |det A|`` bounds the 2-norm condition number from above
    (``sigma_max^k / prod sigma``; ``cond + 1/cond`` for 2x2) and costs one batched LU instead
    of an SVD per row.
    """
    if len(A) == 0:
        return np.zeros(0, dtype=bool)
    return singular(np.linalg.det(A), np.linalg.norm(A.reshape(len(A), -1), axis=1), A.shape[1])
