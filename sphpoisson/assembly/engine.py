"""The assembly engines: the owned rows in CSR form from the pairs, the form's weights and the
boundary values (:func:`assemble_rows`; the method is the docstring of :mod:`sphpoisson.assembly`)."""

import time

import numpy as np

from ..neighbours import index_type
from .csr import Rows, upper_triangle
from .moments import RowMoments
from .numbering import number_held, row_pairs

DEFAULT_CHUNK = 1 << 14   # particles per chunk of the pair search: its entries stay in cache
# The compiled engine's chunks hold at most about this many pairs (fewer particles per chunk where
# each has many partners): a chunk's pair arrays and the form's temporaries over them, ~70 B a
# pair, stand on top of the CSR rows at the assembly's memory peak.  3D at h = 1.3 dx (39 pairs a
# particle): 16384 particles made 50 MiB, 6700 make 20 MiB.
PAIRS_PER_CHUNK = 1 << 18


ENGINES = ("compiled", "numpy")


def assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                  chunk=None, form=None, moments=False, engine="compiled", upper=False, boundary_coupling=False):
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
        Particles per chunk of the pair search (bounds the pair arrays in memory); by default
        :data:`DEFAULT_CHUNK`, and for the compiled engine fewer where a chunk would hold more
        than about :data:`PAIRS_PER_CHUNK` pairs.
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
    upper : bool
        Keep only each row's entries in columns at or above its own (the upper triangle of a
        symmetric matrix, half its memory; ``Rows.upper``, and ``Rows.nnz`` still counts the
        whole matrix's entries).  The compiled engine never holds the rest; the numpy engine
        assembles the whole rows and cuts them (the reference).
    boundary_coupling : bool
        Also return, in ``Rows.boundary_coupling``, the boundary values' part of the right-hand
        side as a matrix: ``rhs = -V f + C @ boundary_value`` with ``C`` (rows x held particles,
        scipy CSR) nonzero at the boundary particles in the rows' supports; a solve of new
        boundary data then needs no pair search (:class:`BoundaryCoupling`).
    """
    if form is None:
        raise TypeError("assemble_rows needs a form (sphpoisson.laplacians.PairForm for a pair-weight "
                        "Laplacian)")
    num = number_held(held, unknown, boundary_value, rows, row0, n_global)
    num.engine = engine
    if engine == "compiled":
        return _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments, upper,
                                  BoundaryCoupling(num) if boundary_coupling else None)
    chunk = chunk or DEFAULT_CHUNK
    if upper:
        whole = assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                              chunk=chunk, form=form, moments=moments, engine=engine,
                              boundary_coupling=boundary_coupling)
        whole.indptr, whole.indices, whole.data = upper_triangle(whole.indptr, whole.indices, whole.data, row0)
        whole.upper = True
        return whole
    if engine != "numpy":
        raise ValueError(f"assemble_rows: unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    return _assemble_numpy(num, held, rows, n_global, kernel, h, source, chunk, form, moments,
                           BoundaryCoupling(num) if boundary_coupling else None)


class BoundaryCoupling:
    """The weights with which the boundary particles' values enter the rows' right-hand sides,
    gathered from the pairs as they are scattered (``rhs_i += V_i w_ij u_j`` for a boundary
    partner ``j`` of row ``i``).  Not collective."""

    def __init__(self, num):
        self.num, self.parts = num, []

    def add(self, a, b, s):
        """The pairs ``a < b`` of a chunk with weight ``s`` of row ``a``: those whose ``b`` is a
        boundary particle (``a`` then is a row or a halo copy)."""
        num = self.num
        keep = (b >= num.n_int) & (a >= num.g_lo) & (a < num.g_hi)
        if keep.any():
            self.parts.append((a[keep] - num.g_lo, b[keep], np.asarray(s)[keep]))

    def matrix(self):
        """``C``: rows x held particles (scipy CSR, the held particles' own numbering)."""
        import scipy.sparse as sp
        num = self.num
        i, j, w = (np.concatenate([p[k] for p in self.parts]) if self.parts else np.zeros(0, dtype)
                   for k, dtype in ((0, np.int64), (1, np.int64), (2, np.float64)))
        C = sp.csr_matrix((w, (i, num.order[j])), shape=(num.g_hi - num.g_lo, len(num.order)))
        C.sum_duplicates()
        return C


def _assemble_numpy(num, held, rows, n_global, kernel, h, source, chunk, form, moments, coupling=None):
    """:func:`assemble_rows` in numpy, the reference: each pair's entries as COO triplets, summed
    into sorted CSR by scipy.

    A pair ``(a, b)`` with weights ``s = V_a w_ab`` and ``t = V_b w_ba`` gives row ``a`` the
    coupling ``-s`` at column ``b`` (``b`` interior) or ``s u_b`` on its right-hand side (``b`` a
    boundary particle), and ``s`` on its diagonal; row ``b`` likewise with ``t``.
    """
    import scipy.sparse as sp
    g_lo, g_hi, n_int, column = num.g_lo, num.g_hi, num.n_int, num.column
    m = g_hi - g_lo
    search = [0.0]
    chunks = form.prepare(num, row_pairs(num, kernel.support * h, chunk, search), chunk)
    rhs = _source_rhs(held, rows, source, form)        # after prepare: it may scale the source
    local = np.arange(m)
    coo_row, coo_col, coo_val = [local], [column[g_lo:g_hi]], [np.zeros(m)]   # every row has a diagonal
    neighbours = np.zeros(m, dtype=np.int32)
    sums = RowMoments(num, kernel, h) if moments else None
    for _, a, b, r, _ in chunks:
        dw = sums.add(a, b, r) if sums is not None else None
        s, t = form.weights(num, a, b, r, dW=dw)
        if coupling is not None:
            coupling.add(a, b, s)
        for i, j, w in ((a, b, s), (b, a, t)):
            is_row = (i >= g_lo) & (i < g_hi)
            i, j, w = i[is_row] - g_lo, j[is_row], w[is_row]
            inner = j < n_int
            coo_row += [i, i[inner]]
            coo_col += [column[i + g_lo], column[j[inner]]]
            coo_val += [w, -w[inner]]
            np.add.at(rhs, i[~inner], w[~inner] * num.bvalue[j[~inner] - n_int])
            neighbours += np.bincount(i, minlength=m).astype(np.int32)
    A = sp.csr_matrix((np.concatenate(coo_val), (np.concatenate(coo_row), np.concatenate(coo_col))),
                      shape=(m, max(n_global, 1)))
    A.sum_duplicates()                                 # one entry per column ...
    A.sort_indices()                                   # ... sorted within each row
    indptr = A.indptr.astype(index_type(A.nnz + 1))
    indices = A.indices.astype(column.dtype, copy=False)
    out = Rows(indptr, indices, A.data, rhs, neighbours, form.symmetric, search[0])
    if sums is not None:
        out.moments, out.moment_seconds = sums.sums(), sums.seconds
    out.boundary_coupling = coupling.matrix() if coupling is not None else None
    return out


def _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments, upper=False, coupling=None):
    """:func:`assemble_rows` with the loops of :mod:`sphpoisson.compiled`.

    The partners of every row are counted first (a pass of the search that stores no pair, or,
    for a form that keeps the pairs, a pass over those), so each row gets its exact slots in the
    final arrays; the chunks of pairs are then scattered straight into them, and each row is
    sorted once at the end.
    """
    from .. import compiled
    if num.column.dtype != np.int32:
        raise ValueError("sph.engine = \"compiled\" numbers columns in int32: at most 2**31 - 2 unknowns "
                         "(use sph.engine = \"numpy\")")
    clock = time.perf_counter
    g_lo, g_hi, n_int = num.g_lo, num.g_hi, num.n_int
    m = g_hi - g_lo
    t = clock()
    cells = compiled.CellPairs(num, kernel.support * h)
    # A form that keeps every pair for a second pass (form.keeps_pairs) is handed the pairs
    # first and the rows' lengths are counted from what it kept; otherwise a counting pass of
    # the search comes first, so that the chunks can be scattered as they come.
    replay = getattr(form, "keeps_pairs", False) and not upper
    if replay:
        search = [clock() - t]
        if chunk is None:
            chunk = int(min(DEFAULT_CHUNK, max(1024, PAIRS_PER_CHUNK / max(cells.pairs_per_particle(), 1.0))))
        pairs = row_pairs(num, cells.radius, chunk, search, source=cells.chunks(chunk))
        chunks = form.prepare(num, pairs, chunk)
        t = clock()
        n_int_partners, n_partners = compiled.count_pairs(chunks, g_lo, g_hi, n_int)
        search[0] += clock() - t
    else:
        n_int_partners, n_partners = cells.count(num.column if upper else None)
        search = [clock() - t]                # the seconds of the search: this pass, then the chunks
        if chunk is None:
            pairs_per_particle = max(int(np.sum(n_partners, dtype=np.int64)), 1) / max(2 * m, 1)
            chunk = int(min(DEFAULT_CHUNK, max(1024, PAIRS_PER_CHUNK / pairs_per_particle)))
    indptr = np.zeros(m + 1, dtype=np.int64)
    np.cumsum(n_int_partners, out=indptr[1:])
    indptr[1:] += np.arange(1, m + 1)                   # and the diagonal
    indices = _touched(int(indptr[-1]), num.column.dtype)
    data = _touched(int(indptr[-1]), np.float64)
    fill = indptr[:-1] + 1                    # slot 0 of every row is its diagonal
    diag = np.zeros(m)
    sums = RowMoments(num, kernel, h) if moments else None
    if not replay:
        pairs = row_pairs(num, cells.radius, chunk, search, source=cells.chunks(chunk))
        chunks = form.prepare(num, pairs, chunk)
    # After prepare: a form may divide the source by what it summed there.
    rhs = _source_rhs(held, rows, source, form)
    # A kept chunk may carry the dW/dr of its pairs that the form's first pass evaluated; each
    # is let go once scattered.
    for item in (_consumed(chunks) if isinstance(chunks, list) else chunks):
        start, a, b, r, n_in = item[:5]
        dw = sums.add(a, b, r, engine="compiled") if sums is not None else (item[5] if len(item) > 5 else None)
        del item
        s, t_ba = form.weights(num, a, b, r, dW=dw)
        del r, dw
        if coupling is not None:
            coupling.add(a, b, s)
        compiled.scatter_pairs(a, b, s, t_ba, g_lo, g_hi, n_int, num.column, num.bvalue, fill, indices, data,
                               diag, rhs, upper=upper)
        del a, b, s, t_ba
    if not np.array_equal(fill, indptr[1:]):     # pragma: no cover - internal invariant
        raise RuntimeError("assemble_rows: the pairs scattered differ from the pairs counted")
    compiled.finish_rows(indptr, indices, data, diag, num.column[g_lo:g_hi])
    indptr = indptr.astype(index_type(int(indptr[-1]) + 1))
    out = Rows(indptr, indices, data, rhs, n_partners, form.symmetric, search[0], upper=upper)
    if sums is not None:
        out.moments, out.moment_seconds = sums.sums(), sums.seconds
    out.boundary_coupling = coupling.matrix() if coupling is not None else None
    return out


def _source_rhs(held, rows, source, form):
    """``-V_i f_i``, with what the form's :meth:`prepare` asked of the source: a divisor
    (``(s_i L u)_i = f_i`` assembled as ``(L u)_i = f_i / s_i``) or a shift (``(L u)_i + t_i =
    f_i``: a known term of the row, such as a flux).  After ``prepare``."""
    divisor = getattr(form, "source_divisor", None)
    shift = getattr(form, "source_shift", None)
    f = source if divisor is None else source / divisor
    return -held.volume[rows] * (f if shift is None else f - shift)


def _consumed(items):
    """The items of a list in order, each dropped from it as it is yielded (freed once used)."""
    items.reverse()
    while items:
        yield items.pop()


def _touched(n, dtype):
    """An array of ``n`` zeros whose pages are already mapped.  The scatter writes each row's
    slots as its pairs come, all over the arrays: page faults taken in that order cost several
    times a sequential fill first (docs/dev/performance.md)."""
    out = np.empty(n, dtype=dtype)
    out.fill(0)
    return out
