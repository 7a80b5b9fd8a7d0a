"""The assembly's pair loops, compiled: its neighbour search and its scatters.

The numpy assembly (:func:`sphpoisson.assembly.assemble_rows` with ``engine="numpy"``) spends
most of its time on bookkeeping, not arithmetic: candidate pairs from k-d trees, index lists,
counting sorts, ``np.add.at``.  This module replaces exactly that bookkeeping with loops in C
(``sphpoisson/_pairloops.c``, built by pip with the package).  The kernels
(:mod:`sphpoisson.kernels`) and the Laplacian forms (:mod:`sphpoisson.laplacians`) stay numpy
functions evaluated on the pair arrays of each chunk, so a new kernel or form is still one
registry entry and both engines use it; the one exception is the Fatehi-Manzari form, whose
moment sums, small solves and weights were most of its assembly in numpy and have loops of their
own (``sphpoisson/_fmloops.c``), its numpy passes staying their reference.

* :class:`CellPairs` - a cell list over the held particles (cells at least one support radius
  wide, points listed cell by cell by increasing index).  :meth:`CellPairs.count` counts every
  row's partners without storing a pair (:func:`count_pairs` counts them from pairs a form
  kept); :meth:`CellPairs.chunks` yields the pairs ``a < b``
  that touch a row in the chunk format of :func:`sphpoisson.neighbours.unique_pair_chunks`
  (partners inside the chunk first).  The predicate is the numpy one: the float64 distance
  summed as :func:`sphpoisson.neighbours.distances` sums it, ``r <= radius``, so both engines
  find the same pairs.
* :func:`scatter_pairs` - the entries of one chunk of pairs into preallocated CSR rows (the
  counts give each row its exact length, so nothing waits in a pending list and nothing is
  concatenated at the end); :func:`finish_rows` puts the diagonals in and sorts each row.
* :func:`add_moments` - the kernel moments of the consistency diagnostics, both ends of a pair.
* :func:`fm_moments`, :func:`fm_rows`, :func:`fm_weights` - the Fatehi-Manzari form
  (:mod:`sphpoisson.laplacians.fatehi_manzari`, whose numpy passes they are tested against): its
  moments summed into both rows of a pair, each row's small solves, then both rows' weights.
* :func:`gmls_neighbours`, :func:`gmls_rows`, :func:`gmls_weights` - the GMLS form
  (:mod:`sphpoisson.laplacians.gmls`, whose numpy passes they are tested against): each row's
  neighbour list from the pairs, each row's least-squares system by Householder QR, then both
  rows' weights (``sphpoisson/_gmlsloops.c``).

The C loops take particle indices as int32 (offsets as int64): a rank holds fewer than 2**31
particles.  Why not numba: importing it and loading its cached loops costs each MPI rank more
start-up time and memory (LLVM) than the loops it would compile save on the small default case
(docs/dev/performance.md).
"""

import numpy as np

from . import _fmloops, _gmlsloops, _pairloops
from .particles import bounding_box

# Cells per held particle at most: a sparse or elongated set gets wider cells (any width above
# the radius finds the same pairs), so the cell arrays stay O(n).
_MAX_CELLS_PER_POINT = 4
_INDEX = np.int32


def _check_size(n):
    if n >= np.iinfo(_INDEX).max:
        raise ValueError(f"sph.engine = \"compiled\" numbers at most 2**31 - 2 particles per rank (got {n}); "
                         "use more ranks or sph.engine = \"numpy\"")


