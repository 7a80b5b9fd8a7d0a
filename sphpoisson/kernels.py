"""SPH smoothing kernels behind one small API.

``get(name, dim)`` returns a :class:`Kernel` with ``support`` (the support radius in units of
h) and numpy-vectorised ``W(r, h)``, ``dW(r, h)`` (= dW/dr) and ``d2W(r, h)``.  Every kernel is
written as ``W = sigma_d h^-d f(q)`` with ``q = r/h``; a new kernel is one
``REGISTRY.register`` line giving ``f``, ``f'``, ``f''`` (closed forms), the support and ``sigma_d`` per
dimension, plus ``shapes_by_dim`` where a dimension needs another shape function (the Wendland
kernels in 1D).  All shape functions return exactly 0 for ``q >= support``.

Normalisation constants are the exact ones of each kernel's published form (its ``doc`` names the
source; re-derived by computer algebra and checked by quadrature in the tests).  Known defects
of a kernel (the printed new quartic goes negative, the dome is only C0, the Gaussian is
truncated) are kept as published
and stated in ``KernelSpec.defects``, which is folded into ``doc`` so that whatever prints ``doc``
shows them.
"""

import functools
import math
from dataclasses import dataclass, field
from typing import Callable, Dict, Mapping, Tuple

import numpy as np

from .registry import Registry

ShapeFns = Tuple[Callable, Callable, Callable]

#: Separates the description from the defects in :attr:`KernelSpec.doc`.
DEFECTS_TAG = "Known defects:"


@dataclass(frozen=True)
class KernelSpec:
    """Shape of a kernel: ``f(q)`` and its derivatives, support radius, normalisation per dim.

    Parameters
    ----------
    f, df, d2f : callable
        ``f(q)``, ``f'(q)``, ``f''(q)`` on arrays of ``q >= 0``; exactly 0 for ``q >= support``.
    support : float
        Support radius in units of h.
    sigma : dict of int to float
        ``sigma_d`` per supported dimension; its keys are the dimensions the kernel exists in.
    doc : str
        One-line description (formula, support, smoothness, constants, source).  After
        construction it also carries ``defects`` (after :data:`DEFECTS_TAG`).
    defects : str
        Known defects of the kernel as published, or ``""``.
    shapes_by_dim : dict of int to (f, df, d2f)
        Shape functions replacing ``(f, df, d2f)`` in the given dimensions.
    fdf : callable, optional
        ``(f(q), f'(q))`` in one pass sharing their intermediate arrays, the same numbers as
        ``f`` and ``df`` (for :meth:`Kernel.W_dW`; not used where ``shapes_by_dim`` applies).
    """

    f: Callable
    df: Callable
    d2f: Callable
    support: float
    sigma: Dict[int, float]
    doc: str = ""
    defects: str = ""
    shapes_by_dim: Mapping[int, ShapeFns] = field(default_factory=dict)
    fdf: Callable = None

    def __post_init__(self):
        # Folded into doc so that every consumer printing doc (``sphpoisson info``) shows the
        # defects; the check keeps dataclasses.replace() from appending them twice.
        if self.defects and self.defects not in self.doc:
            object.__setattr__(self, "doc", f"{self.doc} {DEFECTS_TAG} {self.defects}".strip())
        extra = set(self.shapes_by_dim) - set(self.sigma)
        if extra:
            raise ValueError(f"shapes_by_dim for dimensions {sorted(extra)} without a sigma")

    def shape(self, dim):
        """Return ``(f, df, d2f)`` used in dimension ``dim``."""
        return self.shapes_by_dim.get(dim, (self.f, self.df, self.d2f))


