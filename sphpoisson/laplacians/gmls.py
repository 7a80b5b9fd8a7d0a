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
perturbed sets, eta = 0 to 0.4999, orders 2 to 6; docs/results/gmls.md): the difference form, in which
a neighbour that nearly coincides with the row gets a weight near zero (where the form with the
row as one more point of the fit splits the central weight between them, and rows lose their
diagonal), and fits on each row's nearest neighbours (below).  The weight is a truncated
Gaussian ``omega = exp(-9 |xi|^2)``, not the SPH kernel (the kernel sets only the search radius).

The neighbour count rule (:func:`default_h_over_dx`): a row fits on its :func:`nearest_count`
nearest neighbours, twice the number of monomials with the constant less the row,
``2 C(k + d, d) - 1`` (2D: 19, 41, 71 for orders 2, 4, 6; 3D: 39, 111, 239), found within a
search radius :func:`reach_factor` times the radius of a ball of that many lattice cells, which
sets ``sph.h_over_dx``'s default for ``gmls``.  Rows whose system is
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
    """The mean number of lattice cells (row included) a row's fit should hold: twice
    :func:`monomial_count`."""
    return 2 * monomial_count(d, order)


def nearest_count(d, order):
    """The neighbours within a row's fit radius: :func:`neighbour_target` less the row."""
    return neighbour_target(d, order) - 1


#: A row fitted under a Neumann flux takes this many times :func:`nearest_count` neighbours: its
#: fit is one-sided, and with the usual count rows a fraction of a spacing from the wall at
#: eta = 0.4999 had negative diagonals, GMRES + BoomerAMG needing 21-163 iterations from 32^2 to
#: 256^2 on a mixed box; with 1.5 times as many 20-30 (at eta = 0.3: 14-16; 1.25 times: 26-43,
#: every neighbour within the search radius: 17-39).
CONSTRAINED_WIDENING = 1.5


def constrained_count(d, order):
    """The neighbours of a row fitted under a Neumann flux (:data:`CONSTRAINED_WIDENING`)."""
    return int(CONSTRAINED_WIDENING * nearest_count(d, order))


def reach_factor(d):
    """``2^(1/d)``: the search radius over the interior rows' fit radius.  A half ball of the
    search radius holds as many cells as a whole ball of the fit radius, so a row next to a wall
    can widen its fit until it has its neighbours."""
    return 2.0 ** (1.0 / d)


def default_h_over_dx(d, order, support):
    """``sph.h_over_dx`` whose support (``support h``, the search radius) is
    :func:`reach_factor` times the radius of a ball of :func:`neighbour_target` lattice cells,
    rounded up to 0.01: 2D order 4 with the cubic spline (support 2h) 2.59."""
    n = neighbour_target(d, order)
    if d == 1:
        radius = n / 2.0
    elif d == 2:
        radius = math.sqrt(n / math.pi)
    else:
        radius = (3.0 * n / (4.0 * math.pi)) ** (1.0 / 3.0)
    return math.ceil(100.0 * reach_factor(d) * radius / support - 1e-9) / 100.0


def omega(q):
    """The least-squares weight at ``q = r / rho``: ``exp(-(SHAPE q)^2)``, zero beyond 1."""
    q = np.asarray(q, dtype=np.float64)
    return np.where(q <= 1.0, np.exp(-(SHAPE * q) ** 2), 0.0)


def monomial_values(xi, expo):
    """``p(xi)`` for offsets ``xi`` (n, d): (n, M)."""
    out = np.ones((len(xi), len(expo)))
    for a in range(expo.shape[1]):
        out *= xi[:, a:a + 1] ** expo[:, a]
    return out


def fit_radius(ptr, dist, nearest, reach):
    """Each row's fit radius: the distance of its ``nearest``-th neighbour (``dist[ptr[k]:
    ptr[k + 1]]``; ``nearest`` one count or one per row), at most ``reach`` (and ``reach`` for a
    row with fewer neighbours)."""
    m = len(ptr) - 1
    counts = np.diff(ptr)
    nearest = np.broadcast_to(np.asarray(nearest, dtype=np.int64), (m,))
    radius = np.full(m, float(reach))
    enough = np.flatnonzero(counts >= nearest)
    if len(enough):
        row = np.repeat(np.arange(m), counts)
        order = np.lexsort((dist, row))                  # by row, then by distance
        radius[enough] = np.minimum(dist[order][ptr[enough] + nearest[enough] - 1], reach)
    return radius