class CellPairs:
    """A cell list over the assembly's numbering, for its pairs ``a < b`` that touch a row.

    Parameters
    ----------
    num : :class:`sphpoisson.assembly.Numbering`
        Rows ``[g_lo, g_hi)``, interior particles below ``n_int``.
    radius : float
        The support radius; pairs ``r <= radius``.
    """

    def __init__(self, num, radius):
        x = np.asarray(num.x, dtype=np.float64)
        n, d = x.shape
        _check_size(n)
        self.radius = float(radius)
        self.g_lo, self.g_hi, self.n_int = int(num.g_lo), int(num.g_hi), int(num.n_int)
        lo, hi = bounding_box(x) if n else (np.zeros(d), np.zeros(d))
        extent = hi - lo
        # Cells one radius wide (with a relative margin, so that a point exactly one radius away
        # is never two cells off), widened until the grid has at most a few cells per point.
        width = self.radius * (1.0 + 1e-9) + 1e-300
        while np.prod(np.floor(extent / width) + 1.0) > _MAX_CELLS_PER_POINT * max(n, 1):
            width *= 1.5
        self.inv = 1.0 / width
        dims = np.floor(extent / width).astype(np.int64) + 1 if n else np.ones(d, dtype=np.int64)
        # Three axes for the one loop nest of the C search: zero coordinates, one cell.
        pad = 3 - d
        if d == 3 and x.flags.c_contiguous:
            self.x3 = x                                # already the layout: no copy (3D memory)
        else:
            self.x3 = np.zeros((n, 3))
            self.x3[:, :d] = x
        self.lo3 = np.pad(lo, (0, pad))
        self.dims3 = np.pad(dims, (0, pad), constant_values=1).astype(np.int64)
        self.order = np.empty(n, dtype=_INDEX)
        self.cell_start = np.empty(int(np.prod(dims)) + 1, dtype=np.int64)
        self.xs = np.empty((n, 3))                     # coordinates in cell order: read in sequence
        _pairloops.cells(self.x3, self.lo3, self.inv, self.dims3, self.order, self.cell_start, self.xs)
        self._capacity = 0
        self._dim = d

    def pairs_per_particle(self):
        """An estimate, before any search, of the pairs ``a < b`` per particle: the mean number
        of points per cell times the ball of the radius over a cell's volume, halved: within
        about 20 % of the true count on lattices and in a disk; it only sizes the chunks."""
        ball = {1: 2.0, 2: np.pi, 3: 4.0 * np.pi / 3.0}[self._dim] * self.radius ** self._dim
        points_per_cell = len(self.order) / max(len(self.cell_start) - 1, 1)
        return 0.5 * points_per_cell * ball * self.inv ** self._dim

    def _visit(self, a0, a1, block_end, emit, a_out, b_out, r_out, n_int_partners, n_partners, column=None):
        return _pairloops.visit(self.x3, self.order, self.xs, self.cell_start, self.lo3, self.inv, self.dims3,
                                self.radius, a0, a1, block_end, self.g_lo, self.g_hi, self.n_int, emit,
                                a_out, b_out, r_out, n_int_partners, n_partners,
                                np.zeros(0, dtype=_INDEX) if column is None else column, column is not None)

    def count(self, column=None):
        """``(interior, all)`` partners of every row (``g_hi - g_lo`` each, int32).  Given the
        interior particles' ``column`` (int32), a row counts an interior partner only where that
        partner's column is above its own: the entries of the rows' upper triangle."""
        m = self.g_hi - self.g_lo
        n_int_partners = np.zeros(m, dtype=np.int32)
        n_partners = np.zeros(m, dtype=np.int32)
        none_i, none_r = np.zeros(0, dtype=_INDEX), np.zeros(0)
        self._visit(0, self.g_hi, self.g_hi, False, none_i, none_i, none_r, n_int_partners, n_partners,
                    None if column is None else np.ascontiguousarray(column, dtype=_INDEX))
        return n_int_partners, n_partners

    def chunks(self, chunk):
        """Yield ``(start, a, b, r, n_inside)`` for the chunks ``[start, start + chunk)`` below
        ``g_hi``, as :func:`sphpoisson.neighbours.unique_pair_chunks` does, keeping only the pairs
        that touch a row (those :func:`sphpoisson.assembly.row_pairs` keeps)."""
        none = np.zeros(0, dtype=np.int32)
        if not self._capacity:            # the first chunk's room from the estimate, not by doubling
            self._capacity = int(1.25 * self.pairs_per_particle() * chunk) + 1024
        for start in range(0, self.g_hi, chunk):
            end = min(start + chunk, self.g_hi)
            while True:
                cap = max(self._capacity, 1024)
                a = np.empty(cap, dtype=_INDEX)
                b = np.empty(cap, dtype=_INDEX)
                r = np.empty(cap)
                n_in, n_out = self._visit(start, end, start + chunk, True, a, b, r, none, none)
                if n_in >= 0:
                    break
                self._capacity = 2 * cap           # too small: again, with twice the room
            k = n_in + n_out                       # packed at the front by the C loop
            a, b, r = a[:k], b[:k], r[:k]
            # The next chunk is alike: reserve this one's size with a margin.
            self._capacity = max(self._capacity, int(1.25 * (n_in + n_out)) + 1024)
            yield start, a, b, r, n_in


