"""Corrected Laplacians, whose weights depend on per-particle moment tensors.

Both are written, like the pair forms of :mod:`sphpoisson.laplacian`, as
``L u_i = sum_k w_ik (u_k - u_i)``, but ``w_ik`` needs tensors of row ``i`` first: one pass over
the pairs accumulates the moments, batched small solves give the tensors, a second pass gives
the weights.  Notation of sph-math.md §0.1: ``x_ij = x_i - x_j``, ``e = x_ij / r``,
``g_ij = grad_i W_ij = (dW/dr) e``.

* ``renormalized`` (moment-renormalised MCG): ``L' u_i = s_i L_MCG u_i`` with
  ``s_i = 2d / sum_j w_ij r_ij^2``, so that the operator is exact for ``|x - x_i|^2`` at every
  particle.  The equation ``s_i (L u)_i = f_i`` is assembled as ``(L u)_i = f_i / s_i``: the
  matrix stays MCG's (symmetric positive definite), only the right-hand side is rescaled.
  On a lattice ``s_i = 1/kappa``, which removes the lattice floor; under disorder it does not
  restore consistency (the notes measured floors of a few %).
* ``fatehi_manzari`` (Fatehi & Manzari 2011; sph-math.md §2.6, sph-corrections-bc-poisson.md
  §3.6): ``lap_i = B_i : sum_j 2 V_j (e ⊗ g_ij) [(f_i - f_j)/r - e . G_i]`` with ``G_i`` the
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
chaotic set) fall back to the MCG weights; they are counted and flagged (``fallback`` rows).
"""

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

from . import laplacian
from .neighbours import DEFAULT_CHUNK, pair_chunks
from .batched import SINGULAR_CONDITION, singular_rows as _singular  # noqa: F401


def _pairs(held, rows, kernel, h, chunk):
    """Chunks of pairs without the self pair: ``(start, m, i, j, r, x_ij, e, g)``."""
    row_x = held.x[rows]
    for start, i, j, r in pair_chunks(row_x, held.x, kernel.support * h, chunk):
        m = min(chunk, len(rows) - start)
        keep = r > 0
        i, j, r = i[keep], j[keep], r[keep]
        x_ij = row_x[start + i] - held.x[j]
        e = x_ij / r[:, None]
        g = kernel.dW(r, h)[:, None] * e
        yield start, m, i, j, r, x_ij, e, g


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


def _full(sym, d, k):
    """The full ``(m,) + (d,) * k`` tensor of its distinct components ``sym`` (m, n_k)."""
    col = {mono: c for c, mono in enumerate(_monomials(d, k))}
    index = np.empty((d,) * k, dtype=np.intp)
    for multi in np.ndindex(*index.shape):
        index[multi] = col[tuple(sorted(multi))]
    return sym[:, index]


class Moments:
    """The distinct components of ``S``, ``U`` and ``R`` for ``m`` rows, summed pair by pair."""

    def __init__(self, m, d):
        self.d = d
        self.odd = _monomials(d, 3)
        self.even = _monomials(d, 4)
        self.S = np.zeros((len(self.odd), m))
        self.U = np.zeros((len(self.odd), m))
        self.R = np.zeros((len(self.even), m))

    def add(self, lo, i, kv, r, e, sign=1.0):
        """Add the pairs of rows ``lo + i`` (``kv = V_j dW``, ``e`` the d direction columns
        from neighbour to row, or their negatives with ``sign = -1``)."""
        if not len(i):
            return
        n = int(i.max()) + 1
        kr = kv * r
        kr2 = kr * r
        cache = {}

        def power(mono):          # e_a e_b ... of a monomial, from shorter ones when possible
            if mono not in cache:
                cache[mono] = e[mono[0]] if len(mono) == 1 else power(mono[:-1]) * e[mono[-1]]
            return cache[mono]

        for c, mono in enumerate(self.odd):
            p = power(mono)
            for target, w in ((self.S, kv), (self.U, kr2)):
                add = np.bincount(i, weights=w * p, minlength=n)
                if sign < 0:
                    target[c, lo:lo + n] -= add
                else:
                    target[c, lo:lo + n] += add
        for c, mono in enumerate(self.even):
            self.R[c, lo:lo + n] += np.bincount(i, weights=kr * power(mono), minlength=n)


