"""Partition particles over ranks along a Morton (Z-order) space-filling curve.

All particles are ordered by ``(morton key, global id)``; this order does not depend on the
number of ranks.  Each rank receives a contiguous segment of it, cut so that every rank owns about
the same number of interior particles, and the unknowns are numbered in that order.  So the
assembled matrix is the same matrix on every rank count (only its distribution changes), and
rank r owns the contiguous block of unknowns that starts at the prefix sum of the counts below r.

The cut uses a global histogram of the top key bits (one ``Allreduce``), and the particles move
to their owners with one ``Alltoallv``.
"""

import numpy as np
from mpi4py import MPI

from .particles import INTERIOR, Particles

HIST_BITS = 16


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
    """

    def __init__(self, particles, unknown, n_local, n_global, row0):
        self.particles, self.unknown = particles, unknown
        self.n_local, self.n_global, self.row0 = n_local, n_global, row0


def partition(comm, particles, lo, hi):
    """Distribute ``particles`` (any subset on each rank) along the Morton curve.

    Collective.  ``lo``/``hi`` bound every particle position (the extended box).
    """
    size, dim = comm.Get_size(), particles.x.shape[1]
    key = morton_keys(particles.x, lo, hi)
    shift = np.uint64(dim * key_bits(dim) - HIST_BITS)
    bins = (key >> shift).astype(np.int64)
    hist = np.bincount(bins[particles.kind == INTERIOR], minlength=1 << HIST_BITS).astype(np.int64)
    comm.Allreduce(MPI.IN_PLACE, hist, op=MPI.SUM)
    total = int(hist.sum())
    # Owner of a bin by the position of its midpoint in the cumulative count: monotone in the bin
    # index, so every rank gets a contiguous range of the curve.
    mid = np.cumsum(hist) - 0.5 * hist
    owner_of_bin = np.minimum((mid * size / max(total, 1)).astype(np.int64), size - 1)
    # The keys travel with the particles (bit for bit, as an int64 view) instead of being recomputed.
    dest = owner_of_bin[bins]
    del bins
    send = _pack(particles, extra=(key.view(np.int64),), order=destination_order(dest, size))
    counts = np.bincount(dest, minlength=size)
    del key, dest             # they travel in send: not held beside the received rows
    recv = exchange_sorted(comm, send, counts)
    del send
    mine, (mine_key,) = _unpack(recv, dim, n_extra=1)
    del recv
    mine = mine.take(_curve_order(mine_key.view(np.uint64), mine.gid))
    interior = mine.kind == INTERIOR
    n_local = int(interior.sum())
    row0 = int(comm.scan(n_local)) - n_local
    unknown = np.full(len(mine), -1, dtype=np.int64)
    unknown[interior] = row0 + np.arange(n_local)
    return Partition(mine, unknown, n_local, total, row0)