def count_pairs(chunks, g_lo, g_hi, n_int):
    """``(interior, all)`` partners of every row ``[g_lo, g_hi)`` among the pairs of ``chunks``
    (``(start, a, b, r, n_in, ...)`` items): what :meth:`CellPairs.count` counts, from pairs already
    found."""
    n_int_partners = np.zeros(g_hi - g_lo, dtype=np.int32)
    n_partners = np.zeros(g_hi - g_lo, dtype=np.int32)
    for item in chunks:
        _pairloops.count_pairs(item[1], item[2], g_lo, g_hi, n_int, n_int_partners, n_partners)
    return n_int_partners, n_partners


def scatter_pairs(a, b, s, t, g_lo, g_hi, n_int, column, bvalue, fill, indices, data, diag, rhs, upper=False):
    """Add the pairs ``a < b`` of one chunk to the rows ``[g_lo, g_hi)``.

    ``s = V_a w_ab`` (row ``a``), ``t = V_b w_ba`` (row ``b``; ``s`` itself for a symmetric
    form).  A row's interior partner ``j`` (``j < n_int``) becomes the entry
    ``(column[j], -V_i w_ij)`` at the row's next free slot ``fill``; every partner adds
    ``V_i w_ij`` to the row's ``diag``, and a boundary partner (value ``bvalue[j - n_int]``)
    adds ``V_i w_ij u_j`` to its ``rhs``.  ``upper``: only the entries whose column is above the
    row's own are written (the slots :meth:`CellPairs.count` counts with ``column``).
    """
    _pairloops.scatter(a, b, np.ascontiguousarray(s, dtype=np.float64), np.ascontiguousarray(t, dtype=np.float64),
                       g_lo, g_hi, n_int, column, np.ascontiguousarray(bvalue, dtype=np.float64), fill, indices,
                       data, diag, rhs, bool(upper))


def finish_rows(indptr, indices, data, diag, own_column):
    """Put each row's diagonal in its first slot and sort every row by column."""
    _pairloops.finish(indptr, indices, data, diag, own_column)