@dataclass
class RowTensors:
    """Per-row tensors of the Fatehi-Manzari Laplacian and the rows that fall back to MCG.

    The weight of a pair is ``w_ik = -V_k dW [2 (e . B_i e) / r + c_i . e]`` with ``e = e_ik``
    and ``c_i = L_i^T gamma_i``; ``q`` holds the distinct components of ``B_i`` as the
    coefficients of the quadratic ``e . B_i e`` (off-diagonal ones doubled).
    """

    L: np.ndarray
    B: np.ndarray
    c: np.ndarray
    q: np.ndarray
    fallback: np.ndarray

    def quadratic(self, rows, e):
        """``e . B_i e`` of the pairs of ``rows`` (``e``: d direction columns)."""
        d = len(e)
        out = np.zeros(len(rows))
        for col, (o, p) in enumerate(_monomials(d, 2)):
            out += self.q[rows, col] * (e[o] * e[p])
        return out

    def linear(self, rows, e):
        """``c_i . e`` of the pairs of ``rows``."""
        out = np.zeros(len(rows))
        for o in range(len(e)):
            out += self.c[rows, o] * e[o]
        return out

    def weights(self, rows, r, e, dW, vol_j):
        """``w_ik`` of the pairs of ``rows`` (fallback rows excluded: the caller's business)."""
        return -vol_j * dW * (2.0 * self.quadratic(rows, e) / r + self.linear(rows, e))


def _inverse(M):
    """Batched inverse of small matrices; closed form for 2x2 and 3x3 (``M`` regular)."""
    d = M.shape[1]
    if d == 2:
        det = M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
        inv = np.empty_like(M)
        inv[:, 0, 0], inv[:, 1, 1] = M[:, 1, 1] / det, M[:, 0, 0] / det
        inv[:, 0, 1], inv[:, 1, 0] = -M[:, 0, 1] / det, -M[:, 1, 0] / det
        return inv
    if d == 3:
        adj = np.empty_like(M)
        for a in range(3):
            for b in range(3):
                r0, r1 = [k for k in range(3) if k != b]
                c0, c1 = [k for k in range(3) if k != a]
                adj[:, a, b] = (-1) ** (a + b) * (M[:, r0, c0] * M[:, r1, c1] - M[:, r0, c1] * M[:, r1, c0])
        det = np.einsum("ka,ka->k", M[:, 0, :], adj[:, :, 0])
        return adj / det[:, None, None]
    return np.linalg.inv(M)


def row_tensors(moments):
    """:class:`RowTensors` from the summed moments.  Not collective."""
    d = moments.d
    m = moments.S.shape[1]
    S = _full(moments.S.T, d, 3)
    U = _full(moments.U.T, d, 3)
    R = _full(moments.R.T, d, 4)
    M = -np.einsum("koomn->kmn", R)
    bad = _singular(M)
    ok = ~bad
    L = np.zeros_like(M)
    L[ok] = _inverse(M[ok])
    T = np.einsum("kab,kbmn->kamn", L, U)
    A = R + np.einsum("kopa,kamn->kopmn", S, T)
    pairs = _monomials(d, 2)
    # Unknowns B_op (o <= p); equations (m <= n).  A is symmetric in (m, n) (R and T are).
    C = np.empty((m, len(pairs), len(pairs)))
    for row, (mm, nn) in enumerate(pairs):
        for col, (o, p) in enumerate(pairs):
            C[:, row, col] = A[:, o, p, mm, nn] + (A[:, p, o, mm, nn] if o != p else 0.0)
    rhs = np.array([-1.0 if mm == nn else 0.0 for mm, nn in pairs])
    bad |= _singular(C)
    ok = ~bad
    B = np.zeros((m, d, d))
    if ok.any():
        sol = np.linalg.solve(C[ok], np.broadcast_to(rhs, (int(ok.sum()), len(pairs)))[:, :, None])[:, :, 0]
        for col, (o, p) in enumerate(pairs):
            B[ok, o, p] = sol[:, col]
            B[ok, p, o] = sol[:, col]
    # gamma_a = sum_j beta_ij e_a = 2 sum_j V_j e_a e_o g_p B_op = 2 S_oap B_op.
    gamma = 2.0 * np.einsum("koap,kop->ka", S, B)
    c = np.einsum("kba,kb->ka", L, gamma)
    bad |= ~(np.all(np.isfinite(B.reshape(m, -1)), axis=1) & np.all(np.isfinite(c), axis=1))
    B[bad] = 0.0
    c[bad] = 0.0
    q = np.stack([B[:, o, p] * (1.0 if o == p else 2.0) for o, p in pairs], axis=1) if m else np.zeros((0, len(pairs)))
    return RowTensors(L, B, c, q, bad)


