"""Laplacians from a small moment system per particle: FPM (MSPH), CSPM, inverse kernel.

Each writes ``L u_i = sum_j w_ij (u_j - u_i)`` with

    w_ij = V_j sum_c g_ic psi_c(xi),        xi = x_j - x_i,

for a few *test functions* ``psi_c`` of the pair (kernel derivatives, or the kernel times
polynomials), and per-row coefficients ``g_i`` from the moments of the test functions against
the Taylor monomials ``m_k`` of ``u_j - u_i``:

    M_i[c, k] = sum_j V_j psi_c(xi) m_k(xi).

Lengths are in units of the support radius ``rho`` (``xi / rho`` at most 1), so the systems
have O(1) entries at any ``h``.  The forms (``sph.laplacian``; docs/guide/theory.md
§5.2, §5.3, §5.4):

* ``fpm`` - the second-order Finite Particle Method (MSPH, Zhang & Batra 2004): test functions
  ``d_a W`` and ``d_a d_b W``, monomials ``xi_a`` and ``xi_a xi_b``; ``g_i = M_i^-T t`` with
  ``t = lap m`` (2 for ``xi_a^2``, 0 otherwise), so the row is exact for every quadratic on
  any particle set with enough neighbours (a 5x5 system in 2D, 9x9 in 3D).
* ``cspm`` - the CSPM second derivative (Chen & Beraun 2000) on the same moments, per
  direction: ``f_aa = [sum V (f_j - f_i) d_aa W - f_b C_ab] / E_a`` with the CSPM gradient
  ``f_b = sum V (f_j - f_i) d_b W / D_b``, ``D_b = M[d_b W, xi_b]``, ``C_ab = M[d_aa W, xi_b]``,
  ``E_a = M[d_aa W, xi_a^2] / 2``: the off-diagonal moments are neglected, so it is exact on
  lattice interiors only (zeroth-order consistent; Korzilius et al. 2017).
* ``inverse_kernel`` - the Laplacian of the inverse-kernel fit of :mod:`sphpoisson.operators.corrections`
  (our reconstruction): test functions ``W p`` and monomials ``p = (1, xi, |xi|^2)``, ``M_i`` the
  symmetric moment matrix (self pair included), ``lap f_i = 2d c_2 / rho^2`` with
  ``c = M_i^-1 sum_j V_j W p f_j``; exact for ``span{1, x, |x|^2}`` on any set.

Rows whose system is singular to working precision (``cond(M) > SINGULAR_CONDITION`` by SVD, a
CSPM normalisation ``<= 0``, anything not finite) fall back to the MCG weights and are counted
and flagged.  In the assembly every unordered pair is visited once: a pair adds to the moments
of both its rows (``xi -> -xi`` for the second: a test function or monomial of odd parity changes
sign), and both rows' weights come from one evaluation.
"""

import numpy as np

from ..assembly import pair_sides
from ..batched import SINGULAR_CONDITION
from ..neighbours import DEFAULT_CHUNK, pair_chunks
from .pairwise import mcg
from .registry import register
from .rows import PAIR_BLOCK, mcg_fallback, mcg_where


def _sym(d):
    return [(a, b) for a in range(d) for b in range(a, d)]


class _Pairs:
    """Pair quantities from the row's side: ``xi`` (d columns, in units of ``rho``), ``r``."""

    def __init__(self, kernel, h, r, xi, dW=None):
        self.kernel, self.h, self.r, self.xi = kernel, h, r, xi
        self.rho = kernel.support * h
        self._dW = dW                    # dW/dr at r where the caller has it already

    def dW(self):            # dW/dr times rho (units: W / rho^0 per unit xi)
        return (self.kernel.dW(self.r, self.h) if self._dW is None else self._dW) * self.rho

    def d2W(self):
        return self.kernel.d2W(self.r, self.h) * self.rho * self.rho

    def W(self):
        return self.kernel.W(self.r, self.h)