def add_moments(a, b, r, w, q, x, vol, v0, g_lo, g_hi, total, nearest):
    """Kernel moments of the rows ``[g_lo, g_hi)`` over the pairs ``(a, b)``.

    ``total[row]`` holds the components of :class:`sphpoisson.assembly.RowMoments` (row by
    row: one cache line per pair end); ``w = W(r)``, ``q = W'(r)/r``; the volume of the other
    end is ``vol[...]``, or ``v0`` for every particle where ``v0 > 0``; ``nearest`` keeps the
    smallest ``r`` of each row.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    _pairloops.moments(a, b, r, w, q, x, x.shape[1], np.ascontiguousarray(vol, dtype=np.float64), v0, g_lo,
                       g_hi, total, nearest)


def row_stats(indptr, indices, data, row0, n_local):
    """``(dnnz, norm_inf)`` of CSR rows with global int32 columns: the entries of each row inside
    the diagonal block ``[row0, row0 + n_local)`` (int32) and ``max_i sum_j |a_ij|``, one pass."""
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    dnnz = np.empty(len(indptr) - 1, dtype=np.int32)
    worst = _pairloops.row_stats(indptr, np.ascontiguousarray(indices, dtype=_INDEX),
                                 np.ascontiguousarray(data, dtype=np.float64), row0, n_local, dnnz)
    return dnnz, worst


def drop_small(indptr, indices, data, row0, tol, scale=None, off_cols=None, off_scale=None, lumps=None):
    """CSR rows (global int32 columns, the diagonal of row ``i`` in column ``row0 + i``) without
    their off-diagonal entries ``|a_ij| < tol |a_ii|`` or, given ``scale``, ``|a_ij| < tol
    sqrt(|a_ii| |a_jj|)``, ``|a_jj|`` being ``scale[j - row0]`` for this rank's columns and
    ``off_scale`` at ``j``'s place in the sorted ``off_cols`` for the others (0 for a column in
    neither).  Each row's dropped entries are added to its diagonal (row sums kept); rows without
    a diagonal entry are kept whole.  ``lumps``: ``(col_lump, off_lump)``, float64 arrays of
    ``scale``'s and ``off_cols``' lengths, to which each dropped entry is also added at its column
    (for the rows of an upper triangle, whose mirrored entries are dropped too).  One pass;
    returns new ``(indptr int64, indices, data)``."""
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    nnz = int(indptr[-1])
    out_ptr = np.empty(len(indptr), dtype=np.int64)
    out_j = np.empty(nnz, dtype=_INDEX)          # reserved, not touched: only what is kept is written
    out_v = np.empty(nnz)
    f64 = (lambda a: np.ascontiguousarray(np.zeros(0) if a is None else a, dtype=np.float64))
    col_lump, off_lump = lumps if lumps is not None else (np.zeros(0), np.zeros(0))
    kept = _pairloops.drop_small(indptr, np.ascontiguousarray(indices, dtype=_INDEX),
                                 np.ascontiguousarray(data, dtype=np.float64), row0, float(tol), f64(scale),
                                 np.ascontiguousarray(np.zeros(0) if off_cols is None else off_cols, dtype=_INDEX),
                                 f64(off_scale), out_ptr, out_j, out_v, col_lump, off_lump)
    out_j.resize(kept, refcheck=False)
    out_v.resize(kept, refcheck=False)
    return out_ptr, out_j, out_v


def keep_upper(indptr, indices, data, row0):
    """Keep the entries of CSR rows (global int32 columns) in columns ``>= row0 + i`` of their row
    ``i``, in place: ``indptr`` (int64) is rewritten and the kept entries moved to the front of
    ``indices`` and ``data`` (which are not resized).  Returns the number kept."""
    return _pairloops.keep_upper(indptr, indices, data, row0)


def mirror_upper(kp, kj, kv, row0, received):
    """The whole rows of a symmetric matrix from this rank's rows of its upper triangle (CSR,
    int64 ``kp``, int32 global columns, sorted) and ``received``, the mirrored entries of other
    ranks' rows in this rank's rows (a CSR ``(ptr, cols, vals)`` of columns below ``row0``,
    sorted).  Returns ``(indptr int64, indices int32, data)``, sorted rows."""
    m = len(kp) - 1
    kj = np.ascontiguousarray(kj, dtype=_INDEX)
    # The mirrors each row gets from this rank: its column's count among the upper rows' entries
    # in this rank's columns, less its own diagonal.
    mine = kj[kj < row0 + m]
    mirrored = np.bincount(mine - row0, minlength=m)
    del mine
    own = np.flatnonzero(np.diff(kp) > 0)
    mirrored[own[kj[np.asarray(kp[:-1])[own]] == row0 + own]] -= 1
    out_ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(np.diff(received[0]) + mirrored + np.diff(kp), out=out_ptr[1:])
    out_j = np.empty(int(out_ptr[-1]), dtype=_INDEX)
    out_v = np.empty(int(out_ptr[-1]))
    _pairloops.mirror_upper(np.ascontiguousarray(kp, dtype=np.int64), kj, np.ascontiguousarray(kv, dtype=np.float64),
                            row0, np.ascontiguousarray(received[0], dtype=np.int64),
                            np.ascontiguousarray(received[1], dtype=_INDEX),
                            np.ascontiguousarray(received[2], dtype=np.float64), out_ptr, np.empty(m, dtype=np.int64),
                            out_j, out_v)
    return out_ptr, out_j, out_v


def split_block(indptr, indices, data, row0, n_local, n_off):
    """Split CSR rows (global int32 columns, int64 ``indptr``) in place into PETSc's diagonal and
    off-diagonal blocks: the entries inside ``[row0, row0 + n_local)`` are moved to the front of
    ``indices``/``data`` with local columns and ``indptr`` rewritten (the arrays are not
    resized); the others, ``n_off`` of them, are returned as new ``(off_ptr, off_j, off_v)``
    with global columns.  Returns ``(n_inside, (off_ptr, off_j, off_v))``."""
    off_ptr = np.empty(len(indptr), dtype=np.int64)
    off_j = np.empty(n_off, dtype=_INDEX)
    off_v = np.empty(n_off)
    inside = _pairloops.split_block(indptr, indices, data, row0, n_local, off_ptr, off_j, off_v)
    return inside, (off_ptr, off_j, off_v)


def abs_diagonal(indptr, indices, data, row0):
    """``|a_ii|`` of CSR rows with global int32 columns (row ``i``'s diagonal in column
    ``row0 + i``; 0 for a row without one), one pass."""
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    diag = np.empty(len(indptr) - 1)
    _pairloops.abs_diagonal(indptr, np.ascontiguousarray(indices, dtype=_INDEX),
                            np.ascontiguousarray(data, dtype=np.float64), row0, diag)
    return diag


def sign_sums(indptr, indices, data, row0, mirror=False):
    """``(d, q, p)`` of CSR rows with global int32 columns: each row's diagonal, off-diagonal
    magnitude sum and positive off-diagonal sum, one pass; ``mirror``: the rows are an upper
    triangle, and each off-diagonal entry also counts in its column's row where that row is one
    of these (:func:`sphpoisson.assembly.stability.row_stability`)."""
    indptr = np.ascontiguousarray(indptr, dtype=np.int64)
    m = len(indptr) - 1
    d, q, p = np.empty(m), np.empty(m), np.empty(m)
    _pairloops.sign_sums(indptr, np.ascontiguousarray(indices, dtype=_INDEX),
                         np.ascontiguousarray(data, dtype=np.float64), row0, bool(mirror), d, q, p)
    return d, q, p


def abs_sums(indptr, indices, data, row_sums, col_sums):
    """``row_sums[i] += sum_k |a_ik|`` and ``col_sums[j] += |a_ij|`` over CSR rows (int32 row
    pointers and columns, every column below ``len(col_sums)``), one pass."""
    _pairloops.abs_sums(np.ascontiguousarray(indptr, dtype=_INDEX), np.ascontiguousarray(indices, dtype=_INDEX),
                        np.ascontiguousarray(data, dtype=np.float64), row_sums, col_sums)


def rows_sorted(indptr, indices):
    """Whether the columns (int32) increase strictly within every CSR row, one pass."""
    return _pairloops.rows_sorted(np.ascontiguousarray(indptr, dtype=np.int64), indices)


def count_outside(indices, lo, hi):
    """The int32 ``indices`` outside ``[lo, hi)``."""
    return _pairloops.count_outside(indices, lo, hi)


def _monomial_table(monomials, degree):
    return np.ascontiguousarray(np.array(monomials, dtype=np.int32).reshape(-1, degree))


def fm_moments(a, b, r, dw, x, vol, v0, g_lo, g_hi, odd, even, total):
    """The Fatehi-Manzari moments of the rows ``[g_lo, g_hi)`` over the pairs ``(a, b)``.

    ``total[row]`` holds ``S`` then ``U`` (one component per monomial of ``odd``, degree 3) then
    ``R`` (``even``, degree 4) of :class:`sphpoisson.laplacians.fatehi_manzari.Moments`: with
    ``e`` the direction from ``b`` to ``a``, row ``a`` adds ``V_b dW`` times ``e^3``, ``r^2 e^3``
    and ``r e^4``, row ``b`` the same with ``V_a`` and ``-e``.  ``v0 > 0``: every volume is ``v0``.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    _fmloops.fm_moments(a, b, r, np.ascontiguousarray(dw, dtype=np.float64), x, x.shape[1],
                          np.ascontiguousarray(vol, dtype=np.float64), v0, g_lo, g_hi,
                          _monomial_table(odd, 3), _monomial_table(even, 4), total)


