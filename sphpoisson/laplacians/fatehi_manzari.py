"""The Fatehi-Manzari Laplacian, whose weights depend on per-particle moment tensors.

It is written, like the pair forms of :mod:`sphpoisson.laplacians.pairwise`, as
``L u_i = sum_k w_ik (u_k - u_i)``, but ``w_ik`` needs tensors of row ``i`` first: one pass over
the pairs accumulates the moments, batched small solves give the tensors, a second pass gives
the weights.  Notation of docs/guide/theory.md §1: ``x_ij = x_i - x_j``, ``e = x_ij / r``,
``g_ij = grad_i W_ij = (dW/dr) e``.

* ``fatehi_manzari`` (Fatehi & Manzari 2011; docs/guide/theory.md
  §5.1): ``lap_i = B_i : sum_j 2 V_j (e ⊗ g_ij) [(f_i - f_j)/r - e . G_i]`` with ``G_i`` the
  renormalised gradient ``L_i sum_k V_k (f_k - f_i) g_ik`` and ``B_i`` the symmetric tensor that
  makes the operator exact for every quadratic on any particle set:
  ``sum_op B_op A_opmn = -delta_mn`` with ``A_opmn = sum_j V_j e_o g_p (r e_m e_n + e_a T_amn)``,
  ``T_amn = sum_j V_j (L_i g_ij)_a x_ij,m x_ij,n``.  Expanding ``G_i`` gives a one-ring row,
  ``w_ik = -beta_ik / r_ik - V_k gamma_i . (L_i g_ik)`` with ``beta_ij = 2 V_j e . B_i g_ij`` and
  ``gamma_i = sum_j beta_ij e_ij``.  Not symmetric: GMRES.

  In the Poisson assembly (:class:`FatehiManzariForm`, plugged into
  :func:`sphpoisson.assembly.assemble_rows`) every unordered pair is found once: the first pass
  sums the moments of both its rows and keeps the pairs, the assembly replays them and evaluates
  both rows' weights from their tensors.  ``scripts/bench`` measures it at one million unknowns.

Rows whose small systems are singular to working precision (condition estimate
``||M||_F^k / |det M|`` above :data:`SINGULAR_CONDITION`: too few neighbours, a lone particle of a
chaotic set), or whose Fatehi-Manzari matrix cancels to round-off (``||C||`` below
:data:`CANCELLED` times the norm of its ``R`` part: a particle with two neighbours in 2D, where
every entry of ``C`` is ~1e-16 and the condition test, being scale-free, sees nothing), fall back
to the MCG weights; they are counted and flagged (``fallback`` rows).
"""

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

from .. import compiled
from ..assembly import pair_sides
from ..batched import SINGULAR_CONDITION, singular
from ..neighbours import DEFAULT_CHUNK
from .pairwise import mcg
from .registry import register
from .rows import PAIR_BLOCK, mcg_fallback, mcg_where, pairs_of_rows


# --- moments -----------------------------------------------------------------------------------
# With g_ij = dW e every moment of the operator is a fully symmetric tensor in e, so only its
# distinct components are summed (2D: 4 + 4 + 5 sums instead of 8 + 8 + 16 (+4 for M), 3D:
# 10 + 10 + 15 instead of 27 + 27 + 81 (+9)):
#   S_opm   = sum_j V_j dW e_o e_p e_m            (odd in e)
#   U_pmn   = sum_j V_j dW r^2 e_p e_m e_n        (odd)  = sum_j V_j g_p x_m x_n
#   R_opmn  = sum_j V_j dW r e_o e_p e_m e_n      (even) = sum_j V_j e_o g_p r e_m e_n
#   M_mn    = -sum_j V_j dW r e_m e_n = -R_oomn  (the renormalisation matrix, L = M^-1)
# For a pair seen once (a < b) row b's terms are row a's with e -> -e and V_b -> V_a.

def _monomials(d, k):
    return list(combinations_with_replacement(range(d), k))


CANCELLED = 1e-8   # ||C|| below this fraction of its R part: cancelled to round-off (singular)


def _add_bins(target, lo, n, idx, w, sign):
    """``target[lo + idx] += sign * w`` summed over repeated indices (``0 <= idx < n``)."""
    if len(idx):
        add = np.bincount(idx, weights=w, minlength=n)
        if sign < 0:
            target[lo:lo + n] -= add
        else:
            target[lo:lo + n] += add