class MomentForm:
    """A Laplacian of this module (see the module notes): ``tests`` and ``monomials`` give
    ``(array, parity)`` lists of a chunk of pairs, :meth:`coefficients` the row coefficients from
    the moments.  Subclasses set ``name``."""

    symmetric = False
    keeps_pairs = True

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph
        self.rho = kernel.support * h

    # --- what a form defines -------------------------------------------------------------
    def tests(self, p):
        raise NotImplementedError

    def monomials(self, p):
        raise NotImplementedError

    def self_moments(self, d):
        """The self pair's moments per unit volume (K x K), or None where they vanish."""
        return None

    def coefficients(self, M, d):
        """``(g, bad)``: coefficients (m, K) and singular rows of the moment stacks (m, K, K)."""
        raise NotImplementedError

    # --- shared machinery -----------------------------------------------------------------
    def _pairs(self, r, xi, dW=None):
        return _Pairs(self.kernel, self.h, r, [x / self.rho for x in xi], dW)

    def _accumulate(self, M, lo, n, i, vol_j, r, xi, sign):
        """``M[lo + i] += V_j psi_c m_k`` for pairs seen from rows ``lo + i`` (``xi`` their
        displacements, negated when ``sign = -1``)."""
        for s in range(0, len(i), PAIR_BLOCK):
            t = slice(s, s + PAIR_BLOCK)
            p = self._pairs(r[t], [x[t] for x in xi])
            tests, monos = self.tests(p), self.monomials(p)
            for c, (psi, par_c) in enumerate(tests):
                vpsi = vol_j[t] * psi
                for k, (mono, par_k) in enumerate(monos):
                    w = np.bincount(i[t], weights=vpsi * mono, minlength=n)
                    if sign < 0 and (par_c + par_k) % 2:
                        M[lo:lo + n, c, k] -= w
                    else:
                        M[lo:lo + n, c, k] += w

    def _finish(self, M, vol_rows, d):
        selfm = self.self_moments(d)
        if selfm is not None:
            M += vol_rows[:, None, None] * selfm
        g, bad = self.coefficients(M, d)
        bad |= ~np.all(np.isfinite(g), axis=1)
        g[bad] = 0.0
        return g, bad

    def _weights(self, g_rows, r, xi, vol_j, sign=1.0, dW=None):
        """``w_ij = V_j sum_c g_c psi_c`` of pairs seen from their rows (``xi`` negated by ``sign``)."""
        out = np.zeros(len(r))
        p = self._pairs(r, xi, dW)
        for c, (psi, par) in enumerate(self.tests(p)):
            if sign < 0 and par % 2:
                out -= g_rows[c] * psi
            else:
                out += g_rows[c] * psi
        out *= vol_j
        return out

    # --- the assembly (sphpoisson.assembly.assemble_rows) -----------------------------------
    def prepare(self, num, pairs, chunk):
        d = num.x.shape[1]
        g_lo, g_hi = num.g_lo, num.g_hi
        self.cols = [np.ascontiguousarray(num.x[:, k]) for k in range(d)]
        m = g_hi - g_lo
        K = len(self.tests(self._pairs(np.ones(1), [np.zeros(1)] * d)))
        M = np.zeros((m, K, K))
        kept, later = [], []
        for start, a, b, r, sides in pair_sides(num, pairs, chunk, kept, later):
            xi = [col[b] - col[a] for col in self.cols]          # from row a to its neighbour b
            lo, n, sa, sb = sides.lo, sides.n, sides.a_rows, sides.b_near
            self._accumulate(M, lo, n, a[sa] - (g_lo + lo), num.vol[b[sa]], r[sa], [x[sa] for x in xi], 1.0)
            # Row b seen from b: xi -> -xi.
            self._accumulate(M, lo, n, b[sb] - (g_lo + lo), num.vol[a[sb]], r[sb], [x[sb] for x in xi], -1.0)
        if later:
            ib, a, r = (np.concatenate(x) for x in zip(*later))
            del later
            self._accumulate(M, 0, m, ib, num.vol[a], r, [col[a] - col[ib + g_lo] for col in self.cols], 1.0)
        g, bad = self._finish(M, num.vol[g_lo:g_hi], d)
        del M
        n_held = len(num.x)
        self.g = []
        for c in range(g.shape[1]):
            col = np.zeros(n_held)
            col[g_lo:g_hi] = g[:, c]
            self.g.append(col)
        self.fallback_rows = bad
        self._fallback = np.zeros(n_held, dtype=bool)
        self._fallback[g_lo:g_hi] = bad
        self.g_lo = g_lo
        return kept

    def weights(self, num, a, b, r, dW=None):
        xi = [col[b] - col[a] for col in self.cols]
        vol_a, vol_b = num.vol[a], num.vol[b]
        if dW is None:
            dW = self.kernel.dW(r, self.h)                # one evaluation for both rows
        s = self._weights([g[a] for g in self.g], r, xi, vol_b, dW=dW) * vol_a
        t = self._weights([g[b] for g in self.g], r, xi, vol_a, -1.0, dW=dW) * vol_b
        mcg_fallback(self, num, self._fallback, a, b, r, s, t)
        return s, t

    def coupling_weights(self, held, rows, i, j, r):
        """``w_ij`` of row ``rows[i]`` and held particle ``j`` (not scaled by ``V_i``)."""
        xi = [held.x[j, k] - held.x[rows[i], k] for k in range(held.x.shape[1])]
        w = self._weights([g[self.g_lo + i] for g in self.g], r, xi, held.volume[j])
        return mcg_where(self.fallback_rows[i], w, self.kernel, self.h, self.sph, r, held.volume[j])

    # --- operator evaluation (every neighbour of a row seen from the row) ---------------------
    def row_coefficients(self, held, rows, chunk=DEFAULT_CHUNK):
        """``(g, bad)`` of ``rows`` from their full neighbourhoods (ordered pairs: the operators
        task, and the reference the assembly is tested against).  Not collective."""
        d = held.x.shape[1]
        m = len(rows)
        row_x = held.x[rows]
        K = len(self.tests(self._pairs(np.ones(1), [np.zeros(1)] * d)))
        M = np.zeros((m, K, K))
        for start, i, j, r in pair_chunks(row_x, held.x, self.kernel.support * self.h, chunk):
            keep = r > 0
            i, j, r = i[keep], j[keep], r[keep]
            xi = [held.x[j, k] - row_x[start + i, k] for k in range(d)]
            self._accumulate(M, start, min(chunk, m - start), i, held.volume[j], r, xi, 1.0)
        return self._finish(M, held.volume[rows], d)

    def pair_weights(self, g_rows, r, xi, vol_j):
        """``w_ij`` of pairs seen from their rows with coefficients ``g_rows`` (K arrays)."""
        return self._weights(g_rows, r, xi, vol_j)

    def apply(self, held, rows, field, chunk=DEFAULT_CHUNK):
        """The Laplacian of ``field`` at ``rows`` and the fallback rows.  Not collective."""
        d = held.x.shape[1]
        m = len(rows)
        row_x = held.x[rows]
        g, bad = self.row_coefficients(held, rows, chunk)
        out = np.zeros(m)
        f_rows = field[rows]
        for start, i, j, r in pair_chunks(row_x, held.x, self.kernel.support * self.h, chunk):
            keep = r > 0
            i, j, r = i[keep], j[keep], r[keep]
            rr = start + i
            xi = [held.x[j, k] - row_x[rr, k] for k in range(d)]
            w = mcg_where(bad[rr], self._weights([g[rr, c] for c in range(g.shape[1])], r, xi, held.volume[j]),
                          self.kernel, self.h, self.sph, r, held.volume[j])
            n = min(chunk, m - start)
            out[start:start + n] += np.bincount(i, weights=w * (field[j] - f_rows[rr]), minlength=n)
        return out, bad