def _component_table(monomials, d):
    """``table[(a d + b) d + ...]``: the index in ``monomials`` (sorted axis tuples) of the
    monomial with axes ``a, b, ...`` in any order."""
    degree = len(monomials[0])
    where = {mono: k for k, mono in enumerate(monomials)}
    table = np.empty(d ** degree, dtype=np.int32)
    for flat in range(d ** degree):
        axes = np.unravel_index(flat, (d,) * degree)
        table[flat] = where[tuple(sorted(int(x) for x in axes))]
    return table


def fm_rows(total, d, odd, even, singular_condition, cancelled, coef):
    """The row tensors of the Fatehi-Manzari form from the moments of :func:`fm_moments`.

    Row ``k`` of ``coef`` (a C-contiguous (m, width) block) receives the coefficients of the
    quadratic ``e . B e`` (one per pair of axes, off-diagonal ones doubled) then ``c``, as
    :func:`sphpoisson.laplacians.fatehi_manzari.row_tensors` computes them (its tests and
    thresholds: ``singular_condition``, ``cancelled``).  Returns the rows that fall back to MCG
    (their coefficients zero).
    """
    if not coef.flags.c_contiguous:
        raise ValueError("fm_rows: coef must be C-contiguous")
    bad = np.zeros(len(total), dtype=np.uint8)
    _fmloops.fm_rows(np.ascontiguousarray(total, dtype=np.float64), d, _component_table(odd, d),
                       _component_table(even, d), float(singular_condition), float(cancelled), coef,
                       coef.shape[1], bad)
    return bad.view(bool)