def fm_tensors(held, rows, kernel, h, chunk=DEFAULT_CHUNK):
    """Moments and small solves of the Fatehi-Manzari Laplacian for ``rows`` (every neighbour
    of a row seen from the row: the operators task's pair stream).  Not collective."""
    d = held.x.shape[1]
    moments = Moments(len(rows), d)
    for start, m, i, j, r, x_ij, e, g in _pairs(held, rows, kernel, h, chunk):
        moments.add(start, i, held.volume[j] * kernel.dW(r, h), r, [e[:, k] for k in range(d)])
    return row_tensors(moments)


def fm_apply(held, rows, kernel, h, sph, field, chunk=DEFAULT_CHUNK):
    """The Fatehi-Manzari Laplacian of a field at ``rows`` (operator evaluation).  Not collective."""
    t = fm_tensors(held, rows, kernel, h, chunk)
    d = held.x.shape[1]
    out = np.zeros(len(rows))
    f_rows = field[rows]
    for start, m, i, j, r, x_ij, e, g in _pairs(held, rows, kernel, h, chunk):
        rr = start + i
        vol_j = held.volume[j]
        w = t.weights(rr, r, [e[:, k] for k in range(d)], kernel.dW(r, h), vol_j)
        fb = t.fallback[rr]
        if fb.any():
            w[fb] = laplacian.weights("mcg", kernel, r[fb], h, vol_j[fb], sph)
        out[start:start + m] += np.bincount(i, weights=w * (field[j] - f_rows[rr]), minlength=m)
    return out, t.fallback


