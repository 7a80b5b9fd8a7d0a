"""SPH smoothing kernels behind one small API.

``get(name, dim)`` returns a :class:`Kernel` with ``support`` (the support radius in units of
h) and numpy-vectorised ``W(r, h)``, ``dW(r, h)`` (= dW/dr) and ``d2W(r, h)``.  Every kernel is
written as ``W = sigma_d h^-d f(q)`` with ``q = r/h``; a new kernel is one entry in
:data:`REGISTRY` giving ``f``, ``f'``, ``f''``, the support and ``sigma_d`` per dimension.
Normalisation constants are the exact ones of shared/research/sph-math.md §0.2 and are checked by
quadrature in the tests.
"""

from dataclasses import dataclass
from typing import Callable, Dict

import numpy as np


@dataclass(frozen=True)
class KernelSpec:
    """Shape of a kernel: ``f(q)`` and its derivatives, support radius, normalisation per dim."""

    f: Callable
    df: Callable
    d2f: Callable
    support: float
    sigma: Dict[int, float]
    doc: str = ""


class Kernel:
    """A kernel in a given dimension.  All methods accept arrays and broadcast."""

    def __init__(self, name, dim, spec):
        self.name = name
        self.dim = dim
        self.support = spec.support
        self.sigma = spec.sigma[dim]
        self.doc = spec.doc
        self._spec = spec

    # The shape functions vanish for q >= support by construction (truncated powers), so no
    # masking pass is needed: these are on the hot path of assembly (one call per pair).
    def W(self, r, h):
        """Kernel value."""
        return (self.sigma * h**-self.dim) * self._spec.f(np.asarray(r, dtype=float) / h)

    def dW(self, r, h):
        """Radial derivative dW/dr (<= 0 for a monotone kernel)."""
        return (self.sigma * h ** (-self.dim - 1)) * self._spec.df(np.asarray(r, dtype=float) / h)

    def d2W(self, r, h):
        """Second radial derivative d²W/dr²."""
        return (self.sigma * h ** (-self.dim - 2)) * self._spec.d2f(np.asarray(r, dtype=float) / h)

    def __repr__(self):
        return f"Kernel({self.name!r}, dim={self.dim}, support={self.support}h)"


def _piecewise(q, pieces):
    """Sum of ``coef * (a - q)**p`` over the pieces with ``q < a`` (B-spline style)."""
    out = np.zeros_like(q, dtype=float)
    for a, coef, p in pieces:
        out = out + np.where(q < a, coef * np.clip(a - q, 0.0, None) ** p, 0.0)
    return out


def _bspline(pieces):
    """f, f', f'' of a truncated-power B-spline ``sum coef (a-q)_+^p``."""
    f = lambda q: _piecewise(q, pieces)                                      # noqa: E731
    df = lambda q: _piecewise(q, [(a, -c * p, p - 1) for a, c, p in pieces])  # noqa: E731
    d2f = lambda q: _piecewise(q, [(a, c * p * (p - 1), p - 2) for a, c, p in pieces])  # noqa: E731
    return f, df, d2f


# Cubic B-spline M4 (Monaghan & Lattanzio 1985): (1/6)(2-q)_+^3 - (4/6)(1-q)_+^3, support 2h.
# Written out (rather than through _bspline) because it is the default kernel: two branches,
# few array passes.  The tests check it against the truncated-power form.
def _cubic_f(q):
    t = np.clip(2.0 - q, 0.0, None)
    return np.where(q < 1.0, 2.0 / 3.0 - q * q * (1.0 - 0.5 * q), t * t * t * (1.0 / 6.0))


def _cubic_df(q):
    t = np.clip(2.0 - q, 0.0, None)
    return np.where(q < 1.0, q * (1.5 * q - 2.0), -0.5 * t * t)


def _cubic_d2f(q):
    return np.where(q < 1.0, 3.0 * q - 2.0, np.clip(2.0 - q, 0.0, None))


_cubic = (_cubic_f, _cubic_df, _cubic_d2f)

REGISTRY = {
    "cubic_spline": KernelSpec(
        *_cubic, support=2.0, sigma={1: 1.0, 2: 15.0 / (7.0 * np.pi), 3: 3.0 / (2.0 * np.pi)},
        doc="Cubic B-spline M4 (Monaghan & Lattanzio 1985), C2, support 2h."),
}


def names():
    """Names of the available kernels."""
    return sorted(REGISTRY)


def get(name, dim):
    """Return the kernel ``name`` in dimension ``dim`` (1, 2 or 3)."""
    try:
        spec = REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r}; available: {', '.join(names())}") from None
    if dim not in spec.sigma:
        raise ValueError(f"kernel {name!r} is not defined in {dim}D")
    return Kernel(name, dim, spec)
