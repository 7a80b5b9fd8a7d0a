"""The GMLS Laplacian: each row exact for the Laplacian of every polynomial up to a degree.

Generalized moving least squares (Mirzaei, IMA J. Numer. Anal. 32, 2012; Trask, Perego & Bochev,
SISC 39, 2017) written on the differences ``u_j - u_i``, as every form here and as LABFM (King,
Lind & Nasar, JCP 415, 2020) writes its stencils.  Over the row's own neighbours ``j`` (every
particle within the support radius ``rho = support h``, boundary particles included), with
offsets ``xi_j = (x_j - x_i) / rho`` (``|xi| <= 1``: shifted and scaled monomials), ``q`` the
monomials of degree ``1 .. k``, ``k = order + 1``, and ``omega_j`` the least-squares weight
(:func:`omega`), the row's weights are the minimum-``omega``-norm solution of the reproduction
conditions ``sum_j w_ij q(xi_j) = lap q(0)``:

    L u_i = sum_j w_ij (u_j - u_i),    w_ij = omega_j q(xi_j) . c_i,
    c_i = (Q^T Omega Q)^-1 t,          t = lap q (0) = 2 / rho^2 on xi_a^2, 0 elsewhere.

So the row reproduces the Laplacian of every polynomial of degree ``k`` exactly on any set
where ``Q`` has full rank, and is of order ``k - 1 = order`` on disordered particles (the
lattice's symmetry is not counted on).  ``c_i`` comes from a Householder QR factorisation of
``A = Omega^1/2 Q`` (``R^-1 R^-T t``), never from the normal equations; the row's conditioning
figure is the Frobenius condition ``||A||_F ||A^+||_F`` (``summary.laplacian.condition``).

Two choices make the assembled matrix one that GMRES with BoomerAMG solves (measured on
perturbed sets, eta = 0 to 0.4999, orders 2 to 6; docs/methods.md): the difference form, in
which a neighbour that nearly coincides with the row gets a weight near zero (where the form
with the row as one more point of the fit splits the central weight between them, and rows
lose their diagonal), and a truncated Gaussian weight ``omega = exp(-9 |xi|^2)``, not the SPH
kernel: with the cubic spline the stencil's Fourier symbol changes sign at high wave numbers
and the matrix has eigenvalues of the wrong sign even on a lattice.

The neighbour count rule (:func:`default_h_over_dx`): the support holds on average twice the
number of monomials with the constant, ``2 C(k + d, d)`` (2D: 20, 42, 72 for orders 2, 4, 6;
3D: 40, 112, 240), which sets ``sph.h_over_dx``'s default for ``gmls``.  Rows whose system is
rank-deficient, has fewer neighbours than monomials or a condition above
:data:`CONDITION_LIMIT` fall back to the MCG weights (counted, flagged and warned about as for
the other corrected forms).

Not symmetric and not an M-matrix (about half the off-diagonal weights are positive): GMRES.
Under the compiled engine the neighbour lists, the row solves and the weights run in
:func:`sphpoisson.compiled.gmls_neighbours`, :func:`~sphpoisson.compiled.gmls_rows` and
:func:`~sphpoisson.compiled.gmls_weights`; the numpy passes here (an SVD per row, grouped by
neighbour count) are their reference.
"""

import math
from itertools import product

import numpy as np

from .. import compiled
from ..neighbours import DEFAULT_CHUNK
from ..solver.options import BOOMERAMG_GMLS_DEFAULTS
from .pairwise import mcg
from .registry import register
from .rows import mcg_fallback, mcg_where, pairs_of_rows

ORDERS = (2, 4, 6)
DEFAULT_ORDER = 4
#: The Gaussian weight's shape: ``omega = exp(-(SHAPE |xi|)^2)`` inside the support.
SHAPE = 3.0
#: Frobenius condition of a row's scaled system above which the row falls back to MCG: the
#: weights' relative error grows like the condition times the unit round-off.
CONDITION_LIMIT = 1e10
_ROWS_PER_BLOCK = 4096       # rows per batched solve of the numpy reference


def degree(order):
    """The polynomial degree a row of ``order`` reproduces: ``order + 1``."""
    return int(order) + 1


def exponents(d, k):
    """The monomials of degree ``<= k`` in ``d`` variables, by degree then lexicographically
    (the constant first): an (M, d) int32 array of exponents."""
    rows = [e for total in range(k + 1) for e in sorted(product(range(total + 1), repeat=d), reverse=True)
            if sum(e) == total]
    return np.array(rows, dtype=np.int32).reshape(-1, d)


def laplacian_at_origin(expo):
    """``lap p(0)`` of each monomial (in the variables of ``expo``): 2 for ``xi_a^2``, else 0."""
    return np.where((expo.sum(axis=1) == 2) & (expo.max(axis=1) == 2), 2.0, 0.0)


def monomial_count(d, order):
    """The monomials of degree ``<= order + 1`` in ``d`` dimensions, the constant included."""
    return math.comb(degree(order) + d, d)