class FatehiManzariForm:
    """The Fatehi-Manzari weights for :func:`sphpoisson.assembly.assemble_rows`.

    :meth:`prepare` makes the first pass over the unordered pairs (the moments of both rows of a
    pair, as in the module notes), keeps the pairs and replays them to the assembly, so the pairs
    are searched once; :meth:`weights` gives ``V_a w_ab`` and ``V_b w_ba`` from the tensors of
    rows ``a`` and ``b``.  Rows whose systems are singular take the MCG weights.
    :meth:`coupling_weights` gives the weights of linked boundary particles
    (:func:`sphpoisson.boundary_rows.add_couplings`).
    """

    symmetric = False

    def __init__(self, kernel, h, sph):
        self.kernel, self.h, self.sph = kernel, h, sph

    def _directions(self, num, a, b, r):
        return [(col[a] - col[b]) / r for col in self.cols]

    def prepare(self, num, pairs):
        d = num.x.shape[1]
        g_lo, g_hi = num.g_lo, num.g_hi
        self.cols = [np.ascontiguousarray(num.x[:, k]) for k in range(d)]
        self.g_lo = g_lo
        moments = Moments(g_hi - g_lo, d)
        kept, later = [], []
        for start, a, b, r, n_in in pairs:
            kept.append((start, a, b, r, n_in))
            dW = self.kernel.dW(r, self.h)
            e = self._directions(num, a, b, r)
            lo = max(start - g_lo, 0)          # the chunk's first row: bins from there
            # Row a (after the filter of row_pairs a < g_hi; lower halo copies are no rows).
            if start >= g_lo:
                moments.add(lo, a - (g_lo + lo), num.vol[b] * dW, r, e)
            else:
                sel = a >= g_lo
                moments.add(lo, a[sel] - (g_lo + lo), num.vol[b[sel]] * dW[sel], r[sel], [x[sel] for x in e])
            # Row b with b in this chunk (b > a >= start): e -> -e.
            nb = b[:n_in]
            if n_in and int(nb.max()) < g_hi:
                moments.add(lo, nb - (g_lo + lo), num.vol[a[:n_in]] * dW[:n_in], r[:n_in],
                            [x[:n_in] for x in e], -1.0)
            elif n_in:
                sel = np.flatnonzero(nb < g_hi)
                moments.add(lo, nb[sel] - (g_lo + lo), num.vol[a[sel]] * dW[sel], r[sel], [x[sel] for x in e], -1.0)
            # Row b in a later chunk: once all chunks are seen (bins over every row).
            fb = b[n_in:]
            far = np.flatnonzero(fb < g_hi) + n_in
            if len(far):
                later.append((b[far] - g_lo, a[far], r[far]))
        if later:
            ib, a, r = (np.concatenate(x) for x in zip(*later))
            del later
            moments.add(0, ib, num.vol[a] * self.kernel.dW(r, self.h), r,
                        [(col[ib + g_lo] - col[a]) / r for col in self.cols])
        self.rows = row_tensors(moments)
        self.v0 = float(num.vol[0]) if num.uniform else None
        return kept

    def _local(self, idx):
        """Row numbers of numbered indices (clipped: pairs of non-rows are never used)."""
        return np.clip(idx - self.g_lo, 0, max(len(self.rows.fallback) - 1, 0))

    def weights(self, num, a, b, r):
        t = self.rows
        dW = self.kernel.dW(r, self.h)
        e = self._directions(num, a, b, r)
        ra, rb = self._local(a), self._local(b)
        vol_a, vol_b = num.vol[a], num.vol[b]
        two_r = 2.0 / r
        s = -vol_a * vol_b * dW * (t.quadratic(ra, e) * two_r + t.linear(ra, e))
        w_ba = -vol_a * vol_b * dW * (t.quadratic(rb, e) * two_r - t.linear(rb, e))
        for side, rows, vol_row, vol_nbr in ((s, ra, vol_a, vol_b), (w_ba, rb, vol_b, vol_a)):
            fb = t.fallback[rows] if len(rows) else np.zeros(0, dtype=bool)
            if fb.any():
                side[fb] = vol_row[fb] * laplacian.weights("mcg", self.kernel, r[fb], self.h, vol_nbr[fb], self.sph)
        return s, w_ba

    def coupling_weights(self, held, rows, i, j, r):
        """``w_ij`` of row ``rows[i]`` and held particle ``j`` (not scaled by ``V_i``)."""
        t = self.rows
        e = [(held.x[rows[i], k] - held.x[j, k]) / r for k in range(held.x.shape[1])]
        w = t.weights(i, r, e, self.kernel.dW(r, self.h), held.volume[j])
        fb = t.fallback[i]
        if fb.any():
            w[fb] = laplacian.weights("mcg", self.kernel, r[fb], self.h, held.volume[j][fb], self.sph)
        return w


def renormalisation(held, rows, kernel, h, sph, chunk=DEFAULT_CHUNK):
    """``s_i = 2d / sum_j w_ij r_ij^2`` of the MCG weights.  Not collective."""
    d = held.x.shape[1]
    acc = np.zeros(len(rows))
    for start, m, i, j, r, x_ij, e, g in _pairs(held, rows, kernel, h, chunk):
        w = laplacian.weights("mcg", kernel, r, h, held.volume[j], sph)
        acc[start:start + m] += np.bincount(i, weights=w * r * r, minlength=m)
    with np.errstate(divide="ignore"):
        s = 2.0 * d / acc
    bad = ~np.isfinite(s) | (acc <= 0)
    s[bad] = 1.0
    return s, bad
