"""Wall extrapolation: a value beyond a wall as a polynomial of the interior cells along its normal.

Used by the mesh finite-difference reference (:mod:`sphpoisson.fd`, for its ghost cells) and by
the SPH ``compact6`` Neumann closure (:mod:`sphpoisson.boundary`, at each boundary particle).
"""

import numpy as np


def extrapolation_weights(q, datum, at=-0.5):
    """Weights of the value at ``s = at`` (cell units, wall at ``s = 0``) on its polynomial.

    Parameters
    ----------
    q : int
        Interior cells ``s_m = m + 1/2`` used.
    datum : {"dirichlet", "neumann", None}
        The wall datum the polynomial also matches: the value at ``s = 0``, the derivative
        ``du/ds`` at ``s = 0`` (``s`` in cell units, pointing inward), or none (then ``q``
        cells fix a polynomial of degree ``q - 1``).
    at : float
        Where the polynomial is evaluated (default: the ghost cell centre ``-1/2``; the SPH
        ``compact6`` closure evaluates it at each boundary particle's depth).

    Returns
    -------
    cells : ndarray (q,)
        Weights of ``u_0 .. u_{q-1}``.
    wall : float
        Weight of the datum (0 without one).
    """
    s = np.arange(q) + 0.5
    deg = q if datum else q - 1
    powers = np.arange(deg + 1)
    rows = [s[:, None] ** powers]
    if datum == "dirichlet":
        rows.append((powers == 0).astype(float)[None, :])
    elif datum == "neumann":
        rows.append((powers == 1).astype(float)[None, :])
    V = np.vstack(rows)                                   # conditions x coefficients
    target = float(at) ** powers
    w = np.linalg.solve(V.T, target)                      # p(-1/2) = w . data
    return w[:q], (float(w[q]) if datum else 0.0)
