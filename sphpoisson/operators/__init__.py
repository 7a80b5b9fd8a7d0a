"""SPH operators on particle fields, vectorised over neighbour pairs.

Notation: ``x_ij = x_i - x_j``, ``grad_i W_ij = (dW/dr)
x_ij / r``.  Every operator is a row sum over the pairs of the evaluated particles i (this
rank's owned interior particles) and their neighbours j (everything the rank holds: owned,
halo copies and boundary particles), so it runs on the solver's partition and halo and gives
the same numbers on any number of ranks.  Each row sum is one pair function in
:data:`REGISTRY`; adding an operator is one ``REGISTRY.register`` line.

=========================  ==========================================================  ============
name                       formula at particle i                                      exact result
=========================  ==========================================================  ============
``interpolation``          ``sum_j V_j f_j W_ij`` (self term included)                 ``f``
``g0``                     ``sum_j V_j f_j grad_i W_ij``                               ``grad f``
``gplus``                  ``sum_j V_j (f_j + f_i) grad_i W_ij``                       ``grad f``
``gminus``                 ``sum_j V_j (f_j - f_i) grad_i W_ij``                       ``grad f``
``grad_renormalized``      ``M_i^-1 gminus_i``, ``M_i = sum_j V_j grad_i W_ij (x_j - x_i)^T``  ``grad f``
``divergence``             ``sum_j V_j (v_j - v_i) . grad_i W_ij`` of ``v = grad f``   ``lap f``
``laplacian_<form>``       ``sum_j w_ij (f_j - f_i)``, ``w`` from :mod:`.laplacian`    ``lap f``
=========================  ==========================================================  ============

``divergence`` is applied to the exact gradient of the field (evaluated at every particle), so
its error is the divergence operator's own, not that of a gradient before it.  The
renormalised gradient falls back to ``gminus`` at particles whose moment matrix ``M_i`` is
numerically singular (condition estimate ``||M||_F^d / |det M|`` above
:data:`SINGULAR_CONDITION`, e.g. a chaotic set with a lone particle); they are counted in the
summary and flagged in the VTU (``singular_moments``).
"""

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import console, laplacians
from ..batched import SINGULAR_CONDITION, singular_rows  # noqa: F401 (re-exported)
from ..neighbours import DEFAULT_CHUNK, pair_chunks
from ..registry import Registry



@dataclass
class Pairs:
    """One chunk of pairs (i, j) with everything the pair functions read.

    ``i`` indexes the evaluated rows of this chunk (``0 <= i < m``), ``j`` the held particles.
    ``f_i``/``f_j`` are the field at both ends, ``v_i``/``v_j`` its exact gradient.
    """

    m: int
    i: np.ndarray
    j: np.ndarray
    r: np.ndarray
    x_ji: np.ndarray      # x_j - x_i, (n, d)
    vol_j: np.ndarray
    W: np.ndarray
    grad_W: np.ndarray    # grad_i W_ij, (n, d)
    kernel: object
    h: float
    params: dict
    f_i: np.ndarray = None
    f_j: np.ndarray = None
    v_i: np.ndarray = None
    v_j: np.ndarray = None


@dataclass(frozen=True)
class Operator:
    """A row-sum operator: ``pair(p)`` gives per-pair terms, ``exact`` names the true result.

    Operators that need per-row tensors first (the corrected Laplacians) give ``whole`` instead:
    ``whole(held, rows, kernel, h, params, field) -> (values, fallback_rows)``.
    """

    pair: Callable
    exact: str                 # "value", "gradient" or "laplacian"
    doc: str
    whole: Callable = None


def _scaled(weights, vectors):
    return weights[:, None] * vectors


def _laplacian(form):
    def pair(p):
        w = laplacians.weights(form, p.kernel, p.r, p.h, p.vol_j, p.params)
        return w * (p.f_j - p.f_i)
    return pair


REGISTRY = Registry("operator", key="operators.apply")
REGISTRY.register("interpolation", Operator(lambda p: p.vol_j * p.f_j * p.W, "value", "sum_j V_j f_j W_ij"))
REGISTRY.register("g0", Operator(lambda p: _scaled(p.vol_j * p.f_j, p.grad_W), "gradient",
                                 "sum_j V_j f_j grad_i W_ij"))
