"""SPH Laplacians written as pair weights: ``L u_i = sum_j w_ij (u_j - u_i)``.

A Laplacian is one function in :data:`REGISTRY` mapping pair data to the weights ``w_ij``
(``>= 0`` for a monotone kernel).  Notation of docs/guide/theory.md §1: ``dW/dr <= 0``,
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

:class:`PairForm` gives these weights to the assembly engine (:mod:`sphpoisson.assembly`).
"""

import numpy as np

from .registry import is_symmetric, register, weights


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


# In the order of the registry (the other forms register themselves in their own modules).
register("mcg", _mcg, True, "Brookshaw / Monaghan-Cleary-Gingold, sum 2 V_j (u_i-u_j) F_ij")
register("mea", _mea, True, "Morris-Fox-Zhu 1997, denominator r^2 + 0.01 h^2")
# Symmetric after the V_i scaling, but lap W changes sign inside the support, so the matrix
# is indefinite (and nearly singular: sum_j V_j lap W_ij ~ 0): marked non-SPD, so that
# "auto" picks GMRES.  The literature calls it the worst form (docs/guide/theory.md §4.3); it is
# here to be measured.
register("second_derivative", _second_derivative, False,
         "kernel second derivative, sum V_j (u_j-u_i) lap W_ij (indefinite)")

#: The pair weights of MCG: the fallback of the row-dependent forms.
mcg = _mcg


class PairForm:
    """The weights of a pair-weight Laplacian (this module) for the assembly.

    The protocol of every assembly form (the row-dependent ones of :mod:`sphpoisson.laplacians`
    too): ``symmetric``; :meth:`prepare` may consume the pair stream (and hand back a replay of
    it, whose items may carry a sixth element, the chunk's ``dW/dr``, handed back to
    :meth:`weights`) once the numbering is known; a form whose replay is a list of every chunk
    says so with ``keeps_pairs`` (the compiled engine then counts the rows' partners from it
    instead of a counting pass of the search); :meth:`weights` gives both entries of a pair; after
    ``prepare``, ``fallback_rows`` marks the rows that took MCG's weights (none here);
    ``coupling_weights`` gives the weights of linked boundary particles, None where the pair
    weights serve.
    """

    coupling_weights = None
    keeps_pairs = False

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph
        self.form = sph["laplacian"]
        self.symmetric = is_symmetric(self.form)

    def prepare(self, num, pairs, chunk):
        """Return the pair chunks to assemble from (here: ``pairs`` itself); ``chunk`` is the
        number of particles per chunk of :func:`row_pairs`."""
        self.v0 = float(num.vol[0]) if num.uniform else None
        self.fallback_rows = np.zeros(num.g_hi - num.g_lo, dtype=bool)
        return pairs

    def weights(self, num, a, b, r, dW=None):
        """``(V_a w_ab, V_b w_ba)`` of the pairs (one array twice where the form is symmetric).

        ``dW``: the kernel's ``dW/dr`` at ``r`` where the engine has it already (the moment sums
        of the same pairs evaluated it); the weights may overwrite it.
        """
        if self.v0 is not None:                        # read-only views, no copies
            vol_a = vol_b = np.broadcast_to(np.float64(self.v0), r.shape)
        else:
            vol_a, vol_b = num.vol[a], num.vol[b]
        kernel = self.kernel if dW is None else _KnownDerivative(self.kernel, r, self.h, dW)
        s = weights(self.form, kernel, r, self.h, vol_b, self.sph)
        s *= self.v0 if self.v0 is not None else vol_a
        if self.symmetric:
            return s, s
        t = weights(self.form, self.kernel, r, self.h, vol_a, self.sph)
        t *= self.v0 if self.v0 is not None else vol_b
        return s, t


class _KnownDerivative:
    """A kernel whose ``dW/dr`` at one distance array is known: a pair-weight function's first
    ``dW(r, h)`` call for that array returns the known values (which it may scale in place);
    every other call, and every other attribute, is the kernel's."""

    def __init__(self, kernel, r, h, dW):
        self._kernel, self._r, self._h, self._dW = kernel, r, h, dW

    def __getattr__(self, name):
        return getattr(self._kernel, name)

    def dW(self, r, h):
        if r is self._r and h == self._h and self._dW is not None:
            out, self._dW = self._dW, None
            return out
        return self._kernel.dW(r, h)