class Kernel:
    """A kernel in a given dimension.  All methods accept arrays and broadcast."""

    def __init__(self, name, dim, spec):
        self.name = name
        self.dim = dim
        self.support = spec.support
        self.sigma = spec.sigma[dim]
        self.doc = spec.doc
        self.defects = spec.defects
        self._spec = spec
        self._f, self._df, self._d2f = spec.shape(dim)
        self._fdf = spec.fdf if dim not in spec.shapes_by_dim else None

    # The shape functions vanish for q >= support by construction (truncated powers or
    # _truncate), so no masking pass is needed: these are on the hot path of assembly (one call
    # per pair).
    # The shape functions return new arrays: their scaling is done in place (one pass less).
    def W(self, r, h):
        """Kernel value."""
        out = self._f(np.asarray(r, dtype=float) / h)
        out *= self.sigma * h**-self.dim
        return out

    def dW(self, r, h):
        """Radial derivative dW/dr (<= 0 for a monotone kernel)."""
        out = self._df(np.asarray(r, dtype=float) / h)
        out *= self.sigma * h ** (-self.dim - 1)
        return out

    def W_dW(self, r, h):
        """``(W, dW/dr)`` together: the same values as :meth:`W` and :meth:`dW`, in fewer passes
        where the kernel has a joint shape function (the assembly's moment sums need both)."""
        if self._fdf is None:
            return self.W(r, h), self.dW(r, h)
        f, df = self._fdf(np.asarray(r, dtype=float) / h)
        f *= self.sigma * h**-self.dim
        df *= self.sigma * h ** (-self.dim - 1)
        return f, df

    def d2W(self, r, h):
        """Second radial derivative d²W/dr²."""
        return (self.sigma * h ** (-self.dim - 2)) * self._d2f(np.asarray(r, dtype=float) / h)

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
# Its truncated powers written out with in-place numpy operations, because it is the default
# kernel, evaluated once per pair in the assembly: faster than a two-branch np.where form
# (docs/dev/performance.md).  Near q = 0 the derivative
# 2 (1-q)^2 - (2-q)^2 / 2 cancels to an absolute rounding of about 4e-16 (relative 1e-16 / q).
def _cubic_powers(q):
    """``(2 - q)_+`` and ``(1 - q)_+``, as new arrays (0-d for a scalar ``q``)."""
    q = np.asarray(q, dtype=float)
    t2 = np.subtract(2.0, q, out=np.empty_like(q))
    t1 = np.subtract(1.0, q, out=np.empty_like(q))
    np.maximum(t2, 0.0, out=t2)
    np.maximum(t1, 0.0, out=t1)
    return t2, t1


def _cubic_f(q):
    t2, t1 = _cubic_powers(q)
    f = t2 * t2
    f *= t2
    t1 *= t1 * t1
    t1 *= 4.0
    f -= t1
    f *= 1.0 / 6.0
    return f


def _cubic_df(q):
    t2, t1 = _cubic_powers(q)
    t1 *= t1
    t1 *= 2.0
    t2 *= t2
    t2 *= 0.5
    t1 -= t2
    return t1


def _cubic_fdf(q):
    """``_cubic_f`` and ``_cubic_df`` from one pair of truncated powers and their squares."""
    t2, t1 = _cubic_powers(q)
    t2_sq, t1_sq = t2 * t2, t1 * t1
    f = t2_sq * t2
    t1 *= t1_sq
    t1 *= 4.0
    f -= t1
    f *= 1.0 / 6.0
    df = t1_sq
    df *= 2.0
    t2_sq *= 0.5
    df -= t2_sq
    return f, df


def _cubic_d2f(q):
    return np.where(q < 1.0, 3.0 * q - 2.0, np.clip(2.0 - q, 0.0, None))


_cubic = (_cubic_f, _cubic_df, _cubic_d2f)


def _truncate(support, f, df, d2f):
    """Shape functions that equal closed forms valid on ``[0, support)`` and are 0 beyond.

    For kernels whose closed form does not vanish past the support by itself (polynomials,
    cosines, the Gaussian).
    """
    def cut(g):
        @functools.wraps(g)
        def shape(q):
            q = np.asarray(q, dtype=float)
            # g sees q clipped to the support, so nothing overflows or oscillates out there
            return np.where(q < support, g(np.minimum(q, support)), 0.0)
        return shape
    return cut(f), cut(df), cut(d2f)


# Gaussian cut at q = 3 and renormalised exactly: 1D 2 int_0^3 e^-q^2 = sqrt(pi) erf 3,
# 2D 2 pi int_0^3 q e^-q^2 = pi (1 - e^-9), 3D 4 pi int_0^3 q^2 e^-q^2 = pi^1.5 erf 3 - 6 pi e^-9.
# Not shifted by f(3): a shift would make W continuous but leave the jump of dW (-6 e^-9), which is
# what gradients and Laplacians use, and it would no longer be the truncated Gaussian of the
# literature (PySPH, TrixiParticles; docs/guide/theory.md §2.4).
_E9 = math.exp(-9.0)
_ERF3 = math.erf(3.0)
_gauss = _truncate(3.0,
                   lambda q: np.exp(-q * q),
                   lambda q: -2.0 * q * np.exp(-q * q),
                   lambda q: (4.0 * q * q - 2.0) * np.exp(-q * q))


