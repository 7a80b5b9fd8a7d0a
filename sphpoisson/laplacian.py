"""SPH Laplacians written as pair weights: ``L u_i = sum_j w_ij (u_j - u_i)``.

A Laplacian is one function in :data:`REGISTRY` mapping pair data to the weights ``w_ij``
(``>= 0`` for a monotone kernel).  Notation of shared/research/sph-math.md: ``dW/dr <= 0``,
``grad_i W_ij = (dW/dr) x_ij / r``, so ``x_ij . grad_i W_ij / r^2 = (dW/dr) / r``.

* ``mcg`` - Brookshaw / Monaghan-Cleary-Gingold:
  ``w_ij = -2 V_j (dW/dr) / r``.
* ``mea`` - Morris, Fox & Zhu 1997, with the regulariser ``eta^2 = regularization * h^2``
  (0.01 by default): ``w_ij = -2 V_j (dW/dr) r / (r^2 + eta^2)``.

Both are symmetric after scaling row i by ``V_i`` (``V_i w_ij = V_j w_ji``): the solver then
assembles ``-V_i L`` as a symmetric positive definite matrix for CG.  Neither form is exact on
any polynomial under disorder; on a lattice both reproduce ``c * lap(u)`` with a lattice
constant ``c`` close to 1, which is why their solutions stall at a floor under refinement at
fixed ``h/dx`` (the tests measure it against the lattice second moment).
"""

import numpy as np


def _mcg(kernel, r, h, vol_j, params):
    return -2.0 * vol_j * kernel.dW(r, h) / r


def _mea(kernel, r, h, vol_j, params):
    eta2 = params["regularization"] * h * h
    return -2.0 * vol_j * kernel.dW(r, h) * r / (r * r + eta2)


REGISTRY = {
    "mcg": {"weights": _mcg, "symmetric": True,
            "doc": "Brookshaw / Monaghan-Cleary-Gingold, sum 2 V_j (u_i-u_j) F_ij"},
    "mea": {"weights": _mea, "symmetric": True,
            "doc": "Morris-Fox-Zhu 1997, denominator r^2 + 0.01 h^2"},
}


def names():
    """Names of the available Laplacian forms."""
    return sorted(REGISTRY)


def weights(name, kernel, r, h, vol_j, params):
    """Pair weights ``w_ij`` of the Laplacian ``name`` (vectorised over pairs)."""
    return REGISTRY[name]["weights"](kernel, r, h, vol_j, params)


def is_symmetric(name):
    """True if ``-V_i L`` is symmetric for this form."""
    return REGISTRY[name]["symmetric"]