def _svd_singular(M):
    if not len(M):
        return np.zeros(0, dtype=bool)
    with np.errstate(all="ignore"):
        s = np.linalg.svd(np.where(np.isfinite(M), M, 0.0), compute_uv=False)
        return ~np.all(np.isfinite(M.reshape(len(M), -1)), axis=1) | ~(s[:, -1] > s[:, 0] / SINGULAR_CONDITION)


def _solve_transposed(M, t):
    """``g = M^-T t`` for the regular rows; ``(g, bad)``."""
    bad = _svd_singular(M)
    g = np.zeros((len(M), M.shape[1]))
    ok = ~bad
    if ok.any():
        g[ok] = np.linalg.solve(np.swapaxes(M[ok], 1, 2), np.broadcast_to(t, (int(ok.sum()), len(t)))[:, :, None])[:, :, 0]
    return g, bad


class _DerivativeTests(MomentForm):
    """Test functions ``d_a W`` (odd) and ``d_a d_b W`` (even, a <= b); monomials ``xi_a`` and
    ``xi_a xi_b`` (a <= b): the moments of FPM and CSPM."""

    def tests(self, p):
        d = len(p.xi)
        r = p.r / p.rho
        dW, d2W = p.dW(), p.d2W()
        with np.errstate(all="ignore"):
            f1 = np.where(r > 0, dW / r, 0.0)          # (dW/dr) / r in units of rho
        e = [x / np.where(r > 0, r, 1.0) for x in p.xi]
        out = [(dW * e[a], 1) for a in range(d)]
        for a, b in _sym(d):
            hess = (d2W - f1) * e[a] * e[b] + (f1 if a == b else 0.0)
            out.append((hess, 0))
        return out

    def monomials(self, p):
        d = len(p.xi)
        return [(p.xi[a], 1) for a in range(d)] + [(p.xi[a] * p.xi[b], 0) for a, b in _sym(d)]


