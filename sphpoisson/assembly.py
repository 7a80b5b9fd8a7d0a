"""Assembly of this rank's Poisson rows in CSR form, vectorised over neighbour pairs.

Row i (an interior particle) of ``lap(u) = f`` with a pair-weight Laplacian
``L u_i = sum_j w_ij (u_j - u_i)`` is scaled by ``-V_i`` so that the matrix is symmetric positive
definite for MCG/MEA (``V_i w_ij = V_j w_ji``):

    A_ii = V_i sum_j w_ij            (all neighbours, boundary ones included)
    A_ij = -V_i w_ij                 (interior neighbours j)
    b_i  = -V_i f_i + V_i sum_{j boundary} w_ij u_j     (known boundary values to the right)

Columns are global unknown numbers, sorted within each row (the canonical CSR that PETSc and
scipy build themselves).

How (one pass over unordered pairs):

1. The held particles are renumbered: interior ones by global unknown number, then the boundary
   ones.  Rows (the owned interior particles) become the contiguous block ``[g_lo, g_hi)``;
   lower-rank halo copies lie below it, higher-rank ones above, boundary particles last.  In
   this numbering "index ``a < b``" means "unknown ``a`` < unknown ``b``".
2. :func:`~sphpoisson.neighbours.unique_pair_chunks` gives every pair ``a < b`` once, in chunks
   of increasing ``a``.  The pair weight is evaluated once per pair (``s = V_a w_ab``; for a
   form that is not symmetric also ``t = V_b w_ba``) and serves both rows ``a`` and ``b``: half
   the kernel work of a row-by-row assembly.
3. After the chunk of ``a``-indices ``[start, end)`` every pair that touches a row in it has
   been seen (its other end is either above it, in this chunk, or below it, in an earlier one),
   so these rows are complete: their entries (the lower couplings kept from earlier chunks,
   the diagonal, the upper couplings) are sorted by (row, column) with two linear counting
   sorts and appended.  Only the couplings that reach into later chunks wait in memory.
"""

import time
from dataclasses import dataclass

import numpy as np

from . import console
from .neighbours import CoincidentParticles, index_type, unique_pair_chunks

DEFAULT_CHUNK = 1 << 14   # particles per chunk of the pair search: its entries stay in cache

try:        # scipy's C kernels for the counting sorts (private module: guarded, numpy fallback)
    from scipy.sparse._sparsetools import coo_tocsr as _coo_tocsr, csr_tocsc as _csr_tocsc
except ImportError:      # pragma: no cover - other scipy layouts
    _coo_tocsr = _csr_tocsc = None


def sorted_csr(m, rows, cols, vals, n_cols, indices=None, data=None):
    """CSR ``(indptr, indices, data)`` of COO triplets (no duplicates), columns sorted per row.

    ``0 <= rows < m``, ``0 <= cols < n_cols``.  Two stable O(nnz) counting sorts (by column, then
    by row), so the cost is linear.  ``indices``/``data`` may be given (contiguous arrays of
    length nnz) to receive the result; ``indptr`` is int64.
    """
    nnz = len(vals)
    itype = index_type(max(m, n_cols, nnz) + 1)
    if _coo_tocsr is None or nnz >= 2**31 - 1 or (indices is not None and indices.dtype != itype):
        order = np.lexsort((cols, rows))               # pragma: no cover - fallback
        indptr = np.zeros(m + 1, dtype=np.int64)
        np.cumsum(np.bincount(rows, minlength=m), out=indptr[1:])
        if indices is None:
            return indptr, cols[order], vals[order]
        indices[:] = cols[order]
        data[:] = vals[order]
        return indptr, indices, data
    rows = rows.astype(itype, copy=False)
    cols = cols.astype(itype, copy=False)
    vals = np.asarray(vals, dtype=np.float64)
    by_col_ptr = np.empty(n_cols + 1, dtype=itype)
    by_col_row = np.empty(nnz, dtype=itype)
    by_col_val = np.empty(nnz, dtype=np.float64)
    _coo_tocsr(n_cols, m, nnz, cols, rows, vals, by_col_ptr, by_col_row, by_col_val)
    indptr = np.empty(m + 1, dtype=itype)
    indices = np.empty(nnz, dtype=itype) if indices is None else indices
    data = np.empty(nnz, dtype=np.float64) if data is None else data
    _csr_tocsc(n_cols, m, by_col_ptr, by_col_row, by_col_val, indptr, indices, data)
    return indptr.astype(np.int64), indices, data


