"""SPH Laplacians written as pair weights: ``L u_i = sum_j w_ij (u_j - u_i)``.

A Laplacian is one function in :data:`REGISTRY` mapping pair data to the weights ``w_ij``
(``>= 0`` for a monotone kernel).  Notation of shared/research/sph-math.md: ``dW/dr <= 0``,
``grad_i W_ij = (dW/dr) x_ij / r``, so ``x_ij . grad_i W_ij / r^2 = (dW/dr) / r``.

* ``mcg`` - Brookshaw / Monaghan-Cleary-Gingold:
  ``w_ij = -2 V_j (dW/dr) / r``.
* ``second_derivative`` - the kernel's own Laplacian: ``w_ij = V_j lap W_ij``.
* ``mea`` - Morris, Fox & Zhu 1997, with the regulariser ``eta^2 = regularization * h^2``
  (0.01 by default): ``w_ij = -2 V_j (dW/dr) r / (r^2 + eta^2)``.

Both are symmetric after scaling row i by ``V_i`` (``V_i w_ij = V_j w_ji``): the solver then
assembles ``-V_i L`` as a symmetric positive definite matrix for CG.  Neither form is exact on
any polynomial under disorder; on a lattice both reproduce ``c * lap(u)`` with a lattice
constant ``c`` close to 1, which is why their solutions stall at a floor under refinement at
fixed ``h/dx`` (the tests measure it against the lattice second moment).

The forms whose weights need per-row tensors are registered here too (``kind``: renormalized or
corrected; ``weights`` is then their fallback for singular rows): ``renormalized`` and
``fatehi_manzari`` live in :mod:`sphpoisson.corrected`, ``fpm``, ``cspm`` and ``inverse_kernel`` in
:mod:`sphpoisson.row_systems`; :func:`row_form` gives the assembly object of each.
"""

import numpy as np


# In-place arithmetic on the (fresh) kernel array: these run once per pair of the assembly.
def _mcg(kernel, r, h, vol_j, params):
    w = kernel.dW(r, h)
    w *= -2.0
    w *= vol_j
    w /= r
    return w


def _mea(kernel, r, h, vol_j, params):
    eta2 = params["regularization"] * h * h
    w = kernel.dW(r, h)
    w *= -2.0
    w *= vol_j
    w *= r
    w /= r * r + eta2
    return w


def _second_derivative(kernel, r, h, vol_j, params):
    # lap W = d2W/dr2 + (d - 1) (dW/dr) / r for a radial kernel in d dimensions.
    return vol_j * (kernel.d2W(r, h) + (kernel.dim - 1) * kernel.dW(r, h) / r)


REGISTRY = {
    "mcg": {"weights": _mcg, "symmetric": True,
            "doc": "Brookshaw / Monaghan-Cleary-Gingold, sum 2 V_j (u_i-u_j) F_ij"},
    "mea": {"weights": _mea, "symmetric": True,
            "doc": "Morris-Fox-Zhu 1997, denominator r^2 + 0.01 h^2"},
    # Symmetric after the V_i scaling, but lap W changes sign inside the support, so the matrix
    # is indefinite (and nearly singular: sum_j V_j lap W_ij ~ 0): marked non-SPD, so that
    # "auto" picks GMRES.  The notes call it the worst form; it is here to be measured.
    "second_derivative": {"weights": _second_derivative, "symmetric": False,
                          "doc": "kernel second derivative, sum V_j (u_j-u_i) lap W_ij (indefinite)"},
    # Row-dependent forms (sphpoisson/corrected.py): "weights" is their fallback for rows whose
    # moment tensors are singular.
    "renormalized": {"weights": _mcg, "symmetric": True, "kind": "renormalized",
                     "doc": "MCG scaled per row by 2d / sum_j w_ij r_ij^2 (exact for |x - x_i|^2); "
                            "the matrix stays MCG's, the source is rescaled"},
    "fatehi_manzari": {"weights": _mcg, "symmetric": False, "kind": "corrected",
                       "doc": "Fatehi & Manzari 2011, exact for every quadratic on any particle set "
                              "(non-symmetric: GMRES)"},
    # Per-particle moment systems (sphpoisson/row_systems.py).
    "fpm": {"weights": _mcg, "symmetric": False, "kind": "corrected",
            "doc": "second-order FPM (MSPH): derivative test functions, exact for every quadratic "
                   "on any set (GMRES)"},
    "cspm": {"weights": _mcg, "symmetric": False, "kind": "corrected",
             "doc": "CSPM second derivatives (Chen & Beraun 2000), per-direction normalisation: "
                    "exact on lattice interiors only (GMRES)"},
    "inverse_kernel": {"weights": _mcg, "symmetric": False, "kind": "corrected",
                       "doc": "Laplacian of the inverse-kernel fit (1, x, |x|^2; our reconstruction): exact "
                              "for span{1, x, |x|^2} (GMRES)"},
}


def row_form(name):
    """The assembly form (``prepare``/``weights``, :mod:`sphpoisson.assembly`) of a corrected
    Laplacian ``name``."""
    from . import corrected, row_systems
    return corrected.FatehiManzariForm if name == "fatehi_manzari" else row_systems.FORMS[name]


def kind(name):
    """``"pair"`` (weights from pair data alone), ``"renormalized"`` or ``"corrected"``."""
    return REGISTRY[name].get("kind", "pair")


def names():
    """Names of the available Laplacian forms."""
    return sorted(REGISTRY)


def weights(name, kernel, r, h, vol_j, params):
    """Pair weights ``w_ij`` of the Laplacian ``name`` (vectorised over pairs)."""
    return REGISTRY[name]["weights"](kernel, r, h, vol_j, params)


def is_symmetric(name):
    """True if ``-V_i L`` is symmetric positive definite for this form (CG applies)."""
    return REGISTRY[name]["symmetric"]