def _wendland(t_power, poly, dpoly_coef, dpoly, d2poly_coef, d2poly):
    """Shapes ``t^n P(q)``, ``c1 q t^(n-1) P1(q)``, ``c2 t^(n-2) P2(q)`` with ``t = 1 - q/2``."""
    n = t_power
    return _truncate(
        2.0,
        lambda q: (1.0 - 0.5 * q) ** n * poly(q),
        lambda q: dpoly_coef * q * (1.0 - 0.5 * q) ** (n - 1) * dpoly(q),
        lambda q: d2poly_coef * (1.0 - 0.5 * q) ** (n - 2) * d2poly(q))


# Wendland functions with support 2h (Dehnen & Aly 2012 with H = 2h); f', f'' of docs/guide/theory.md §2.2.
_wc2 = _wendland(4, lambda q: 1.0 + 2.0 * q, -5.0, lambda q: 1.0,
                 5.0, lambda q: 2.0 * q - 1.0)
_wc4 = _wendland(6, lambda q: 1.0 + q * (3.0 + 35.0 / 12.0 * q), -7.0 / 3.0,
                 lambda q: 2.0 + 5.0 * q,
                 7.0 / 6.0, lambda q: q * (35.0 * q - 8.0) - 4.0)
_wc6 = _wendland(8, lambda q: 1.0 + q * (4.0 + q * (6.25 + 4.0 * q)), -11.0 / 4.0,
                 lambda q: 2.0 + q * (7.0 + 8.0 * q),
                 11.0 / 8.0, lambda q: q * (q * (80.0 * q + 15.0) - 12.0) - 4.0)
# 1D Wendland functions (a different polynomial, not the 2D/3D one restricted to a line).
_wc2_1d = _wendland(3, lambda q: 1.0 + 1.5 * q, -3.0, lambda q: 1.0,
                    1.5, lambda q: 3.0 * q - 2.0)
_wc4_1d = _wendland(5, lambda q: 1.0 + q * (2.5 + 2.0 * q), -3.5, lambda q: 1.0 + 2.0 * q,
                    1.75, lambda q: q * (12.0 * q - 3.0) - 2.0)
_wc6_1d = _wendland(7, lambda q: 1.0 + q * (3.5 + q * (4.75 + 2.625 * q)), -3.0 / 8.0,
                    lambda q: 12.0 + q * (36.0 + 35.0 * q),
                    9.0 / 16.0, lambda q: q * (q * (105.0 * q + 26.0) - 20.0) - 8.0)

_PI = np.pi

def _modified_dome_shape(dim):
    """``(a - q^2)(1 - q^2)``, ``a = (d+2)/(d+6)``: the dome times its inverse-filter polynomial."""
    a = (dim + 2.0) / (dim + 6.0)
    return _truncate(1.0,
                     lambda q: (a - q * q) * (1.0 - q * q),
                     lambda q: q * (4.0 * q * q - 2.0 * (1.0 + a)),
                     lambda q: 12.0 * q * q - 2.0 * (1.0 + a))


_modified_dome = {d: _modified_dome_shape(d) for d in (1, 2, 3)}


REGISTRY = Registry("kernel", key="sph.kernel")

REGISTRY.register("gaussian", KernelSpec(
    *_gauss, support=3.0,
    sigma={1: 1.0 / (math.sqrt(_PI) * _ERF3), 2: 1.0 / (_PI * (1.0 - _E9)),
           3: 1.0 / (_PI**1.5 * _ERF3 - 6.0 * _PI * _E9)},
    doc="Gaussian exp(-q^2) truncated at q=3 (support 3h), not shifted; sigma_d renormalised "
        "exactly for the truncated mass: 1/(sqrt(pi) erf 3), 1/(pi (1 - e^-9)), "
        "1/(pi^1.5 erf 3 - 6 pi e^-9) (the untruncated pi^(-d/2) would lose 2.2e-5 / 1.2e-4 / "
        "4.4e-4 of the mass); second moments 0.49979 / 0.99889 / 1.49624 instead of d/2.",
    defects="truncation: W jumps from e^-9 sigma_d h^-d (1.2e-4 of W(0)) to 0 at r = 3h and "
            "dW from -6 e^-9 sigma_d h^(-d-1) to 0, which puts a floor (about 1e-4 to 1e-3) "
            "under the lattice consistency errors."))