def normal_derivatives(xi, normal, expo):
    """``n . grad q(xi)`` of every monomial for points ``xi`` and directions ``normal`` (n, d): (n, M)."""
    out = np.zeros((len(xi), len(expo)))
    for a in range(expo.shape[1]):
        lowered = expo.copy()
        lowered[:, a] = np.maximum(lowered[:, a] - 1, 0)
        out += normal[:, a:a + 1] * expo[:, a] * monomial_values(xi, lowered)
    return out


def row_fits(ptr, offsets, dist, radius, expo, limit=CONDITION_LIMIT, foot=None, normal=None):
    """The numpy reference of :func:`sphpoisson.compiled.gmls_rows`.

    Row ``k``'s points are its neighbours within ``radius[k]`` (offsets ``x_j - x_i`` and
    distances at ``ptr[k]:ptr[k + 1]``), scaled by it and weighted :func:`omega`.  With the SVD
    ``U S V^T`` of ``A = Omega^1/2 Q``, ``c = V S^-2 V^T t / rho^2`` and the condition is
    ``||S||_2 ||S^-1||_2`` (Frobenius).  A row whose ``foot`` (offset of its nearest Neumann wall
    point, NaN for none) lies within its radius fits under the flux constraint (``normal`` there;
    see :func:`sphpoisson.compiled.gmls_rows`).  Rows are grouped by their number of points and
    solved in batches.  Returns ``(coef (m, M), cond (m,), bad (m,), flux_weight (m,))``.
    """
    m, n_mono = len(ptr) - 1, len(expo)
    target = laplacian_at_origin(expo)
    row = np.repeat(np.arange(m), np.diff(ptr))
    inside = dist <= radius[row]
    row, offsets, dist = row[inside], offsets[inside], dist[inside]
    counts = np.bincount(row, minlength=m)
    start = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(counts, out=start[1:])
    xi = offsets / radius[row][:, None]
    weight = omega(dist / radius[row])
    coef = np.zeros((m, n_mono))
    cond = np.full(m, np.inf)
    flux_weight = np.zeros(m)
    fxi = np.full((m, offsets.shape[1]), np.nan) if foot is None else foot / radius[:, None]
    with np.errstate(invalid="ignore"):
        constrained = np.sum(fxi ** 2, axis=1) <= 1.0
    g = np.zeros((m, n_mono))
    if constrained.any():
        g[constrained] = normal_derivatives(fxi[constrained], normal[constrained], expo)
    for n in np.unique(counts):
        if n < n_mono:
            continue
        group = np.flatnonzero(counts == n)
        for s in range(0, len(group), _ROWS_PER_BLOCK):
            rows = group[s:s + _ROWS_PER_BLOCK]
            slots = start[rows][:, None] + np.arange(n)
            A = monomial_values(xi[slots.ravel()], expo).reshape(len(rows), n, n_mono) * \
                np.sqrt(weight[slots])[:, :, None]
            _, sv, vt = np.linalg.svd(A, full_matrices=False)
            with np.errstate(divide="ignore", invalid="ignore"):
                cond[rows] = np.sqrt(np.sum(sv ** 2, axis=1) * np.sum(sv ** -2.0, axis=1))
                # (A^T A)^-1 v = V S^-2 V^T v, for t and for the constraints' g.
                c = np.einsum("gkm,gk->gm", vt, np.einsum("gkm,m->gk", vt, target) / sv ** 2)
                e = np.einsum("gkm,gk->gm", vt, np.einsum("gkm,gm->gk", vt, g[rows]) / sv ** 2)
                f = np.where(constrained[rows], np.einsum("gm,gm->g", c, g[rows]) / np.einsum("gm,gm->g", g[rows], e),
                             0.0)
            coef[rows] = (c - f[:, None] * e) / radius[rows, None] ** 2
            flux_weight[rows] = f / radius[rows]
    bad = ~(cond <= limit) | ~np.isfinite(flux_weight)
    coef[bad] = 0.0
    flux_weight[bad] = 0.0
    return coef, cond, bad, flux_weight


def row_weights(x_row, x_nbr, r, radius, coef, expo):
    """``w_ij = omega(r / rho_i) q((x_j - x_i) / rho_i) . c_i`` of pairs seen from their row ``i``
    (``radius``, ``coef``: the row's; zero beyond ``rho_i``)."""
    q = monomial_values((x_nbr - x_row) / radius[:, None], expo)
    return omega(r / radius) * np.einsum("pm,pm->p", q, coef)