class Moments:
    """The distinct components of ``S``, ``U`` and ``R`` for ``m`` rows, summed pair by pair."""

    def __init__(self, m, d):
        self.d, self.m = d, m
        self.odd = _monomials(d, 3)
        self.even = _monomials(d, 4)
        self.S = np.zeros((len(self.odd), m))
        self.U = np.zeros((len(self.odd), m))
        self.R = np.zeros((len(self.even), m))

    def add(self, lo, n, i, kv, r, e, sign=1.0, mirror=None):
        """Add pairs to rows ``lo + i`` (``0 <= i < n``).

        ``kv = V_j dW`` and ``e`` (d columns) is the direction from neighbour to row, or its
        negative with ``sign = -1``.  ``mirror = (i2, k)`` adds the first ``k`` pairs to rows
        ``lo + i2`` as well, seen from the other end (``e -> -e``, same ``kv``: equal volumes),
        sharing the products.
        """
        if not len(i):
            return
        if len(i) > PAIR_BLOCK:         # bound the monomial arrays (3D: 34 per pair)
            for s in range(0, len(i), PAIR_BLOCK):
                t = slice(s, s + PAIR_BLOCK)
                mirror_t = None
                if mirror is not None and s < mirror[1]:
                    mirror_t = (mirror[0][s:min(s + PAIR_BLOCK, mirror[1])], min(PAIR_BLOCK, mirror[1] - s))
                self.add(lo, n, i[t], kv[t], r[t], [x[t] for x in e], sign, mirror_t)
            return
        kr = kv * r
        kr2 = kr * r
        # e_a e_b ... of every monomial up to degree 4, each from the one a factor shorter.  (No
        # recursive closure here: a closure that refers to itself is a reference cycle, and the
        # arrays it holds would wait for the garbage collector.)
        power = {(a,): e[a] for a in range(self.d)}
        for mono in _monomials(self.d, 2) + self.odd + self.even:
            power[mono] = power[mono[:-1]] * e[mono[-1]]

        def scatter(target, w, odd):          # e -> -e flips the odd moments only
            _add_bins(target, lo, n, i, w, sign if odd else 1.0)
            if mirror is not None:
                _add_bins(target, lo, n, mirror[0], w[:mirror[1]], -sign if odd else 1.0)

        for c, mono in enumerate(self.odd):
            scatter(self.S[c], kv * power[mono], True)
            scatter(self.U[c], kr2 * power[mono], True)
        for c, mono in enumerate(self.even):
            scatter(self.R[c], kr * power[mono], False)


@dataclass
class RowTensors:
    """Per-row coefficients of the Fatehi-Manzari weights and the rows that fall back to MCG.

    The weight of a pair is ``w_ik = -V_k dW [2 (e . B_i e) / r + c_i . e]`` with ``e = e_ik``
    and ``c_i = L_i^T gamma_i``; ``q`` holds the distinct components of ``B_i`` as the
    coefficients of the quadratic ``e . B_i e`` (off-diagonal ones doubled), ``c`` the d
    components of ``c_i``: one array per component, over the rows.
    """

    q: list
    c: list
    fallback: np.ndarray

    def quadratic(self, rows, e):
        """``e . B_i e`` of the pairs of ``rows`` (``e``: d direction columns)."""
        out = np.zeros(len(rows))
        for col, (o, p) in enumerate(_monomials(len(e), 2)):
            out += self.q[col][rows] * (e[o] * e[p])
        return out

    def linear(self, rows, e):
        """``c_i . e`` of the pairs of ``rows``."""
        out = np.zeros(len(rows))
        for o in range(len(e)):
            out += self.c[o][rows] * e[o]
        return out

    def weights(self, rows, r, e, dW, vol_j):
        """``w_ik`` of the pairs of ``rows`` (fallback rows excluded: the caller's business)."""
        return -vol_j * dW * (2.0 * self.quadratic(rows, e) / r + self.linear(rows, e))