REGISTRY.register("cubic_spline", KernelSpec(
    *_cubic, support=2.0, sigma={1: 1.0, 2: 15.0 / (7.0 * _PI), 3: 3.0 / (2.0 * _PI)}, fdf=_cubic_fdf,
    doc="Cubic B-spline M4 (Monaghan & Lattanzio 1985), 2/3 - q^2 + q^3/2 (q < 1), "
        "(2-q)^3/6 (1 <= q < 2), C2, support 2h; sigma 1, 15/(7 pi), 3/(2 pi)."))

REGISTRY.register("quartic_spline", KernelSpec(
    *_bspline([(2.5, 1.0, 4), (1.5, -5.0, 4), (0.5, 10.0, 4)]), support=2.5,
    sigma={1: 1.0 / 24.0, 2: 96.0 / (1199.0 * _PI), 3: 1.0 / (20.0 * _PI)},
    doc="Quartic B-spline M5, (5/2-q)_+^4 - 5 (3/2-q)_+^4 + 10 (1/2-q)_+^4, C3, support 2.5h; "
        "sigma 1/24, 96/(1199 pi), 1/(20 pi)."))

REGISTRY.register("quintic_spline", KernelSpec(
    *_bspline([(3.0, 1.0, 5), (2.0, -6.0, 5), (1.0, 15.0, 5)]), support=3.0,
    sigma={1: 1.0 / 120.0, 2: 7.0 / (478.0 * _PI), 3: 1.0 / (120.0 * _PI)},
    doc="Quintic B-spline M6 (Morris 1996), (3-q)_+^5 - 6 (2-q)_+^5 + 15 (1-q)_+^5, C4, "
        "support 3h; sigma 1/120, 7/(478 pi), 1/(120 pi) (exact; the 3D 3/(359 pi) of Liu & "
        "Liu's book is 0.28% off)."))

REGISTRY.register("lucy_quartic", KernelSpec(
    *_truncate(1.0,
               lambda q: (1.0 + 3.0 * q) * (1.0 - q) ** 3,
               lambda q: -12.0 * q * (1.0 - q) ** 2,
               lambda q: -12.0 * (1.0 - q) * (1.0 - 3.0 * q)),
    support=1.0, sigma={1: 5.0 / 4.0, 2: 5.0 / _PI, 3: 105.0 / (16.0 * _PI)},
    doc="Lucy (1977) quartic ('bell-shaped'), (1+3q)(1-q)^3, C2, support 1h (not 2h: the "
        "same neighbour count needs twice the h/dx of a 2h kernel); sigma 5/4, 5/pi, "
        "105/(16 pi)."))

REGISTRY.register("new_quartic", KernelSpec(
    *_truncate(2.0,
               lambda q: 2.0 / 3.0 + q * q * (-9.0 / 8.0 + q * (19.0 / 24.0 - 5.0 / 32.0 * q)),
               lambda q: -0.125 * q * (q - 2.0) * (5.0 * q - 9.0),
               lambda q: -0.125 * (q * (15.0 * q - 38.0) + 18.0)),
    support=2.0, sigma={1: 1.0, 2: 15.0 / (7.0 * _PI), 3: 315.0 / (208.0 * _PI)},
    doc="Liu, Liu & Lam (2003) 'new quartic', 2/3 - 9/8 q^2 + 19/24 q^3 - 5/32 q^4 as "
        "published, support 2h; sigma 1, 15/(7 pi), 315/(208 pi).",
    defects="negative for 1.6957 < q < 2 (minimum -19/12000 sigma_d h^-d at q = 9/5, -0.24% "
            "of W(0)) and increasing for 9/5 < q < 2 (dW > 0 there, so the MCG/MEA Laplacian "
            "weights -2 V dW/r of such pairs have the opposite sign); f''(2-) = -1/4, so d2W "
            "jumps at r = 2h (C1 only). Kept as published, not corrected."))

REGISTRY.register("double_cosine", KernelSpec(
    *_truncate(2.0,
               lambda q: 4.0 * np.cos(0.5 * _PI * q) + np.cos(_PI * q) + 3.0,
               lambda q: -_PI * (2.0 * np.sin(0.5 * _PI * q) + np.sin(_PI * q)),
               lambda q: -_PI**2 * (np.cos(0.5 * _PI * q) + np.cos(_PI * q))),
    support=2.0,
    sigma={1: 1.0 / 12.0, 2: _PI / (4.0 * (3.0 * _PI**2 - 16.0)),
           3: _PI / (16.0 * (2.0 * _PI**2 - 15.0))},
    doc="Yang, Peng & Liu (2014) double cosine, 4 cos(pi q/2) + cos(pi q) + 3, support 2h "
        "(h-form; whether the paper prints support h or 2h is unconfirmed), C3; sigma 1/12, "
        "pi/(4 (3 pi^2 - 16)), pi/(16 (2 pi^2 - 15))."))