REGISTRY.register("gplus", Operator(lambda p: _scaled(p.vol_j * (p.f_j + p.f_i), p.grad_W), "gradient",
                                    "sum_j V_j (f_j + f_i) grad_i W_ij"))
REGISTRY.register("gminus", Operator(lambda p: _scaled(p.vol_j * (p.f_j - p.f_i), p.grad_W), "gradient",
                                     "sum_j V_j (f_j - f_i) grad_i W_ij"))
# Same pair terms as gminus; the row sum is multiplied by M_i^-1 afterwards.
REGISTRY.register("grad_renormalized", Operator(
    lambda p: _scaled(p.vol_j * (p.f_j - p.f_i), p.grad_W), "gradient",
    "M_i^-1 sum_j V_j (f_j - f_i) grad_i W_ij (kernel gradient correction)"))
REGISTRY.register("divergence", Operator(lambda p: p.vol_j * np.einsum("na,na->n", p.v_j - p.v_i, p.grad_W),
                                         "laplacian", "sum_j V_j (v_j - v_i) . grad_i W_ij with v = grad f"))


def _renormalized(held, rows, kernel, h, params, field):
    from ..laplacians.renormalized import renormalisation
    s, bad = renormalisation(held, rows, kernel, h, params)
    out = np.zeros(len(rows))
    for start, p in pair_stream(held, rows, kernel, h, params, field):
        w = laplacians.weights("mcg", p.kernel, p.r, p.h, p.vol_j, p.params)
        out[start:start + p.m] += _row_sum(p.i, w * (p.f_j - p.f_i), p.m)
    return s * out, bad


def _corrected(form):
    def whole(held, rows, kernel, h, params, field):
        return laplacians.row_form(form)(kernel, h, params).apply(held, rows, field)
    return whole


def _whole(form):
    """The whole-set evaluation of a Laplacian whose weights need per-row tensors, or None."""
    k = laplacians.kind(form)
    return _renormalized if k == "renormalized" else _corrected(form) if k == "corrected" else None


def _correction(name):
    """A consistency-restoring approximation of :mod:`sphpoisson.operators.corrections` as an operator."""
    def whole(held, rows, kernel, h, params, field):
        from . import corrections
        results, flagged = corrections.evaluate_detailed(held.x, held.volume, rows, kernel, h, field, [name])
        return results[name], flagged[name]
    return whole


_CORRECTION_DOCS = {
    "cspm": "CSPM / Shepard value sum V f W / sum V W",
    "cspm_gradient": "CSPM gradient (Chen, Beraun & Carney 1999: diagonal normalisation)",
    "fpm": "FPM value (Liu, Xie & Liu 2005: (d+1)x(d+1) system per particle)",
    "fpm_gradient": "FPM gradient, exact for linear fields on any set",
    "inverse_kernel": "inverse-kernel value (our reconstruction: restoring polynomial in 1, x, |x|^2)",
    "inverse_kernel_gradient": "inverse-kernel gradient (our reconstruction)",
    "inverse_kernel_laplacian": "inverse-kernel Laplacian (our reconstruction)",
}
for _form in laplacians.names():
    REGISTRY.register(f"laplacian_{_form}", Operator(_laplacian(_form), "laplacian", laplacians.get(_form).doc,
                                                     _whole(_form)))


def _register_corrections():
    from . import corrections
    for n in corrections.NAMES:
        REGISTRY.register(n, Operator(None, corrections.EXACT[n], _CORRECTION_DOCS.get(n, n), _correction(n)))


_register_corrections()


def names():
    """Names of the available operators."""
    return REGISTRY.names()