def _det_inv(A):
    """Determinant and inverse of a batch of small matrices given as a k x k list of (m,) arrays.

    Closed form (cofactors) up to 3x3, numpy beyond; singular rows give inf/nan (the caller
    tests them with :func:`sphpoisson.batched.singular`; beyond 3x3 the rows that test fails are
    not inverted).
    """
    k = len(A)
    if k == 1:
        return A[0][0], [[1.0 / A[0][0]]]
    if k == 2:
        det = A[0][0] * A[1][1] - A[0][1] * A[1][0]
        return det, [[A[1][1] / det, -A[0][1] / det], [-A[1][0] / det, A[0][0] / det]]
    if k == 3:
        cof = [[None] * 3 for _ in range(3)]
        for a in range(3):
            r0, r1 = [x for x in range(3) if x != a]
            for b in range(3):
                c0, c1 = [x for x in range(3) if x != b]
                cof[a][b] = (A[r0][c0] * A[r1][c1] - A[r0][c1] * A[r1][c0]) * (1.0 if (a + b) % 2 == 0 else -1.0)
        det = A[0][0] * cof[0][0] + A[0][1] * cof[0][1] + A[0][2] * cof[0][2]
        return det, [[cof[b][a] / det for b in range(3)] for a in range(3)]
    stack = np.stack([np.stack(row, axis=-1) for row in A], axis=-2)      # (m, k, k)
    det = np.linalg.det(stack)
    inv = np.full_like(stack, np.nan)
    # Only the rows the singularity test passes: a determinant of round-off (a rank-deficient
    # neighbourhood) is not zero, but LAPACK's inverse of its matrix stops on an exact zero pivot.
    ok = np.isfinite(det) & (det != 0.0) & ~singular(det, np.linalg.norm(stack.reshape(len(stack), -1), axis=1), k)
    inv[ok] = np.linalg.inv(stack[ok])
    return det, [[inv[:, a, b] for b in range(k)] for a in range(k)]


def _frobenius(A):
    return np.sqrt(sum(x * x for row in A for x in row))


def row_tensors(moments):
    """:class:`RowTensors` from the summed moments (vectorised over rows, one array per tensor
    component).  Not collective."""
    d = moments.d
    odd3 = dict(zip(moments.odd, moments.S))
    odd3u = dict(zip(moments.odd, moments.U))
    even4 = dict(zip(moments.even, moments.R))

    def S(*idx):
        return odd3[tuple(sorted(idx))]

    def U(*idx):
        return odd3u[tuple(sorted(idx))]

    def R(*idx):
        return even4[tuple(sorted(idx))]

    pairs = _monomials(d, 2)
    with np.errstate(all="ignore"):
        M = [[-sum(R(o, o, a, b) for o in range(d)) for b in range(d)] for a in range(d)]
        det_m, L = _det_inv(M)
        bad = singular(det_m, _frobenius(M), d)
        T = {(a, mn): sum(L[a][b] * U(b, *mn) for b in range(d)) for a in range(d) for mn in pairs}
        # Equations (m <= n) for the unknowns B_op (o <= p): sum_op B_op A_opmn = -delta_mn, with
        # A_opmn = R_opmn + S_opa T_amn symmetric in (o, p) and in (m, n).
        factor = {op: 1.0 if op[0] == op[1] else 2.0 for op in pairs}
        C = [[(R(*op, *mn) + sum(S(*op, a) * T[a, mn] for a in range(d))) * factor[op] for op in pairs]
             for mn in pairs]
        det_c, C_inv = _det_inv(C)
        bad |= singular(det_c, _frobenius(C), len(pairs))
        # With too few neighbours (two, in 2D) the two terms of A cancel: C is round-off, which
        # the scale-free condition test cannot see.
        bad |= _frobenius(C) <= CANCELLED * _frobenius([[R(*op, *mn) * factor[op] for op in pairs] for mn in pairs])
        diagonal = [k for k, (a, b) in enumerate(pairs) if a == b]
        b_sym = [-sum(C_inv[col][row] for row in diagonal) for col in range(len(pairs))]
        B = {op: b_sym[k] for k, op in enumerate(pairs)}
        # gamma_a = sum_j beta_ij e_a = 2 sum_j V_j e_a e_o g_p B_op = 2 S_oap B_op.
        gamma = [2.0 * sum(S(o, a, p) * B[min(o, p), max(o, p)] for o in range(d) for p in range(d))
                 for a in range(d)]
        c = [sum(L[b][a] * gamma[b] for b in range(d)) for a in range(d)]
        q = [b_sym[k] * (1.0 if o == p else 2.0) for k, (o, p) in enumerate(pairs)]
        for x in q + c:
            bad |= ~np.isfinite(x)
    for x in q + c:
        x[bad] = 0.0
    return RowTensors(q, c, bad)


def fm_tensors(held, rows, kernel, h, chunk=DEFAULT_CHUNK):
    """Moments and small solves of the Fatehi-Manzari Laplacian for ``rows`` (every neighbour
    of a row seen from the row: the operators task's pair stream).  Not collective."""
    d = held.x.shape[1]
    moments = Moments(len(rows), d)
    for start, m, i, j, r, x_ij, e, g in pairs_of_rows(held, rows, kernel, h, chunk):
        moments.add(start, m, i, held.volume[j] * kernel.dW(r, h), r, [e[:, k] for k in range(d)])
    return row_tensors(moments)