@dataclass
class Rows:
    """This rank's rows: CSR with global columns, right-hand side and neighbour counts."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray
    rhs: np.ndarray
    neighbours: np.ndarray
    symmetric: bool
    search_seconds: float = 0.0   # of which spent in the neighbour search
    moments: dict = None          # the kernel moments of the rows, when asked (RowMoments.sums)
    moment_seconds: float = 0.0   # of which spent summing them

    @property
    def nnz(self):
        return int(self.indptr[-1])


class _Output:
    """The CSR arrays of the rows, filled chunk by chunk without a final concatenation.

    The entry arrays are reserved (``np.empty``: pages are only touched once written) for the
    rows left at the density seen so far, with a margin, and grow by a copy in the rare case
    that this is too little; :meth:`finish` trims them to the entries written (a ``realloc``
    that shrinks in place).
    """

    def __init__(self, m, col_type):
        self.indptr = np.zeros(m + 1, dtype=np.int64)
        self.nnz = 0
        self.indices = np.empty(0, dtype=col_type)     # the type sorted_csr writes (int32)
        self.data = np.empty(0)

    def _reserve(self, need, rows_done):
        if need <= len(self.data):
            return
        rows = len(self.indptr) - 1
        per_row = need / max(rows_done, 1)
        size = max(need, int(per_row * rows * 1.05) + 4096, int(len(self.data) * 1.25))
        for name in ("indices", "data"):
            old = getattr(self, name)
            new = np.empty(size, dtype=old.dtype)
            new[:self.nnz] = old[:self.nnz]
            setattr(self, name, new)
            del old

    def reserve(self, row0, rows, k):
        """Views of the next ``k`` entries (columns, values) for ``rows`` rows from ``row0``."""
        self._reserve(self.nnz + k, row0 + rows)
        return self.indices[self.nnz:self.nnz + k], self.data[self.nnz:self.nnz + k]

    def commit(self, row0, ptr):
        """Record the row pointers of the rows just written (``ptr`` from 0)."""
        rows = len(ptr) - 1
        self.indptr[row0 + 1:row0 + rows + 1] = ptr[1:] + self.nnz
        self.nnz += int(ptr[-1])

    def finish(self):
        for name in ("indices", "data"):
            a = getattr(self, name)
            if len(a) != self.nnz:
                try:
                    a.resize(self.nnz, refcheck=False)     # shrinking: no copy, no zero fill
                except ValueError:                         # pragma: no cover - a view exists
                    setattr(self, name, a[:self.nnz].copy())
        indptr = self.indptr.astype(index_type(self.nnz + 1))
        return indptr, self.indices, self.data


def _bincount_into(target, index, weights=None):
    """``target[index] += weights`` (``+= 1`` without weights) for ``0 <= index < len(target)``."""
    if len(index):
        add = np.bincount(index, weights=weights)
        target[:len(add)] += add


@dataclass
class Numbering:
    """The held particles renumbered for the assembly (step 1 of the module docstring).

    Interior particles come first, by global unknown number, then the boundary ones; the rows
    are the block ``[g_lo, g_hi)``.  ``x``/``vol`` are in this order, ``column[a]`` is the global
    column of interior index ``a``, ``bvalue[a - n_int]`` the value of boundary index ``a``,
    ``order[a]`` the held index of ``a``.
    """

    x: np.ndarray
    vol: np.ndarray
    column: np.ndarray
    bvalue: np.ndarray
    order: np.ndarray
    n_int: int
    g_lo: int
    g_hi: int

    @property
    def uniform(self):
        """Equal volumes (every lattice-based set): the pair volumes are one number."""
        return len(self.vol) > 0 and self.vol.min() == self.vol.max()


def number_held(held, unknown, boundary_value, rows, row0, n_global):
    """The :class:`Numbering` of the held particles.  Not collective."""
    m = len(rows)
    unknown = np.asarray(unknown)
    rows = np.asarray(rows)
    interior = unknown >= 0
    n_int = int(np.count_nonzero(interior))
    order = np.argsort(np.where(interior, unknown, n_global), kind="stable")
    number = unknown[order[:n_int]]                     # increasing global unknown numbers
    g_lo = int(np.searchsorted(number, row0))
    g_hi = g_lo + m
    if g_hi > n_int or not np.array_equal(order[g_lo:g_hi], rows) or \
            (m and (number[g_lo] != row0 or number[g_hi - 1] != row0 + m - 1)):
        raise ValueError("assemble_rows: rows must be the held interior particles numbered "
                         "row0, row0 + 1, ... in that order")
    column = number.astype(index_type(max(n_global, 1)))
    return Numbering(held.x[order], np.ascontiguousarray(held.volume[order]), column,
                     np.asarray(boundary_value)[order[n_int:]], order, n_int, g_lo, g_hi)


def row_pairs(num, radius, chunk, seconds=None, source=None):
    """The pairs ``a < b`` that touch a row, in the chunks of :func:`unique_pair_chunks`.

    Yields ``(start, a, b, r, n_inside)`` (``n_inside``: the leading pairs whose ``b`` lies in the
    chunk).  Coincident particles raise :class:`CoincidentParticles`.  The time spent searching
    is added to ``seconds[0]`` if given.  ``source``, chunks in the same format that hold only
    pairs touching a row (:meth:`sphpoisson.compiled.CellPairs.chunks`), replaces the search.
    Not collective.
    """
    clock = time.perf_counter
    g_lo, g_hi = num.g_lo, num.g_hi
    chunks = unique_pair_chunks(num.x, radius, chunk, stop=g_hi) if source is None else source
    while True:
        t = clock()
        item = next(chunks, None)
        if seconds is not None:
            seconds[0] += clock() - t
        if item is None:
            return
        start, a, b, r, n_in = item
        console.advance(start / max(g_hi, 1), "of the pairs")
        if source is None and (start < g_lo or start + chunk > g_hi):
            # The block reaches beyond the rows: keep the pairs that touch a row (a < b, so
            # a may not lie above the rows nor b below them, and a lower halo copy a needs a
            # row b).  The common block (rows only) skips these passes.
            keep = (b >= g_lo) & (a < g_hi) & ((a >= g_lo) | (b < g_hi))
            n_in = int(np.count_nonzero(keep[:n_in]))
            a, b, r = a[keep], b[keep], r[keep]
            del keep
        if len(r) and not r.all():
            raise CoincidentParticles(f"{len(r) - int(np.count_nonzero(r))} pairs of coincident particles")
        yield start, a, b, r, n_in


@dataclass
class Sides:
    """How one chunk of pairs ``a < b`` touches the rows (for sums over both rows of a pair).

    ``lo, n``: the chunk's rows are ``[lo, lo + n)`` (numbered from ``g_lo``); ``a_rows``: the
    pairs whose ``a`` is a row (``slice(None)``: all); ``b_near``: those whose ``b`` is a row of
    this chunk (``slice(0, k)``: all of the first ``k``).
    """

    lo: int
    n: int
    a_rows: object
    b_near: object


def pair_sides(num, pairs, chunk, kept, later):
    """Yield ``(start, a, b, r, sides)`` per chunk of :func:`row_pairs` (:class:`Sides`).

    Every chunk is appended to ``kept`` (to be replayed to the assembly); the pairs whose ``b``
    is a row of a later chunk go to ``later`` as ``(b - g_lo, a, r)``, for the caller to add once
    all chunks are seen (bins over every row).  Not collective.
    """
    g_lo, g_hi = num.g_lo, num.g_hi
    for start, a, b, r, n_in in pairs:
        kept.append((start, a, b, r, n_in))
        lo = max(start - g_lo, 0)
        n = min(start + chunk, g_hi) - g_lo - lo
        # After the filter of row_pairs a < g_hi; lower halo copies a < g_lo are no rows.
        a_rows = slice(None) if start >= g_lo else np.flatnonzero(a >= g_lo)
        nb = b[:n_in]
        b_near = slice(0, n_in) if n_in == 0 or int(nb.max()) < g_hi else np.flatnonzero(nb < g_hi)
        far = np.flatnonzero(b[n_in:] < g_hi) + n_in
        if len(far):
            later.append((b[far] - g_lo, a[far], r[far]))
        yield start, a, b, r, Sides(lo, n, a_rows, b_near)


class RowMoments:
    """The kernel moments of every row, summed over the assembly's own pairs.

    The sums of :func:`sphpoisson.operators.moments` (``m0 = sum V_j W_ij``, ``m1 = sum V_j W_ij
    x_ji``, ``g0 = sum V_j grad_i W_ij``, ``M = sum V_j grad_i W_ij x_ji^T``) from which the
    consistency residuals come, and the distance to the nearest neighbour (``inf`` for a row
    with none in its support), without a second neighbour search: each pair ``a < b`` adds to
    row ``a`` with ``V_b`` and to row ``b`` with ``V_a``.  ``M = -sum V_j (W'/r) x_ji x_ji^T`` is
    symmetric, so only its distinct components are summed, with ``np.add.at`` on row numbers
    converted to ``intp`` once per pair end (numpy >= 1.25: faster than ``bincount``, which
    allocates and fills an output array per component).
    """

    def __init__(self, num, kernel, h):
        m, d = num.g_hi - num.g_lo, num.x.shape[1]
        self.num, self.kernel, self.h, self.d = num, kernel, h, d
        self.pairs = [(k, l) for k in range(d) for l in range(k, d)]
        # Rows of components: m0, m1 (d), g0 (d), the distinct components of M.
        self.total = np.zeros((1 + 2 * d + len(self.pairs), m))
        self.by_row = None        # the same sums row by row, (m, components), for the compiled loop
        self.nearest = np.full(m, np.inf)          # distance to the nearest neighbour in the support
        # Equal volumes: one number (Numbering.uniform scans every held volume: once, not per chunk).
        self.v0 = float(num.vol[0]) if num.uniform else None
        self.seconds = 0.0

    def add(self, a, b, r, engine="numpy"):
        """Add the pairs ``(a, b)`` at distances ``r`` (numbered as in :class:`Numbering`) and
        return ``dW/dr`` of the pairs, which the form's weights of the same pairs take rather than
        evaluate the kernel again; ``engine = "compiled"`` sums them in
        :func:`sphpoisson.compiled.add_moments`."""
        t = time.perf_counter()
        num, g_lo, g_hi, d, total = self.num, self.num.g_lo, self.num.g_hi, self.d, self.total
        w, dw = self.kernel.W_dW(r, self.h)
        q = dw / r                                      # W'/r (r > 0: coincident pairs raised)
        if engine == "compiled":
            from .compiled import add_moments
            if self.by_row is None:
                self.by_row = np.zeros(total.shape[::-1])
            add_moments(a, b, r, w, q, num.x, num.vol, self.v0 if self.v0 is not None else 0.0,
                        g_lo, g_hi, self.by_row, self.nearest)
            self.seconds += time.perf_counter() - t
            return dw
        x = [num.x[b, k] - num.x[a, k] for k in range(d)]            # x_b - x_a
        for end, other, sign in ((a, b, 1.0), (b, a, -1.0)):         # x_ji = sign (x_b - x_a)
            sel = np.flatnonzero((end >= g_lo) & (end < g_hi))
            if len(sel) == 0:
                continue
            full = len(sel) == len(end)
            row = np.subtract(end if full else end[sel], g_lo, dtype=np.intp)
            np.minimum.at(self.nearest, row, r if full else r[sel])
            vol = self.v0 if self.v0 is not None else num.vol[other if full else other[sel]]
            vw = vol * (w if full else w[sel])
            vq = vol * (q if full else q[sel])
            xs = x if full else [c[sel] for c in x]
            np.add.at(total[0], row, vw)
            for k in range(d):
                np.add.at(total[1 + k], row, sign * vw * xs[k])
                np.add.at(total[1 + d + k], row, -sign * vq * xs[k])       # grad_i W = -(W'/r) x_ji
            for c, (k, l) in enumerate(self.pairs):
                np.add.at(total[1 + 2 * d + c], row, -vq * xs[k] * xs[l])
        self.seconds += time.perf_counter() - t
        return dw

    def sums(self):
        """The sums as :func:`sphpoisson.operators.moments` gives them, the self term included."""
        num, d = self.num, self.d
        # The compiled loop sums into by_row alone (total stays zero, its pages never touched):
        # read it through a transposed view rather than adding a copy of it (3D memory).
        total = self.by_row.T if self.by_row is not None else self.total
        vol = num.vol[num.g_lo:num.g_hi]
        M = np.empty((len(vol), d, d))
        for c, (k, l) in enumerate(self.pairs):
            M[:, k, l] = M[:, l, k] = total[1 + 2 * d + c]
        return {"m0": total[0] + vol * float(self.kernel.W(np.zeros(1), self.h)[0]),
                "m1": total[1:1 + d].T.copy(), "g0": total[1 + d:1 + 2 * d].T.copy(), "M": M,
                "nearest": self.nearest}


ENGINES = ("compiled", "numpy")


def assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                  chunk=None, form=None, moments=False, engine="compiled"):
    """Build the CSR rows of the owned interior particles.  Not collective.

    Parameters
    ----------
    held : Particles
        Every particle this rank holds (owned first, then halo copies).
    unknown : ndarray
        Global unknown number of each held particle, -1 for boundary particles.
    boundary_value : ndarray
        Value carried by each held particle (only read for boundary particles).
    rows : ndarray
        Indices into ``held`` of the owned interior particles, in unknown order (``row0 + k``).
    kernel, h : the kernel and smoothing length
    sph : dict
        The case's ``[sph]`` table (``laplacian``, ``regularization``).
    source : ndarray
        ``f`` at the rows.
    chunk : int, optional
        Particles per chunk of the pair search (bounds the pair arrays in memory).
    form : optional
        The pair weights, an object with ``symmetric``, ``prepare(num, pairs, chunk)`` and
        ``weights(num, a, b, r, dW=None)`` (``dW``: the kernel's ``dW/dr`` at ``r`` where the
        moment sums evaluated it): a form of :mod:`sphpoisson.laplacians`
        (``laplacians.assembly_form(name, kernel, h, sph)``).  The engine knows no form: it must
        be given.
    moments : bool
        Also sum the kernel moments of the rows over the same pairs (:class:`RowMoments`; the
        consistency diagnostics), returned in ``Rows.moments``.
    engine : {"compiled", "numpy"}
        Who runs the pair search and the scatters: the C loops of :mod:`sphpoisson.compiled`, or
        numpy (the reference; its search is the run's ``sph.neighbour_search``).  The kernel and
        the form's weights are the same numpy functions in both.
    """
    chunk = chunk or DEFAULT_CHUNK
    if form is None:
        raise TypeError("assemble_rows needs a form (sphpoisson.laplacians.PairForm for a pair-weight "
                        "Laplacian)")
    symmetric = form.symmetric
    m = len(rows)
    num = number_held(held, unknown, boundary_value, rows, row0, n_global)
    if engine == "compiled":
        return _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments)
    if engine != "numpy":
        raise ValueError(f"assemble_rows: unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    n_int, g_lo, g_hi, column, bvalue = num.n_int, num.g_lo, num.g_hi, num.column, num.bvalue
    col_type = column.dtype
    n_held = len(num.x)
    search = [0.0]
    chunks = form.prepare(num, row_pairs(num, kernel.support * h, chunk, search), chunk)

    divisor = getattr(form, "source_divisor", None)     # (s_i L u)_i = f_i assembled as (L u)_i = f_i / s_i
    rhs = -held.volume[rows] * (source if divisor is None else source / divisor)
    boundary_diag = np.zeros(m)            # sum of V_i w_ij over the boundary partners j of row i
    neighbours = np.zeros(m, dtype=np.int32)
    out = _Output(m, col_type)
    sums = RowMoments(num, kernel, h) if moments else None
    pending = []           # lower couplings (row, column index, value) of rows in later chunks
    for start, a, b, r, n_in in chunks:
        block_end = start + chunk
        dw = sums.add(a, b, r) if sums is not None else None
        s, t_ba = form.weights(num, a, b, r, dW=dw)
        del dw
        del r
        np.negative(s, out=s)                          # the off-diagonal entry -V_a w_ab
        if t_ba is not s:
            np.negative(t_ba, out=t_ba)

        # Rows [c0, c1) complete in this chunk; c0 - 0 is the local row of index c0 + g_lo.
        c0, c1 = max(start, g_lo) - g_lo, min(block_end, g_hi) - g_lo
        base = c0 + g_lo
        a_row = a >= g_lo if start < g_lo else None   # None: all a are rows
        # Pairs whose b is no row of this block (later blocks, higher halo copies, boundary)
        # are few: they are handled by index lists.  In a block below g_hi these are exactly
        # the pairs that leave the block (the last ones).
        if block_end <= g_hi:
            far = np.arange(n_in, len(b))
            near = slice(0, n_in)
        else:
            far = np.flatnonzero(b >= g_hi)
            near = np.delete(np.arange(len(b)), far) if len(far) else slice(None)
        far_b = b[far]
        bnd = far[far_b >= n_int]                     # boundary partners (a is then a row)
        if len(bnd):
            ia = a[bnd] - base
            bs = s[bnd]
            _bincount_into(boundary_diag[c0:c1], ia, -bs)
            _bincount_into(rhs[c0:c1], ia, -bs * bvalue[b[bnd] - n_int])
            _bincount_into(neighbours[c0:c1], ia)
            del ia, bs
        # Lower couplings (row b, column a) of rows in later blocks wait.
        later = far[far_b < g_hi]
        if len(later):
            pending.append(((b[later] - g_lo).astype(np.int32), a[later], t_ba[later]))
        del far_b, later, far
        # Upper couplings (row a, column b): the pairs with a row a and an interior b.
        up = np.delete(np.arange(len(b)), bnd) if len(bnd) else slice(None)
        if a_row is not None:
            up = np.flatnonzero(a_row) if len(bnd) == 0 else up[a_row[up]]
        u_row, u_col, u_val = a[up] - base, b[up], s[up]
        # Lower couplings (row b, column a) with b a row of this block.
        l_row, l_col, l_val = b[near] - base, a[near], t_ba[near]
        del a, b, s, t_ba, up, near, bnd, a_row
        if c1 <= c0:
            continue
        now_row, now_col, now_val, keep_pending = [], [], [], []
        for pr, pc, pv in pending:
            sel = pr < c1
            if sel.all():
                now_row.append(pr - c0), now_col.append(pc), now_val.append(pv)
            elif sel.any():
                now_row.append(pr[sel] - c0), now_col.append(pc[sel]), now_val.append(pv[sel])
                rest = ~sel
                keep_pending.append((pr[rest], pc[rest], pv[rest]))
            else:
                keep_pending.append((pr, pc, pv))
        pending = keep_pending
        nrow = c1 - c0
        pieces = [(u_row, u_col, u_val), (l_row, l_col, l_val)] + list(zip(now_row, now_col, now_val))
        # Column range of the entries: upper couplings reach up to max(b); the lower ones of
        # this chunk have a >= start, those kept from earlier chunks go lower.
        c_lo = min([start] + [int(pc.min()) for _, pc, _ in pieces[2:] if len(pc)])
        c_hi = max([c1 + g_lo] + [int(u_col.max()) + 1 if len(u_col) else 0])
        n_off = sum(len(p[0]) for p in pieces)
        e_row = np.empty(n_off + nrow, dtype=np.int32)
        e_col = np.empty(n_off + nrow, dtype=np.int32 if n_held < 2**31 - 1 else np.int64)
        e_val = np.empty(n_off + nrow)
        pos = 0
        for pr, pc, pv in pieces:
            k = len(pr)
            e_row[pos:pos + k] = pr
            np.subtract(pc, c_lo, out=e_col[pos:pos + k], casting="unsafe")
            e_val[pos:pos + k] = pv
            pos += k
        del pieces, now_row, now_col, now_val, u_row, u_col, u_val, l_row, l_col, l_val
        # Diagonal: minus the sum of the row's couplings, plus its boundary partners.
        diag = np.zeros(nrow)
        _bincount_into(diag, e_row[:n_off], e_val[:n_off])
        np.subtract(boundary_diag[c0:c1], diag, out=diag)
        local = np.arange(nrow, dtype=np.int32)
        e_row[n_off:] = local
        e_col[n_off:] = local + (base - c_lo)
        e_val[n_off:] = diag
        idx, val = out.reserve(c0, nrow, len(e_val))
        ptr, idx, val = sorted_csr(nrow, e_row, e_col, e_val, c_hi - c_lo, idx, val)
        del e_row, e_col, e_val, diag
        np.take(column[c_lo:], idx, out=idx)            # interior index -> global column
        neighbours[c0:c1] += (np.diff(ptr) - 1).astype(np.int32)
        out.commit(c0, ptr)
        del ptr, idx, val
    if any(len(p[0]) for p in pending):                  # pragma: no cover - internal invariant
        raise RuntimeError("assemble_rows: couplings left for rows that were never completed")
    del pending, num, bvalue, column

    indptr, indices, data = out.finish()
    del out
    if sums is None:
        return Rows(indptr, indices, data, rhs, neighbours, symmetric, search[0])
    return Rows(indptr, indices, data, rhs, neighbours, symmetric, search[0], sums.sums(), sums.seconds)


def _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments):
    """:func:`assemble_rows` with the loops of :mod:`sphpoisson.compiled`.

    The partners of every row are counted first (a pass of the search that stores no pair), so
    each row gets its exact slots in the final arrays; the chunks of pairs are then scattered
    straight into them, and each row is sorted once at the end.
    """
    from . import compiled
    if num.column.dtype != np.int32:
        raise ValueError("sph.engine = \"compiled\" numbers columns in int32: at most 2**31 - 2 unknowns "
                         "(use sph.engine = \"numpy\")")
    clock = time.perf_counter
    g_lo, g_hi, n_int = num.g_lo, num.g_hi, num.n_int
    m = g_hi - g_lo
    t = clock()
    cells = compiled.CellPairs(num, kernel.support * h)
    n_int_partners, n_partners = cells.count()
    search = [clock() - t]                    # the seconds of the search: this pass, then the chunks
    indptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(n_int_partners, out=indptr[1:])
    indptr[1:] += np.arange(1, m + 1)                   # and the diagonal
    indices = _touched(int(indptr[-1]), num.column.dtype)
    data = _touched(int(indptr[-1]), np.float64)
    fill = indptr[:-1] + 1                    # slot 0 of every row is its diagonal
    diag = np.zeros(m)
    sums = RowMoments(num, kernel, h) if moments else None
    pairs = row_pairs(num, cells.radius, chunk, search, source=cells.chunks(chunk))
    chunks = form.prepare(num, pairs, chunk)
    # After prepare: a form may divide the source by what it summed there.
    divisor = getattr(form, "source_divisor", None)     # (s_i L u)_i = f_i assembled as (L u)_i = f_i / s_i
    rhs = -held.volume[rows] * (source if divisor is None else source / divisor)
    for start, a, b, r, n_in in chunks:
        dw = sums.add(a, b, r, engine="compiled") if sums is not None else None
        s, t_ba = form.weights(num, a, b, r, dW=dw)
        del r, dw
        compiled.scatter_pairs(a, b, s, t_ba, g_lo, g_hi, n_int, num.column, num.bvalue, fill, indices, data,
                               diag, rhs)
        del a, b, s, t_ba
    if not np.array_equal(fill, indptr[1:]):     # pragma: no cover - internal invariant
        raise RuntimeError("assemble_rows: the pairs scattered differ from the pairs counted")
    compiled.finish_rows(indptr, indices, data, diag, num.column[g_lo:g_hi])
    indptr = indptr.astype(index_type(int(indptr[-1]) + 1))
    if sums is None:
        return Rows(indptr, indices, data, rhs, n_partners, form.symmetric, search[0])
    return Rows(indptr, indices, data, rhs, n_partners, form.symmetric, search[0], sums.sums(), sums.seconds)


def _touched(n, dtype):
    """An array of ``n`` zeros whose pages are already mapped.  The scatter writes each row's
    slots as its pairs come, all over the arrays: taking the page faults in that order was
    measured to cost 4-5x a sequential fill first (0.37 s against 0.07 s at 11M entries)."""
    out = np.empty(n, dtype=dtype)
    out.fill(0)
    return out