def fm_weights(a, b, r, dw, x, vol, v0, coef, quad):
    """``(V_a w_ab, V_b w_ba)`` of the Fatehi-Manzari form for the pairs ``(a, b)``.

    ``coef[k]`` holds particle ``k``'s coefficients of the quadratic ``e . B e`` (one per pair of
    axes in ``quad``) followed by its vector ``c`` (zero off the rows):
    ``V_a w_ab = -V_a V_b dW [2 (e . B_a e) / r + c_a . e]`` and
    ``V_b w_ba = -V_a V_b dW [2 (e . B_b e) / r - c_b . e]``, ``e`` from ``b`` to ``a``.
    """
    x = np.ascontiguousarray(x, dtype=np.float64)
    s = np.empty(len(r))
    t = np.empty(len(r))
    _fmloops.fm_weights(a, b, r, np.ascontiguousarray(dw, dtype=np.float64), x, x.shape[1],
                          np.ascontiguousarray(vol, dtype=np.float64), v0, coef, _monomial_table(quad, 2), s, t)
    return s, t


def gmls_neighbours(chunks, g_lo, g_hi):
    """Every row's neighbours from the pairs ``(a, b)`` of ``chunks`` (items ``(start, a, b, r,
    ...)``): ``(ptr, nbr, dist)``, the neighbours of row ``g_lo + k`` being
    ``nbr[ptr[k]:ptr[k + 1]]`` (numbered indices, int32) at distances ``dist`` there, in the
    order the pairs come."""
    m = g_hi - g_lo
    count = np.zeros(m, dtype=np.int64)
    for item in chunks:
        _gmlsloops.gmls_count(item[1], item[2], g_lo, g_hi, count)
    ptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(count, out=ptr[1:])
    nbr = np.empty(int(ptr[-1]), dtype=_INDEX)
    dist = np.empty(int(ptr[-1]))
    fill = ptr[:-1].copy()
    for item in chunks:
        _gmlsloops.gmls_fill(item[1], item[2], np.ascontiguousarray(item[3], dtype=np.float64), g_lo, g_hi, fill,
                             nbr, dist)
    return ptr, nbr, dist