REGISTRY.register("wendland_c2", KernelSpec(
    *_wc2, support=2.0, sigma={1: 5.0 / 8.0, 2: 7.0 / (4.0 * _PI), 3: 21.0 / (16.0 * _PI)},
    shapes_by_dim={1: _wc2_1d},
    doc="Wendland C2, (1-q/2)^4 (1+2q) in 2D/3D, sigma 7/(4 pi), 21/(16 pi); in 1D the 1D "
        "function (1-q/2)^3 (1+3q/2), sigma 5/8; support 2h; no pairing instability "
        "(Dehnen & Aly 2012)."))

REGISTRY.register("wendland_c4", KernelSpec(
    *_wc4, support=2.0, sigma={1: 3.0 / 4.0, 2: 9.0 / (4.0 * _PI), 3: 495.0 / (256.0 * _PI)},
    shapes_by_dim={1: _wc4_1d},
    doc="Wendland C4, (1-q/2)^6 (1+3q+35/12 q^2) in 2D/3D, sigma 9/(4 pi), 495/(256 pi); in "
        "1D the 1D function (1-q/2)^5 (1+5q/2+2q^2), sigma 3/4; support 2h."))

REGISTRY.register("wendland_c6", KernelSpec(
    *_wc6, support=2.0,
    sigma={1: 55.0 / 64.0, 2: 39.0 / (14.0 * _PI), 3: 1365.0 / (512.0 * _PI)},
    shapes_by_dim={1: _wc6_1d},
    doc="Wendland C6, (1-q/2)^8 (1+4q+25/4 q^2+4q^3) in 2D/3D, sigma 39/(14 pi), "
        "1365/(512 pi); in 1D the 1D function (1-q/2)^7 (1+7q/2+19/4 q^2+21/8 q^3), "
        "sigma 55/64; support 2h."))

REGISTRY.register("dome", KernelSpec(
    *_truncate(1.0,
               lambda q: 1.0 - q * q,
               lambda q: -2.0 * q,
               lambda q: -2.0 + 0.0 * q),
    support=1.0, sigma={1: 3.0 / 4.0, 2: 2.0 / _PI, 3: 15.0 / (8.0 * _PI)},
    doc="Dome-shaped quadratic 1 - q^2, support 1h (h is the support radius); sigma 3/4, "
        "2/pi, 15/(8 pi).",
    defects="only C0: f'(1-) = -2, so dW jumps from -2 sigma_d h^(-d-1) to 0 at r = h (a "
            "pair's gradient and Laplacian weights switch on and off as it crosses the "
            "support edge), and (dW/dr)/r is constant inside, so MCG/MEA weights do not decay "
            "with distance."))

REGISTRY.register("modified_dome", KernelSpec(
    *_modified_dome[2], support=1.0,
    sigma={1: 105.0 / 32.0, 2: 12.0 / _PI, 3: 945.0 / (64.0 * _PI)},
    shapes_by_dim={d: _modified_dome[d] for d in (1, 3)},
    doc="Modified dome-shaped kernel of the inverse SPH (our reconstruction): (a_d - q^2)(1 - q^2) "
        "with a_d = (d+2)/(d+6) (3/7, 1/2, 5/9), the continuum inverse filter of the dome, "
        "support 1h; unit integral and zero second moment, so its smoothing error is fourth "
        "order; sigma 105/32, 12/pi, 945/(64 pi).  The published polynomial was not found (only "
        "the abstract of da Silva & Meneguette is public): see docs/results/reference_study.md.",
    defects="negative for q > sqrt(a_d) (by design: a zero second moment needs a negative lobe); "
            "only C0 at q = 1 like the dome (f'(1-) = 2 - 2 a_d)."))


def names():
    """Names of the available kernels."""
    return sorted(REGISTRY)


def get(name, dim):
    """Return the kernel ``name`` in dimension ``dim`` (1, 2 or 3)."""
    spec = REGISTRY.get(name)
    if dim not in spec.sigma:
        raise ValueError(f"kernel {name!r} is not defined in {dim}D")
    return Kernel(name, dim, spec)
