"""Partition particles over ranks along a Morton (Z-order) space-filling curve.

All particles are ordered by ``(morton key, global id)``; this order does not depend on the
number of ranks.  Each rank receives a contiguous segment of it, cut so that every rank holds
about the same *load*: its interior particles (its rows) weigh :data:`ROW_WEIGHT`, the boundary
particles it owns (dummies, wall and pinned particles: memory and links, no row) weigh
:data:`BOUNDARY_WEIGHT`.  The unknowns are numbered in curve order, so the assembled matrix is
the same matrix on every rank count (only its distribution changes), and rank r owns the
contiguous block of unknowns that starts at the prefix sum of the counts below r.

The cut counts particles, not bins: a global histogram of the top key bits (one ``Allreduce``)
finds the bin that holds each cut, then a k-ary search over the keys of those bins alone (one
small ``Allreduce`` per level; :func:`refine_cuts`) finds the key where the load crosses
``r * total / size``, to one key.  The particles then move to their owners with one
``Alltoallv``.  The rules are functions of the global load only (:func:`load_weights`,
:func:`histogram_cuts`, :func:`refine_cuts`, :func:`owners`), so ``scripts/scale_sim.py``
drives them on one process for a simulated job.
"""

import numpy as np
from mpi4py import MPI

from .particles import INTERIOR, Particles

HIST_BITS = 16
#: Loads of the cut, in integers (exact sums on any rank count).  A boundary particle costs an
#: eighth of a row: a row holds 0.8-1.4 kB at its peak (2D and 3D, docs/dev/performance.md:
#: its matrix entries, PETSc's copy, the AMG hierarchy), a boundary particle 65 B (its position,
#: volume, ids and a Dirichlet value) to 500 B (a Neumann link of 10-30 MLS terms); it is
#: searched as a neighbour but has no row.
ROW_WEIGHT, BOUNDARY_WEIGHT = 8, 1
#: Boundary keys evaluated per level of :func:`refine_cuts` (over all cuts together).
CUT_BUDGET = 1 << 16