def gmls_rows(ptr, nbr, dist, x, g_lo, nearest, reach, shape, exponents, target, limit, coef, radius, foot=None,
              normal=None, nearest_constrained=None):
    """The fits of the GMLS rows ``g_lo + k`` (:mod:`sphpoisson.laplacians.gmls`).

    Row ``i``'s neighbours are ``nbr[ptr[k]:ptr[k+1]]`` at distances ``dist`` there; its radius
    ``rho_i`` (into ``radius[i]``) is the distance of its ``nearest``-th neighbour, at most
    ``reach``; its points are the neighbours within ``rho_i``, weighted
    ``exp(-(shape r / rho_i)^2)``, and its matrix ``diag(sqrt(omega)) P``, ``P`` the monomials of
    ``exponents`` at ``(x_j - x_i) / rho_i``, is factorised by Householder QR:
    ``coef[i] = R^-1 R^-T target / rho_i^2`` (``coef``: n_held x monomials, C order).  Returns the
    Frobenius condition of each row's matrix, the rows that fall back (rank-deficient, fewer
    points than monomials, or a condition above ``limit``; their coefficients zero) and each row's
    weight of the flux: a row whose ``foot`` (the offset of its nearest Neumann wall point, NaN
    for none; ``normal`` the wall's there) fits on its ``nearest_constrained`` nearest neighbours
    (default ``nearest``) and, where the foot lies within ``rho_i``, under the constraint
    ``n . grad p(foot) = q``: its Laplacian gains ``flux_weight q``.
    """
    if not coef.flags.c_contiguous:
        raise ValueError("gmls_rows: coef must be C-contiguous")
    m = len(ptr) - 1
    d = x.shape[1]
    cond = np.empty(m)
    bad = np.zeros(m, dtype=np.uint8)
    flux_weight = np.zeros(m)
    x = np.ascontiguousarray(x, dtype=np.float64)
    foot = np.full((m, d), np.nan) if foot is None else np.ascontiguousarray(foot, dtype=np.float64)
    normal = np.zeros((m, d)) if normal is None else np.ascontiguousarray(normal, dtype=np.float64)
    _gmlsloops.gmls_rows(ptr, nbr, np.ascontiguousarray(dist, dtype=np.float64), x, d, g_lo, int(nearest),
                         int(nearest_constrained or nearest), float(reach), float(shape),
                         np.ascontiguousarray(exponents, dtype=np.int32),
                         np.ascontiguousarray(target, dtype=np.float64), float(limit), foot, normal, coef, radius,
                         cond, bad, flux_weight)
    return cond, bad.view(bool), flux_weight


def gmls_weights(a, b, r, x, radius, shape, vol, v0, coef, exponents):
    """``(V_a w_ab, V_b w_ba)`` of the GMLS form for the pairs ``(a, b)``:
    ``w_ab = exp(-(shape r / rho_a)^2) p((x_b - x_a) / rho_a) . coef[a]`` (0 beyond ``rho_a =
    radius[a]``), ``w_ba`` from ``b``'s side (``v0 > 0``: every volume is ``v0``)."""
    x = np.ascontiguousarray(x, dtype=np.float64)
    s = np.empty(len(a))
    t = np.empty(len(a))
    _gmlsloops.gmls_weights(a, b, np.ascontiguousarray(r, dtype=np.float64), x, x.shape[1], radius, float(shape),
                            np.ascontiguousarray(vol, dtype=np.float64), float(v0), coef,
                            np.ascontiguousarray(exponents, dtype=np.int32), s, t)
    return s, t
