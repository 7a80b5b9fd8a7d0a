"""The held particles numbered for the assembly, and the pairs ``a < b`` that touch its rows
(steps 1 and 2 of :mod:`sphpoisson.assembly`)."""

import time
from dataclasses import dataclass

import numpy as np

from .. import console
from ..neighbours import CoincidentParticles, index_type, unique_pair_chunks


@dataclass
class Numbering:
    """The held particles renumbered for the assembly (step 1 of the module docstring).

    Interior particles come first, by global unknown number, then the boundary ones; the rows
    are the block ``[g_lo, g_hi)``.  ``x``/``vol`` are in this order, ``column[a]`` is the global
    column of interior index ``a``, ``bvalue[a - n_int]`` the value of boundary index ``a``,
    ``order[a]`` the held index of ``a``; ``engine`` is the assembly's (:data:`ENGINES
    <sphpoisson.assembly.ENGINES>`), for a form that has compiled passes of its own.
    """

    x: np.ndarray
    vol: np.ndarray
    column: np.ndarray
    bvalue: np.ndarray
    order: np.ndarray
    n_int: int
    g_lo: int
    g_hi: int
    engine: str = "numpy"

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