def fm_apply(held, rows, kernel, h, sph, field, chunk=DEFAULT_CHUNK):
    """The Fatehi-Manzari Laplacian of a field at ``rows`` (operator evaluation).  Not collective."""
    t = fm_tensors(held, rows, kernel, h, chunk)
    d = held.x.shape[1]
    out = np.zeros(len(rows))
    f_rows = field[rows]
    for start, m, i, j, r, x_ij, e, g in pairs_of_rows(held, rows, kernel, h, chunk):
        rr = start + i
        vol_j = held.volume[j]
        w = mcg_where(t.fallback[rr], t.weights(rr, r, [e[:, k] for k in range(d)], kernel.dW(r, h), vol_j),
                      kernel, h, sph, r, vol_j)
        out[start:start + m] += np.bincount(i, weights=w * (field[j] - f_rows[rr]), minlength=m)
    return out, t.fallback


class FatehiManzariForm:
    """The Fatehi-Manzari weights for :func:`sphpoisson.assembly.assemble_rows`.

    :meth:`prepare` makes the first pass over the unordered pairs (the moments of both rows of a
    pair, as in the module notes), keeps the pairs and replays them to the assembly, so the pairs
    are searched once; :meth:`weights` gives ``V_a w_ab`` and ``V_b w_ba`` from the tensors of
    rows ``a`` and ``b``.  Rows whose systems are singular take the MCG weights.  Under the
    compiled engine the moments, the row solves and the weights run in
    :func:`sphpoisson.compiled.fm_moments`, :func:`~sphpoisson.compiled.fm_rows` and
    :func:`~sphpoisson.compiled.fm_weights`; the numpy passes are their reference.
    :meth:`coupling_weights` gives the weights of linked boundary particles
    (:func:`sphpoisson.boundary.rows.add_couplings`).
    """

    symmetric = False
    keeps_pairs = True

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph

    def _directions(self, num, a, b, r):
        return [(col[a] - col[b]) / r for col in self.cols]

    def prepare(self, num, pairs, chunk):
        d = num.x.shape[1]
        g_lo, g_hi = num.g_lo, num.g_hi
        self.g_lo = g_lo
        self.compiled = num.engine == "compiled"
        uniform = num.uniform
        self.v0 = float(num.vol[0]) if uniform else None
        # The coefficients by numbered index (zero off the rows), so pairs index them directly:
        # one row of q then c per particle for the compiled passes, a column per component for numpy.
        n_held = len(num.x)
        n_quad = len(_monomials(d, 2))
        if self.compiled:
            kept, total = self._compiled_moments(num, pairs)
            self.coef = np.zeros((n_held, n_quad + d))
            fallback = compiled.fm_rows(total, d, _monomials(d, 3), _monomials(d, 4), SINGULAR_CONDITION,
                                        CANCELLED, self.coef[g_lo:g_hi])
            del total
            self.q = [self.coef[:, col] for col in range(n_quad)]
            self.c = [self.coef[:, n_quad + o] for o in range(d)]
        else:
            self.cols = [np.ascontiguousarray(num.x[:, k]) for k in range(d)]
            kept, moments = self._moments(num, pairs, chunk)
            t = row_tensors(moments)
            del moments
            fallback = t.fallback

            def padded(x):
                out = np.zeros(n_held, dtype=x.dtype)
                out[g_lo:g_hi] = x
                return out

            self.q = [padded(x) for x in t.q]
            self.c = [padded(x) for x in t.c]
        self.fallback_rows = fallback
        if fallback.any():
            self.fallback = np.zeros(n_held, dtype=bool)
            self.fallback[g_lo:g_hi] = fallback
        else:
            self.fallback = None
        return kept

    def _compiled_moments(self, num, pairs):
        """The first pass in C: every chunk kept for the replay with its ``dW/dr`` (the weights
        need it again: keeping it, 8 B a pair, costs less than evaluating it twice and stays
        below the run's peak; docs/dev/performance.md), its moments summed into both rows of
        each pair (row by row: ``S``, ``U``, ``R`` of :class:`Moments`)."""
        d, m = num.x.shape[1], num.g_hi - num.g_lo
        odd, even = _monomials(d, 3), _monomials(d, 4)
        total = np.zeros((m, 2 * len(odd) + len(even)))
        kept = []
        for start, a, b, r, n_in in pairs:
            dw = self.kernel.dW(r, self.h)
            kept.append((start, a, b, r, n_in, dw))       # dW kept for the weights' pass
            compiled.fm_moments(a, b, r, dw, num.x, num.vol, self.v0 or 0.0, num.g_lo, num.g_hi, odd, even, total)
        return kept, total

    def _moments(self, num, pairs, chunk):
        """The first pass in numpy (the reference of :meth:`_compiled_moments`)."""
        d = num.x.shape[1]
        g_lo, g_hi = num.g_lo, num.g_hi
        moments = Moments(g_hi - g_lo, d)
        uniform = num.uniform
        kept, later = [], []
        for start, a, b, r, sides in pair_sides(num, pairs, chunk, kept, later):
            dW = self.kernel.dW(r, self.h)
            e = self._directions(num, a, b, r)
            lo, n, sa, sb = sides.lo, sides.n, sides.a_rows, sides.b_near
            rel = g_lo + lo
            if uniform and isinstance(sa, slice) and isinstance(sb, slice):
                # Equal volumes, every a a row, row b's pairs a prefix: one product serves both.
                moments.add(lo, n, a - rel, dW * num.vol[0], r, e, mirror=(b[sb] - rel, sb.stop))
                continue
            moments.add(lo, n, a[sa] - rel, num.vol[b[sa]] * dW[sa], r[sa], [x[sa] for x in e])
            moments.add(lo, n, b[sb] - rel, num.vol[a[sb]] * dW[sb], r[sb], [x[sb] for x in e], -1.0)
        if later:
            ib, a, r = (np.concatenate(x) for x in zip(*later))
            del later
            moments.add(0, g_hi - g_lo, ib, num.vol[a] * self.kernel.dW(r, self.h), r,
                        [(col[ib + g_lo] - col[a]) / r for col in self.cols])
        return kept, moments

    def weights(self, num, a, b, r, dW=None):
        if dW is None:
            dW = self.kernel.dW(r, self.h)
        if self.compiled:
            qa, qb = compiled.fm_weights(a, b, r, dW, num.x, num.vol, self.v0 or 0.0, self.coef,
                                         _monomials(num.x.shape[1], 2))
            if self.fallback is not None:
                mcg_fallback(self, num, self.fallback, a, b, r, qa, qb)
            return qa, qb
        d = len(self.cols)
        e = self._directions(num, a, b, r)
        qa, qb = np.zeros(len(r)), np.zeros(len(r))
        for col, (o, p) in enumerate(_monomials(d, 2)):
            ee = e[o] * e[p]                            # shared by both rows
            qa += self.q[col][a] * ee
            qb += self.q[col][b] * ee
        la, lb = np.zeros(len(r)), np.zeros(len(r))
        for o in range(d):
            la += self.c[o][a] * e[o]
            lb += self.c[o][b] * e[o]
        two_r = 2.0 / r
        # V_a w_ab = -V_a V_b dW [2 q_a / r + c_a . e],  V_b w_ba = -V_a V_b dW [2 q_b / r - c_b . e]
        f = dW * (self.v0 * self.v0) if self.v0 is not None else dW * num.vol[a] * num.vol[b]
        np.negative(f, out=f)
        qa *= two_r
        qa += la
        qa *= f
        qb *= two_r
        qb -= lb
        qb *= f
        if self.fallback is not None:
            mcg_fallback(self, num, self.fallback, a, b, r, qa, qb)
        return qa, qb

    def apply(self, held, rows, field, chunk=DEFAULT_CHUNK):
        """The Laplacian of ``field`` at ``rows`` from their full neighbourhoods, and the rows
        that fell back to MCG (:func:`fm_apply`).  Not collective."""
        return fm_apply(held, rows, self.kernel, self.h, self.sph, field, chunk)

    def coupling_weights(self, held, rows, i, j, r):
        """``w_ij`` of row ``rows[i]`` and held particle ``j`` (not scaled by ``V_i``)."""
        e = [(held.x[rows[i], k] - held.x[j, k]) / r for k in range(held.x.shape[1])]
        t = RowTensors(self.q, self.c, None)                 # by numbered index: row i is g_lo + i
        w = t.weights(self.g_lo + i, r, e, self.kernel.dW(r, self.h), held.volume[j])
        return mcg_where(self.fallback_rows[i], w, self.kernel, self.h, self.sph, r, held.volume[j])


register("fatehi_manzari", mcg, False,
         "Fatehi & Manzari 2011, exact for every quadratic on any particle set (non-symmetric: GMRES)",
         kind="corrected", assembler=FatehiManzariForm)
