"""The assembly engines: the owned rows in CSR form from the pairs, the form's weights and the
boundary values (:func:`assemble_rows`; the method is the docstring of :mod:`sphpoisson.assembly`)."""

import time

import numpy as np

from ..neighbours import index_type
from .csr import CsrOutput, Rows, bincount_into, sorted_csr, upper_triangle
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
                  chunk=None, form=None, moments=False, engine="compiled", upper=False):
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
    """
    if form is None:
        raise TypeError("assemble_rows needs a form (sphpoisson.laplacians.PairForm for a pair-weight "
                        "Laplacian)")
    symmetric = form.symmetric
    m = len(rows)
    num = number_held(held, unknown, boundary_value, rows, row0, n_global)
    num.engine = engine
    if engine == "compiled":
        return _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments, upper)
    chunk = chunk or DEFAULT_CHUNK
    if upper:
        whole = assemble_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source,
                              chunk=chunk, form=form, moments=moments, engine=engine)
        whole.indptr, whole.indices, whole.data = upper_triangle(whole.indptr, whole.indices, whole.data, row0)
        whole.upper = True
        return whole
    if engine != "numpy":
        raise ValueError(f"assemble_rows: unknown engine {engine!r}; choose one of {', '.join(ENGINES)}")
    n_int, g_lo, g_hi, column, bvalue = num.n_int, num.g_lo, num.g_hi, num.column, num.bvalue
    col_type = column.dtype
    n_held = len(num.x)
    search = [0.0]
    chunks = form.prepare(num, row_pairs(num, kernel.support * h, chunk, search), chunk)

    rhs = _source_rhs(held, rows, source, form)
    boundary_diag = np.zeros(m)            # sum of V_i w_ij over the boundary partners j of row i
    neighbours = np.zeros(m, dtype=np.int32)
    out = CsrOutput(m, col_type)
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
            bincount_into(boundary_diag[c0:c1], ia, -bs)
            bincount_into(rhs[c0:c1], ia, -bs * bvalue[b[bnd] - n_int])
            bincount_into(neighbours[c0:c1], ia)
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
        bincount_into(diag, e_row[:n_off], e_val[:n_off])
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


def _assemble_compiled(num, held, rows, kernel, h, source, chunk, form, moments, upper=False):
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
        compiled.scatter_pairs(a, b, s, t_ba, g_lo, g_hi, n_int, num.column, num.bvalue, fill, indices, data,
                               diag, rhs, upper=upper)
        del a, b, s, t_ba
    if not np.array_equal(fill, indptr[1:]):     # pragma: no cover - internal invariant
        raise RuntimeError("assemble_rows: the pairs scattered differ from the pairs counted")
    compiled.finish_rows(indptr, indices, data, diag, num.column[g_lo:g_hi])
    indptr = indptr.astype(index_type(int(indptr[-1]) + 1))
    if sums is None:
        return Rows(indptr, indices, data, rhs, n_partners, form.symmetric, search[0], upper=upper)
    return Rows(indptr, indices, data, rhs, n_partners, form.symmetric, search[0], sums.sums(), sums.seconds,
                upper=upper)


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
    slots as its pairs come, all over the arrays: taking the page faults in that order was
    measured to cost 4-5x a sequential fill first (0.37 s against 0.07 s at 11M entries)."""
    out = np.empty(n, dtype=dtype)
    out.fill(0)
    return out