def pair_stream(held, rows, kernel, h, params, field=None, gradient=None, chunk=DEFAULT_CHUNK):
    """Yield :class:`Pairs` chunks for the evaluated particles ``rows`` of ``held``.  Not collective.

    ``field`` (per held particle) and ``gradient`` (per held particle, ``(n, d)``) are attached
    when given.  Self pairs are kept (``r = 0``): they carry the ``W(0)`` interpolation term and
    a zero gradient.
    """
    row_x = held.x[rows]
    f_rows = None if field is None else field[rows]
    v_rows = None if gradient is None else gradient[rows]
    for start, i, j, r in pair_chunks(row_x, held.x, kernel.support * h, chunk):
        m = min(chunk, len(rows) - start)
        x_ji = held.x[j] - row_x[start + i]
        r_safe = np.where(r > 0, r, 1.0)
        # grad_i W_ij = dW/dr * x_ij / r = -dW/dr * x_ji / r; zero for the self pair (x_ji = 0).
        grad_W = _scaled(-kernel.dW(r, h) / r_safe, x_ji)
        p = Pairs(m, i, j, r_safe, x_ji, held.volume[j], kernel.W(r, h), grad_W, kernel, h, params)
        if field is not None:
            p.f_i, p.f_j = f_rows[start + i], field[j]
        if gradient is not None:
            p.v_i, p.v_j = v_rows[start + i], gradient[j]
        yield start, p


def _row_sum(i, terms, m):
    if terms.ndim == 1:
        return np.bincount(i, weights=terms, minlength=m)
    return np.stack([np.bincount(i, weights=terms[:, a], minlength=m) for a in range(terms.shape[1])], axis=1)


def moments(p):
    """Per-row kernel moments of one chunk: ``sum V W``, ``sum V W x_ji``, ``sum V grad W`` and
    ``M = sum V grad_i W (x_j - x_i)^T`` (the consistency sums, and the renormalisation matrix)."""
    d = p.x_ji.shape[1]
    vw = p.vol_j * p.W
    vg = _scaled(p.vol_j, p.grad_W)
    outer = (vg[:, :, None] * p.x_ji[:, None, :]).reshape(len(p.r), d * d)
    return {"m0": _row_sum(p.i, vw, p.m), "m1": _row_sum(p.i, _scaled(vw, p.x_ji), p.m),
            "g0": _row_sum(p.i, vg, p.m), "M": _row_sum(p.i, outer, p.m).reshape(p.m, d, d)}


def evaluate(held, rows, kernel, h, params, names, field, gradient, chunk=DEFAULT_CHUNK):
    """Apply the operators ``names`` at ``rows``; also return the kernel moments.  Not collective.

    Returns ``(results, moment_sums, singular)``: ``results[name]`` is ``(m,)`` or ``(m, d)``,
    ``moment_sums`` the :func:`moments` of every row, ``singular`` a boolean mask of the rows
    where the renormalisation matrix is numerically singular.
    """
    m, d = len(rows), held.x.shape[1]
    results = {n: np.zeros((m, d)) if REGISTRY[n].exact == "gradient" else np.zeros(m) for n in names}
    sums = {"m0": np.zeros(m), "m1": np.zeros((m, d)), "g0": np.zeros((m, d)), "M": np.zeros((m, d, d))}
    for start, p in pair_stream(held, rows, kernel, h, params, field, gradient, chunk):
        console.advance(start / max(m, 1), "of the particles")
        block = slice(start, start + p.m)
        for key, value in moments(p).items():
            sums[key][block] += value
        for n in names:
            if REGISTRY[n].whole is None:
                results[n][block] += _row_sum(p.i, REGISTRY[n].pair(p), p.m)
        del p
    singular = singular_rows(sums["M"])
    # The consistency-restoring approximations share one pass over the pairs.
    from . import corrections
    grouped = [n for n in names if n in corrections.EXACT]
    if grouped:
        values, flagged = corrections.evaluate_detailed(held.x, held.volume, rows, kernel, h, field, grouped)
        for n in grouped:
            results[n] = values[n]
            singular = singular | flagged[n]
    for n in names:
        if REGISTRY[n].whole is not None and n not in corrections.EXACT:
            # A Laplacian form's own fallback rows (its small systems) are not the moment
            # matrix's: they do not make the renormalised gradient fall back (a gmls form
            # evaluated with the default h falls back everywhere).
            results[n], _ = REGISTRY[n].whole(held, rows, kernel, h, params, field)
    if "grad_renormalized" in results:
        results["grad_renormalized"] = renormalise(sums["M"], results["grad_renormalized"], singular)
    return results, sums, singular


def renormalise(M, vectors, singular):
    """``M_i^-1 v_i`` per row; rows flagged ``singular`` keep ``v_i`` (the gminus fallback)."""
    out = vectors.copy()
    ok = ~singular
    if ok.any():
        out[ok] = np.linalg.solve(M[ok], vectors[ok][:, :, None])[:, :, 0]
    return out