def _by_row(m, row, nbr, dist, order):
    """``(ptr, nbr, dist)`` of the entries ``(row, nbr, dist)`` of rows ``0 .. m - 1`` put in the
    permutation ``order`` (which must sort them by row)."""
    ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.bincount(row.astype(np.int64), minlength=m), out=ptr[1:])
    return ptr, nbr[order].astype(np.int32), dist[order]


def _neighbour_lists(chunks, g_lo, g_hi):
    """The numpy reference of :func:`sphpoisson.compiled.gmls_neighbours`: ``(ptr, nbr, dist)``."""
    row, nbr, dist = [], [], []
    for item in chunks:
        a, b, r = item[1], item[2], item[3]
        for mine, other in ((a, b), (b, a)):
            keep = (mine >= g_lo) & (mine < g_hi)
            row.append(mine[keep] - g_lo), nbr.append(other[keep]), dist.append(r[keep])
    row, nbr, dist = (np.concatenate(x) if x else np.zeros(0) for x in (row, nbr, dist))
    return _by_row(g_hi - g_lo, row, nbr, dist, np.argsort(row, kind="stable"))


class GmlsForm:
    """The GMLS weights for :func:`sphpoisson.assembly.assemble_rows` (see the module notes).

    :meth:`prepare` builds every row's neighbour list from the pairs (all within the search
    radius ``support h``), fits each row (its radius ``rho_i``, its coefficients ``c_i``, by
    numbered index) and keeps the pairs within the fit radius of one of their rows;
    :meth:`weights` gives ``V_a w_ab`` and ``V_b w_ba`` of each pair from the fits of rows ``a``
    and ``b``.  ``row_condition`` holds each row's conditioning figure after :meth:`prepare`.
    """

    symmetric = False
    keeps_pairs = True

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph
        self.order = int(sph.get("order") or DEFAULT_ORDER)
        self.reach = kernel.support * h
        self.expo = None
        self.row_condition = None
        self.neumann = None
        self.source_shift = self.flux_weight = None

    @staticmethod
    def companion_h(h, d):
        """The smoothing length of a low-order companion of the same neighbours
        (``solver.pc_matrix``): its support the interior rows' fit radius."""
        return h / reach_factor(d)

    def constrain(self, foot, normal, flux):
        """Fit the rows near a Neumann wall under its flux: ``foot`` (rows x d) the offset from
        each row to its nearest Neumann wall point (NaN rows: none), ``normal`` the outward
        normal there, ``flux`` the condition's ``du/dn``.  The rows whose foot lies within their
        fit then carry ``flux_weight * flux`` in ``source_shift`` after :meth:`prepare`
        (``L u_i + flux_weight_i q_i = f_i``)."""
        self.neumann = (np.ascontiguousarray(foot, dtype=np.float64), np.ascontiguousarray(normal, dtype=np.float64),
                        np.asarray(flux, dtype=np.float64))

    def _setup(self, d):
        self.expo = row_exponents(d, self.order)
        self.target = laplacian_at_origin(self.expo)
        self.nearest = nearest_count(d, self.order)
        self.nearest_constrained = constrained_count(d, self.order)

    def prepare(self, num, pairs, chunk):
        d = num.x.shape[1]
        self._setup(d)
        g_lo, g_hi = num.g_lo, num.g_hi
        self.g_lo = g_lo
        self.compiled = num.engine == "compiled"
        self.v0 = float(num.vol[0]) if num.uniform else 0.0
        kept = [item[:5] for item in pairs]
        self.coef = np.zeros((len(num.x), len(self.expo)))
        self.radius = np.zeros(len(num.x))
        foot, normal, flux = self.neumann if self.neumann is not None else (None, None, None)
        if self.compiled:
            ptr, nbr, dist = compiled.gmls_neighbours(kept, g_lo, g_hi)
            cond, bad, flux_weight = compiled.gmls_rows(ptr, nbr, dist, num.x, g_lo, self.nearest, self.reach, SHAPE,
                                                        self.expo, self.target, CONDITION_LIMIT, self.coef, self.radius,
                                                        foot, normal, self.nearest_constrained)
        else:
            ptr, nbr, dist = _neighbour_lists(kept, g_lo, g_hi)
            rows = np.repeat(np.arange(g_lo, g_hi), np.diff(ptr))
            nearest = self.nearest if foot is None else \
                np.where(np.isfinite(foot[:, 0]), self.nearest_constrained, self.nearest)
            radius = fit_radius(ptr, dist, nearest, self.reach)
            coef, cond, bad, flux_weight = row_fits(ptr, num.x[nbr] - num.x[rows], dist, radius, self.expo,
                                                    foot=foot, normal=normal)
            self.coef[g_lo:g_hi] = coef
            self.radius[g_lo:g_hi] = radius
        del ptr, nbr, dist
        self.source_shift = flux_weight * flux if flux is not None else None
        self.flux_weight = flux_weight if flux is not None else None
        self.row_condition = cond
        self.fallback_rows = bad
        self.fallback = None
        if bad.any():
            self.fallback = np.zeros(len(num.x), dtype=bool)
            self.fallback[g_lo:g_hi] = bad
            self.radius[g_lo:g_hi][bad] = self.reach       # MCG's weights reach the whole support
        return [self._within_fits(item) for item in kept]

    def _within_fits(self, item):
        """A chunk of pairs without those beyond the fit radius of both their rows."""
        start, a, b, r, n_in = item
        keep = r <= np.maximum(self.radius[a], self.radius[b])
        if keep.all():
            return item
        return start, a[keep], b[keep], r[keep], int(np.count_nonzero(keep[:n_in]))

    def weights(self, num, a, b, r, dW=None):
        if self.compiled:
            s, t = compiled.gmls_weights(a, b, r, num.x, self.radius, SHAPE, num.vol, self.v0, self.coef, self.expo)
        else:
            s, t = (num.vol[i] * self._row_weights(num.x, i, j, r) for i, j in ((a, b), (b, a)))
        if self.fallback is not None:
            mcg_fallback(self, num, self.fallback, a, b, r, s, t)
        return s, t

    def _row_weights(self, x, i, j, r):
        """``w_ij`` of pairs seen from ``i`` (numbered), zero where ``i`` is no row."""
        w = np.zeros(len(r))
        mine = np.flatnonzero((self.radius[i] > 0) & (r <= self.radius[i]))
        w[mine] = row_weights(x[i[mine]], x[j[mine]], r[mine], self.radius[i[mine]], self.coef[i[mine]], self.expo)
        return w

    def coupling_weights(self, held, rows, i, j, r):
        """``w_ij`` of row ``rows[i]`` and held particle ``j`` (not scaled by ``V_i``)."""
        k = self.g_lo + np.asarray(i)
        rho = self.radius[k]
        w = np.where(r <= rho, row_weights(held.x[rows[i]], held.x[j], r, rho, self.coef[k], self.expo), 0.0)
        return mcg_where(self.fallback_rows[i], w, self.kernel, self.h, self.sph, r, held.volume[j])

    def apply(self, held, rows, field, chunk=DEFAULT_CHUNK):
        """The Laplacian of ``field`` at ``rows`` from their full neighbourhoods (the numpy
        passes), and the rows that fell back to MCG.  Not collective."""
        self._setup(held.x.shape[1])
        row, nbr, dist = [], [], []
        for start, m, i, j, r, x_ij, e, g in pairs_of_rows(held, rows, self.kernel, self.h, chunk):
            row.append(start + i), nbr.append(j), dist.append(r)
        row, nbr, dist = (np.concatenate(x) for x in (row, nbr, dist))
        # Each row's neighbours by particle id: the fits' round-off then does not depend on the
        # held order, i.e. on the rank count (rows with few neighbours are ill-conditioned).
        order = np.lexsort((held.gid[nbr], row))
        row = row[order]
        ptr, nbr, dist = _by_row(len(rows), row, nbr, dist, order)
        x_rows = held.x[rows]
        radius = fit_radius(ptr, dist, self.nearest, self.reach)
        coef, _, bad, _ = row_fits(ptr, held.x[nbr] - x_rows[row], dist, radius, self.expo)
        w = np.where(dist <= radius[row], row_weights(x_rows[row], held.x[nbr], dist, radius[row], coef[row],
                                                       self.expo), 0.0)
        w = mcg_where(bad[row], w, self.kernel, self.h, self.sph, dist, held.volume[nbr])
        out = np.bincount(row, weights=w * (field[nbr] - field[rows][row]), minlength=len(rows))
        return out, bad


register("gmls", mcg, False,
         "generalized moving least squares, exact for the Laplacian of every polynomial of degree sph.order + 1 "
         "(order 2, 4 or 6 on any particle set; non-symmetric: GMRES)",
         kind="corrected", assembler=GmlsForm, amg=BOOMERAMG_GMLS_DEFAULTS, pc_drop=0.0)