class FPMForm(_DerivativeTests):
    name = "fpm"

    def coefficients(self, M, d):
        # t = lap m per unit rho^2: 2 for xi_a^2, 0 otherwise; the rows of lap are per rho^2.
        t = np.array([0.0] * d + [2.0 if a == b else 0.0 for a, b in _sym(d)]) / self.rho ** 2
        return _solve_transposed(M, t)


class CSPMForm(_DerivativeTests):
    name = "cspm"

    def coefficients(self, M, d):
        pairs = _sym(d)
        m = len(M)
        g = np.zeros((m, M.shape[1]))
        with np.errstate(all="ignore"):
            D = np.stack([M[:, b, b] for b in range(d)], axis=1)                       # M[d_b W, xi_b]
            hess = [d + pairs.index((a, a)) for a in range(d)]
            E = np.stack([0.5 * M[:, hess[a], d + pairs.index((a, a))] for a in range(d)], axis=1)
            # Continuum values: D_b = int xi_b d_b W = -1 (by parts), E_a = 1.
            bad = ~(np.all(D < 0, axis=1) & np.all(E > 0, axis=1))
            for a in range(d):
                g[:, hess[a]] = 1.0 / E[:, a]
                for b in range(d):
                    g[:, b] -= M[:, hess[a], b] / (E[:, a] * D[:, b])          # C_ab / (E_a D_b)
        g /= self.rho ** 2
        return g, bad | ~np.all(np.isfinite(g), axis=1)


class InverseKernelForm(MomentForm):
    name = "inverse_kernel"

    def tests(self, p):
        W = p.W()
        return [(W * mono, par) for mono, par in self.monomials(p)]

    def monomials(self, p):
        d = len(p.xi)
        return [(np.ones_like(p.r), 0)] + [(p.xi[a], 1) for a in range(d)] + \
            [(sum(x * x for x in p.xi), 0)]

    def self_moments(self, d):
        S = np.zeros((d + 2, d + 2))
        S[0, 0] = float(self.kernel.W(np.zeros(1), self.h)[0])      # the self pair: W(0), xi = 0
        return S

    def coefficients(self, M, d):
        t = np.zeros(d + 2)
        t[-1] = 2.0 * d / self.rho ** 2
        return _solve_transposed(M, t)           # M is symmetric


register("fpm", mcg, False, "second-order FPM (MSPH): derivative test functions, exact for every quadratic "
         "on any set (GMRES)", kind="corrected", assembler=FPMForm)
register("cspm", mcg, False, "CSPM second derivatives (Chen & Beraun 2000), per-direction normalisation: "
         "exact on lattice interiors only (GMRES)", kind="corrected", assembler=CSPMForm)
register("inverse_kernel", mcg, False, "Laplacian of the inverse-kernel fit (1, x, |x|^2; our reconstruction): "
         "exact for span{1, x, |x|^2} (GMRES)", kind="corrected", assembler=InverseKernelForm)