def row_exponents(d, order):
    """The monomials of a row's fit: degree ``1 .. order + 1`` (the constant is the difference
    form's own)."""
    return exponents(d, degree(order))[1:]


def neighbour_target(d, order):
    """The mean number of lattice cells (row included) the support should hold:
    twice :func:`monomial_count`."""
    return 2 * monomial_count(d, order)


def omega(q):
    """The least-squares weight at ``q = r / rho``: ``exp(-(SHAPE q)^2)``, zero beyond 1."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q <= 1.0, np.exp(-(SHAPE * q) ** 2), 0.0)


def default_h_over_dx(d, order, support):
    """``sph.h_over_dx`` whose support (``support h``) holds :func:`neighbour_target` lattice
    cells on average, rounded up to 0.01: 2D order 4 with the cubic spline (support 2h) 1.83."""
    n = neighbour_target(d, order)
    if d == 1:
        radius = n / 2.0
    elif d == 2:
        radius = math.sqrt(n / math.pi)
    else:
        radius = (3.0 * n / (4.0 * math.pi)) ** (1.0 / 3.0)
    return math.ceil(100.0 * radius / support - 1e-9) / 100.0


def monomial_values(xi, expo):
    """``p(xi)`` for offsets ``xi`` (n, d): (n, M)."""
    out = np.ones((len(xi), len(expo)))
    for a in range(expo.shape[1]):
        out *= xi[:, a:a + 1] ** expo[:, a]
    return out


def row_coefficients(ptr, xi, weight, expo, limit=CONDITION_LIMIT):
    """The numpy reference of :func:`sphpoisson.compiled.gmls_rows` (without the ``1 / rho^2``).

    Row ``k``'s points are the offsets ``xi[ptr[k]:ptr[k + 1]]`` with weights ``weight`` there.
    With the SVD ``U S V^T`` of ``A = Omega^1/2 Q``, ``c = V S^-2 V^T t`` and the condition is
    ``||S||_2 ||S^-1||_2`` (Frobenius).  Rows are grouped by their number of points and solved
    in batches.  Returns ``(coef (m, M), cond (m,), bad (m,))``.
    """
    m, n_mono = len(ptr) - 1, len(expo)
    target = laplacian_at_origin(expo)
    coef = np.zeros((m, n_mono))
    cond = np.full(m, np.inf)
    counts = np.diff(ptr)
    for n in np.unique(counts):
        if n < n_mono:
            continue
        group = np.flatnonzero(counts == n)
        for s in range(0, len(group), _ROWS_PER_BLOCK):
            rows = group[s:s + _ROWS_PER_BLOCK]
            slots = ptr[rows][:, None] + np.arange(n)
            A = monomial_values(xi[slots.ravel()], expo).reshape(len(rows), n, n_mono) * \
                np.sqrt(weight[slots])[:, :, None]
            _, sv, vt = np.linalg.svd(A, full_matrices=False)
            with np.errstate(divide="ignore", invalid="ignore"):
                cond[rows] = np.sqrt(np.sum(sv ** 2, axis=1) * np.sum(sv ** -2.0, axis=1))
                proj = np.einsum("gkm,m->gk", vt, target) / sv ** 2
                coef[rows] = np.einsum("gkm,gk->gm", vt, proj)
    bad = ~(cond <= limit)
    coef[bad] = 0.0
    return coef, cond, bad


def _neighbour_lists(chunks, g_lo, g_hi):
    """The numpy reference of :func:`sphpoisson.compiled.gmls_neighbours`: ``(ptr, nbr, dist)``."""
    row, nbr, dist = [], [], []
    for item in chunks:
        a, b, r = item[1], item[2], item[3]
        for mine, other in ((a, b), (b, a)):
            keep = (mine >= g_lo) & (mine < g_hi)
            row.append(mine[keep] - g_lo), nbr.append(other[keep]), dist.append(r[keep])
    row, nbr, dist = (np.concatenate(x) if x else np.zeros(0) for x in (row, nbr, dist))
    order = np.argsort(row, kind="stable")
    ptr = np.zeros(g_hi - g_lo + 1, dtype=np.int64)
    np.cumsum(np.bincount(row.astype(np.int64), minlength=g_hi - g_lo), out=ptr[1:])
    return ptr, nbr[order].astype(np.int32), dist[order]


class GmlsForm:
    """The GMLS weights for :func:`sphpoisson.assembly.assemble_rows` (see the module notes).

    :meth:`prepare` keeps the pairs, builds every row's neighbour list from them and solves each
    row's system (``coef``: the row's ``c_i``, by numbered index); :meth:`weights` gives
    ``V_a w_ab`` and ``V_b w_ba`` of each pair from the coefficients of rows ``a`` and ``b``.
    ``row_condition`` holds each row's conditioning figure after :meth:`prepare`.
    """

    symmetric = False
    keeps_pairs = True

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph
        self.order = int(sph.get("order") or DEFAULT_ORDER)
        self.rho = kernel.support * h
        self.expo = None
        self.row_condition = None

    def omega(self, r):
        """The least-squares weight of a point at distance ``r`` (:func:`omega`)."""
        return omega(r / self.rho)

    def _setup(self, d):
        self.expo = row_exponents(d, self.order)
        self.target = laplacian_at_origin(self.expo)

    def prepare(self, num, pairs, chunk):
        d = num.x.shape[1]
        self._setup(d)
        g_lo, g_hi = num.g_lo, num.g_hi
        self.g_lo = g_lo
        self.compiled = num.engine == "compiled"
        self.v0 = float(num.vol[0]) if num.uniform else 0.0
        kept = [item[:5] for item in pairs]
        self.coef = np.zeros((len(num.x), len(self.expo)))
        if self.compiled:
            ptr, nbr, dist = compiled.gmls_neighbours(kept, g_lo, g_hi)
            weight = self.omega(dist)
            del dist
            cond, bad = compiled.gmls_rows(ptr, nbr, weight, num.x, g_lo, self.rho, self.expo, self.target,
                                           CONDITION_LIMIT, self.coef)
        else:
            ptr, nbr, dist = _neighbour_lists(kept, g_lo, g_hi)
            rows = np.repeat(np.arange(g_lo, g_hi), np.diff(ptr))
            xi = (num.x[nbr] - num.x[rows]) / self.rho
            coef, cond, bad = row_coefficients(ptr, xi, self.omega(dist), self.expo)
            self.coef[g_lo:g_hi] = coef / (self.rho * self.rho)
        self.row_condition = cond
        self.fallback_rows = bad
        self.fallback = None
        if bad.any():
            self.fallback = np.zeros(len(num.x), dtype=bool)
            self.fallback[g_lo:g_hi] = bad
        return kept

    def weights(self, num, a, b, r, dW=None):
        weight = self.omega(r)
        if self.compiled:
            s, t = compiled.gmls_weights(a, b, weight, num.x, self.rho, num.vol, self.v0, self.coef, self.expo)
        else:
            p = monomial_values((num.x[b] - num.x[a]) / self.rho, self.expo)
            parity = np.where(self.expo.sum(axis=1) % 2, -1.0, 1.0)        # q(-xi) = (-1)^|alpha| q(xi)
            s = num.vol[a] * weight * np.einsum("pm,pm->p", p, self.coef[a])
            t = num.vol[b] * weight * np.einsum("pm,pm->p", p * parity, self.coef[b])
        if self.fallback is not None:
            mcg_fallback(self, num, self.fallback, a, b, r, s, t)
        return s, t

    def coupling_weights(self, held, rows, i, j, r):
        """``w_ij`` of row ``rows[i]`` and held particle ``j`` (not scaled by ``V_i``)."""
        xi = (held.x[j] - held.x[rows[i]]) / self.rho
        w = self.omega(r) * np.einsum("pm,pm->p", monomial_values(xi, self.expo),
                                                 self.coef[self.g_lo + np.asarray(i)])
        return mcg_where(self.fallback_rows[i], w, self.kernel, self.h, self.sph, r, held.volume[j])

    def apply(self, held, rows, field, chunk=DEFAULT_CHUNK):
        """The Laplacian of ``field`` at ``rows`` from their full neighbourhoods (the numpy
        passes), and the rows that fell back to MCG.  Not collective."""
        d = held.x.shape[1]
        self._setup(d)
        row, nbr, dist = [], [], []
        for start, m, i, j, r, x_ij, e, g in pairs_of_rows(held, rows, self.kernel, self.h, chunk):
            row.append(start + i), nbr.append(j), dist.append(r)
        row, nbr, dist = (np.concatenate(x) for x in (row, nbr, dist))
        order = np.argsort(row, kind="stable")
        row, nbr, dist = row[order], nbr[order], dist[order]
        ptr = np.zeros(len(rows) + 1, dtype=np.int64)
        np.cumsum(np.bincount(row, minlength=len(rows)), out=ptr[1:])
        xi = (held.x[nbr] - held.x[rows][row]) / self.rho
        weight = self.omega(dist)
        coef, _, bad = row_coefficients(ptr, xi, weight, self.expo)
        w = weight * np.einsum("pm,pm->p", monomial_values(xi, self.expo), coef[row]) / (self.rho * self.rho)
        w = mcg_where(bad[row], w, self.kernel, self.h, self.sph, dist, held.volume[nbr])
        out = np.bincount(row, weights=w * (field[nbr] - field[rows][row]), minlength=len(rows))
        return out, bad


register("gmls", mcg, False,
         "generalized moving least squares, exact for the Laplacian of every polynomial of degree sph.order + 1 "
         "(order 2, 4 or 6 on any particle set; non-symmetric: GMRES)",
         kind="corrected", assembler=GmlsForm, amg=BOOMERAMG_GMLS_DEFAULTS, pc_drop=0.0)