def _spread_bits(v, dim):
    """Insert ``dim - 1`` zero bits between the bits of ``v`` (uint64, vectorised)."""
    v = v.astype(np.uint64)
    if dim == 1:
        return v
    if dim == 2:       # 32 -> 64 bits
        masks = [(16, 0x0000FFFF0000FFFF), (8, 0x00FF00FF00FF00FF), (4, 0x0F0F0F0F0F0F0F0F),
                 (2, 0x3333333333333333), (1, 0x5555555555555555)]
        v &= np.uint64(0xFFFFFFFF)
    else:              # 21 -> 63 bits
        masks = [(32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                 (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)]
        v &= np.uint64(0x1FFFFF)
    for shift, mask in masks:
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def key_bits(dim):
    """Bits of the Morton key per axis (the key has ``dim * key_bits(dim)`` bits)."""
    return {1: 62, 2: 31, 3: 21}[dim]


def morton_keys(x, lo, hi):
    """Morton keys of positions ``x`` (n, d) on a ``2**bits`` grid over the box [lo, hi]."""
    dim = x.shape[1]
    bits = key_bits(dim)
    scale = (2.0**bits - 1) / np.maximum(hi - lo, 1e-300)
    cells = np.clip(np.floor((x - lo) * scale), 0, 2.0**bits - 1).astype(np.uint64)
    key = np.zeros(len(x), dtype=np.uint64)
    for a in range(dim):
        key |= _spread_bits(cells[:, a], dim) << np.uint64(a)
    return key


_PACK_ROWS = 1 << 16     # rows gathered at a time: the blocks' temporaries stay in cache


def _pack(p, extra=(), order=None):
    """Pack particles into one float64 matrix, rows in ``order`` (default: as they are); ids travel
    bit-exactly as float64 views.

    Gathered block by block straight into the one matrix: a whole-array stack and then a
    reordered copy of it were two more arrays of the full size, whose first touches cost this
    VM most of a 16M-particle partition."""
    cols = [p.x, p.volume[:, None], p.kind[:, None], p.gid.view(np.float64)[:, None]]
    cols += [c.view(np.float64)[:, None] if c.dtype == np.int64 else c[:, None] for c in extra]
    n, width = len(p), sum(c.shape[1] for c in cols)
    out = np.empty((n, width))
    for start in range(0, n, _PACK_ROWS):
        rows = slice(start, min(start + _PACK_ROWS, n))
        index = rows if order is None else order[rows]
        k = 0
        for c in cols:
            out[rows, k:k + c.shape[1]] = c[index]
            k += c.shape[1]
    return out


def _unpack(buf, dim, n_extra=0):
    p = Particles(np.ascontiguousarray(buf[:, :dim]), buf[:, dim].copy(),
                  buf[:, dim + 1].astype(np.int8), np.ascontiguousarray(buf[:, dim + 2]).view(np.int64).copy())
    extra = [np.ascontiguousarray(buf[:, dim + 3 + k]) for k in range(n_extra)]
    return p, extra


def destination_order(dest, size):
    """The stable order of ``dest`` (ranks below ``size``): a radix sort on 16 bits where they fit."""
    small = np.int16 if size <= np.iinfo(np.int16).max else np.int64
    return np.argsort(dest.astype(small, copy=False), kind="stable")


def exchange(comm, buf, dest):
    """Send row ``k`` of ``buf`` to rank ``dest[k]``; return the rows received, in source-rank order.

    Collective.
    """
    size = comm.Get_size()
    order = destination_order(dest, size)
    return exchange_sorted(comm, np.ascontiguousarray(buf[order]), np.bincount(dest, minlength=size))


def exchange_sorted(comm, send, counts):
    """:func:`exchange` of rows already in destination order (``send``, C-contiguous): the rows
    for rank 0 first, then rank 1's, ...; ``counts[r]`` rows for rank ``r``.  Collective."""
    size, ncol = comm.Get_size(), send.shape[1]
    counts = np.asarray(counts, dtype=np.int64)
    recv_counts = np.empty(size, dtype=np.int64)
    comm.Alltoall(counts, recv_counts)
    recv = np.empty((int(recv_counts.sum()), ncol), dtype=np.float64)
    sc, rc = counts * ncol, recv_counts * ncol
    comm.Alltoallv([send, (sc, np.concatenate([[0], np.cumsum(sc)[:-1]])), MPI.DOUBLE],
                   [recv, (rc, np.concatenate([[0], np.cumsum(rc)[:-1]])), MPI.DOUBLE])
    return recv


def exchange_with(comm, sends, sources, ncol, tag):
    """Point-to-point exchange with known partners: send each ``(rank, rows)`` of ``sends``
    (float64, ``ncol`` columns, possibly none) and receive one message from every rank of
    ``sources``; return the received row blocks in the order of ``sources``.

    Collective over the partners: every rank of ``sources`` must list this rank among its
    ``sends`` (with the same ``tag``), and the reverse.
    """
    buffers = [np.ascontiguousarray(rows, dtype=np.float64).reshape(-1, ncol) for _, rows in sends]
    requests = [comm.Isend([b, MPI.DOUBLE], dest=int(r), tag=tag) for (r, _), b in zip(sends, buffers)]
    out = []
    status = MPI.Status()
    for s in sources:
        comm.Probe(source=int(s), tag=tag, status=status)
        buf = np.empty((status.Get_count(MPI.DOUBLE) // ncol, ncol))
        comm.Recv([buf, MPI.DOUBLE], source=int(s), tag=tag)
        out.append(buf)
    MPI.Request.Waitall(requests)
    return out


def _curve_order(key, gid):
    """The order by ``(key, gid)``: one sort by key, and ``gid`` only inside the runs of equal keys
    (coincident positions; none on a lattice), instead of a two-key lexsort of everything."""
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    tie = np.flatnonzero(sorted_key[1:] == sorted_key[:-1])
    if len(tie):
        # Every position in a run of equal keys, each run reordered by gid.
        in_run = np.zeros(len(key), dtype=bool)
        in_run[tie] = in_run[tie + 1] = True
        pos = np.flatnonzero(in_run)
        sub = np.lexsort((gid[order[pos]], sorted_key[pos]))
        order[pos] = order[pos][sub]
    return order


class Partition:
    """The particles a rank owns, in curve order, with the global numbering of the unknowns.

    Attributes
    ----------
    particles : Particles   owned particles (interior and boundary), sorted by (key, gid)
    unknown : ndarray       global unknown number of each owned particle (-1 for boundary ones)
    n_local, n_global : int owned and total unknowns; ``row0`` the first owned unknown
    key : ndarray or None   the owned particles' Morton keys (uint64, nondecreasing): the halo
                            groups the rows by them (:func:`sphpoisson.halo.row_boxes`)
    """

    def __init__(self, particles, unknown, n_local, n_global, row0, key=None):
        self.particles, self.unknown = particles, unknown
        self.n_local, self.n_global, self.row0 = n_local, n_global, row0
        self.key = key


def load_weights(kind):
    """The load of each particle in the cut: :data:`ROW_WEIGHT` for a row, :data:`BOUNDARY_WEIGHT`
    for a boundary particle (int64)."""
    return np.where(kind == INTERIOR, ROW_WEIGHT, BOUNDARY_WEIGHT).astype(np.int64)


def cut_targets(total, size):
    """The loads below the cuts ``1 .. size - 1``: ``r * total // size`` (int64)."""
    return (np.arange(1, size, dtype=np.int64) * int(total)) // size


def key_end(dim):
    """One past the largest Morton key of ``dim`` dimensions."""
    return 1 << (dim * key_bits(dim))


def histogram_cuts(hist, targets, dim):
    """The bins that hold the cuts, from the global load histogram of the top
    :data:`HIST_BITS` key bits: ``(lo, hi, below)`` per cut, the keys ``lo <= cut <= hi`` of its
    bin and the load below ``lo``.  Not collective."""
    shift = dim * key_bits(dim) - HIST_BITS
    cum = np.cumsum(hist)
    b = np.minimum(np.searchsorted(cum, targets, side="left"), len(hist) - 1)
    lo = b.astype(np.uint64) << np.uint64(shift)
    hi = (b + 1).astype(np.uint64) << np.uint64(shift)
    base = cum[b] - hist[b]
    hi = np.where(base >= targets, lo, hi)        # a target of 0 (more ranks than load): the cut is lo
    return lo, hi, base


def refine_cuts(lo, hi, targets, below, budget=CUT_BUDGET):
    """The cut keys: for every target ``T``, the smallest key ``c`` in ``(lo, hi]`` with
    ``below(c) >= T``, where ``below(keys)`` is the global load of the particles whose key is
    below each of ``keys`` and ``below(lo) < T <= below(hi)``.

    A k-ary search of all cuts together: each level evaluates ``below`` once at up to
    ``budget`` keys (the caller's one ``Allreduce``), splitting every open interval ``m`` ways.
    The loop is over levels (``log_m`` of the key range), not particles.  Not collective itself:
    ``below`` is.
    """
    lo, hi = lo.astype(np.uint64).copy(), hi.astype(np.uint64).copy()
    targets = np.asarray(targets, dtype=np.int64)
    while True:
        open_ = np.flatnonzero(hi - lo > np.uint64(1))
        if not len(open_):
            return hi
        m = int(max(2, min(1 << 16, budget // len(open_))))
        width = hi[open_] - lo[open_]
        step = width // np.uint64(m) + (width % np.uint64(m) > 0).astype(np.uint64)
        j = np.arange(1, m, dtype=np.uint64)
        probe = lo[open_, None] + step[:, None] * j[None, :]
        inside = probe < hi[open_, None]
        probe = np.where(inside, probe, hi[open_, None])
        load = np.asarray(below(probe.ravel())).reshape(probe.shape)
        reached = (load >= targets[open_, None]) & inside
        # below() grows with the key: the last probe short of the target is the new lo, the
        # first that reaches it the new hi.
        lo[open_] = np.max(np.where(inside & ~reached, probe, lo[open_, None]), axis=1)
        hi[open_] = np.min(np.where(reached, probe, hi[open_, None]), axis=1)


def owners(cuts, key):
    """The rank of each key: the number of cuts at or below it (rank r holds ``[c_r, c_r+1)``)."""
    return np.searchsorted(cuts, key, side="right").astype(np.int64)


def _sum_over_ranks(comm):
    """In-place sum of an int64 array over the ranks of ``comm``."""
    def allreduce(a):
        comm.Allreduce(MPI.IN_PLACE, a, op=MPI.SUM)
        return a
    return allreduce


def curve_cuts(key, weight, dim, size, allreduce=lambda a: a):
    """The cut keys of a job of ``size`` ranks (``size - 1`` of them, nondecreasing), from this
    rank's keys and loads; ``allreduce`` sums an int64 array over the ranks in place and
    returns it (default: none, this process holds every particle).  Returns ``(cuts, bins,
    subset)``: the keys' histogram bins and the particles of the bins that hold a cut, for
    :func:`destinations`.  Collective through ``allreduce``.
    """
    shift = np.uint64(dim * key_bits(dim) - HIST_BITS)
    bins = (key >> shift).astype(np.int64)
    hist = allreduce(np.bincount(bins, weights=weight, minlength=1 << HIST_BITS).astype(np.int64))
    targets = cut_targets(hist.sum(), size)
    lo, hi, base = histogram_cuts(hist, targets, dim)
    # Only the particles of the bins that hold a cut are sorted and searched.
    cut_bin = np.zeros(1 << HIST_BITS, dtype=bool)
    cut_bin[(lo >> shift).astype(np.int64)] = True
    subset = np.flatnonzero(cut_bin[bins])
    order = np.argsort(key[subset], kind="stable")
    sub_key = key[subset][order]
    cum = np.concatenate([[0], np.cumsum(weight[subset][order])]).astype(np.int64)
    bin_base = np.zeros(1 << HIST_BITS, dtype=np.int64)
    bin_base[(lo >> shift).astype(np.int64)] = base

    def below(probe):
        b = (probe >> shift).astype(np.int64)
        start = b.astype(np.uint64) << shift
        local = cum[np.searchsorted(sub_key, probe, side="left")] - cum[np.searchsorted(sub_key, start, side="left")]
        return bin_base[b] + allreduce(np.ascontiguousarray(local, dtype=np.int64))

    return refine_cuts(lo, hi, targets, below), bins, subset


def destinations(cuts, key, bins, subset, dim):
    """The owner of every particle (:func:`owners`): a bin without a cut has one owner, so the
    particles of the other bins look it up per bin, those of the cut bins (``subset``) per key.
    Not collective."""
    shift = np.uint64(dim * key_bits(dim) - HIST_BITS)
    dest = owners(cuts, np.arange(1 << HIST_BITS, dtype=np.uint64) << shift)[bins]
    dest[subset] = owners(cuts, key[subset])
    return dest


def partition(comm, particles, lo, hi):
    """Distribute ``particles`` (any subset on each rank) along the Morton curve.

    Collective.  ``lo``/``hi`` bound every particle position (the extended box).
    """
    size, dim = comm.Get_size(), particles.x.shape[1]
    key = morton_keys(particles.x, lo, hi)
    cuts, bins, subset = curve_cuts(key, load_weights(particles.kind), dim, size, _sum_over_ranks(comm))
    dest = destinations(cuts, key, bins, subset, dim)
    del bins, subset
    # The keys travel with the particles (bit for bit, as an int64 view) instead of being recomputed.
    send = _pack(particles, extra=(key.view(np.int64),), order=destination_order(dest, size))
    counts = np.bincount(dest, minlength=size)
    del key, dest             # they travel in send: not held beside the received rows
    recv = exchange_sorted(comm, send, counts)
    del send
    mine, (mine_key,) = _unpack(recv, dim, n_extra=1)
    del recv
    mine_key = mine_key.view(np.uint64)
    order = _curve_order(mine_key, mine.gid)
    mine, mine_key = mine.take(order), mine_key[order]
    interior = mine.kind == INTERIOR
    n_local = int(interior.sum())
    row0 = int(comm.scan(n_local)) - n_local
    total = comm.allreduce(n_local)
    unknown = np.full(len(mine), -1, dtype=np.int64)
    unknown[interior] = row0 + np.arange(n_local)
    return Partition(mine, unknown, n_local, total, row0, key=mine_key)
