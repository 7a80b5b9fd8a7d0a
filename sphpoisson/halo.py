"""Halo exchange: copies of other ranks' particles within the support radius of my rows.

A rank's rows are a segment of the Morton curve; the segment splits into the maximal aligned
blocks of the curve (each a box of the key grid), and the rows of each block have a tight box
(:func:`row_boxes`).  The union of these boxes follows the segment's outline however ragged it
is, so the particles within ``radius`` (per axis) of one of them are the rows' halo plus the
corners of a box's padding only.  Every rank publishes two boxes (its rows' bounding box and
its owned particles' bounding box, one ``allgather``); from them each pair of ranks knows
whether one may hold the other's halo (:func:`partners`).  A rank sends its row boxes to those
partners only, each partner tests its particles against them (:func:`select_halo`, a k-d tree
query per box) and sends back the copies: point-to-point with partners, no loop over all ranks
per particle.  Copies carry their global id and unknown number, so rows can address them; they
arrive in source-rank order, each source's in its curve order.

The rules are local functions of published boxes, so ``scripts/scale_sim.py`` drives them on
one process for a simulated job.
"""

import numpy as np

from .partition import _pack, _unpack, exchange_with
from .particles import INTERIOR, bounding_box

#: Point-to-point tags of the two exchanges of :func:`gather_halo`, then of :func:`gather_near`.
BOX_TAG, HALO_TAG, NEAR_BOX_TAG, NEAR_TAG = 2901, 2902, 2903, 2904


def aligned_blocks(start, stop):
    """The maximal aligned blocks ``[a, a + 2**k)`` (``a`` a multiple of ``2**k``) that tile the
    keys ``[start, stop)``, as ``(starts, stops)`` Python-int lists.  At most two per key bit."""
    starts, stops = [], []
    a = int(start)
    stop = int(stop)
    while a < stop:
        k = (a & -a).bit_length() - 1 if a else stop.bit_length()
        while a + (1 << k) > stop:
            k -= 1
        starts.append(a)
        stops.append(a + (1 << k))
        a += 1 << k
    return starts, stops


def row_boxes(x, key):
    """Tight boxes ``(k, 2 * dim)`` (lo then hi) of the points ``x`` grouped by the maximal aligned
    curve blocks of their key range; ``key`` (uint64) nondecreasing, one per point.  ``key``
    None: one box.  Any grouping gives every point a box, so the halo is complete whatever the
    keys (particles that moved since their keys were taken); aligned blocks make it tight.
    Not collective.
    """
    dim = x.shape[1]
    if not len(x):
        return np.empty((0, 2 * dim))
    if key is None:
        return np.concatenate(bounding_box(x))[None, :]
    starts, _ = aligned_blocks(int(key[0]), int(key[-1]) + 1)
    first = np.unique(np.searchsorted(key, np.array(starts, dtype=np.uint64), side="left"))
    first = first[first < len(x)]
    return np.hstack([np.minimum.reduceat(x, first, axis=0), np.maximum.reduceat(x, first, axis=0)])


def rank_extent(boxes, x):
    """What a rank publishes: the bounding box of its row boxes, then that of its owned points
    ``x`` (NaN where it has none), as one vector of ``4 * dim``.  Not collective."""
    dim = x.shape[1]
    out = np.full(4 * dim, np.nan)
    if len(boxes):
        out[:dim], out[dim:2 * dim] = boxes[:, :dim].min(axis=0), boxes[:, dim:].max(axis=0)
    if len(x):
        out[2 * dim:3 * dim], out[3 * dim:] = bounding_box(x)
    return out


def _meets(lo, hi, other_lo, other_hi, radius):
    """Whether boxes ``[lo, hi]`` padded by ``radius`` meet boxes ``[other_lo, other_hi]``
    (broadcast; NaN never meets)."""
    return np.all((lo - radius <= other_hi) & (other_lo <= hi + radius), axis=-1)


def partners(extents, rank, radius, shifts=None):
    """``(owners, requesters)`` of ``rank`` from every rank's :func:`rank_extent` (``(R, 4 dim)``,
    the same array on every rank): the ranks whose owned particles may lie within ``radius`` of
    its rows, and those whose rows may lie within ``radius`` of its owned particles.  The same
    test on both sides, so every rank agrees on who sends to whom.  ``shifts`` (``(k, dim)``,
    the zero shift among them; default only it): the rows' boxes also count moved by each
    (periodic copies, :func:`gather_near`).  Vectorised over the ranks; not collective.
    """
    dim = extents.shape[1] // 4
    rows_lo, rows_hi = extents[:, :dim], extents[:, dim:2 * dim]
    own_lo, own_hi = extents[:, 2 * dim:3 * dim], extents[:, 3 * dim:]
    owners = np.zeros(len(extents), dtype=bool)
    requesters = np.zeros(len(extents), dtype=bool)
    for s in np.zeros((1, dim)) if shifts is None else shifts:      # a loop over the shifts (at most 27)
        owners |= _meets(rows_lo[rank] + s, rows_hi[rank] + s, own_lo, own_hi, radius)
        requesters |= _meets(rows_lo + s, rows_hi + s, own_lo[rank], own_hi[rank], radius)
    owners[rank] = requesters[rank] = False
    return np.flatnonzero(owners), np.flatnonzero(requesters)


def boxes_for(boxes, extent, radius, shifts=None):
    """The row boxes (moved by each of ``shifts``, as :func:`partners`) that may reach, within
    ``radius``, an owner whose extent (its :func:`rank_extent`) is ``extent``: those a requester
    sends it.  Not collective."""
    dim = boxes.shape[1] // 2
    out = []
    for s in np.zeros((1, dim)) if shifts is None else shifts:
        moved = boxes + np.concatenate([s, s])
        out.append(moved[_meets(moved[:, :dim], moved[:, dim:], extent[2 * dim:3 * dim], extent[3 * dim:], radius)])
    return np.concatenate(out) if len(out) > 1 else out[0]


def select_halo(x, boxes, radius, tree=None):
    """Indices (increasing) of the points ``x`` within ``radius``, axis by axis, of one of the
    ``boxes`` (``(k, 2 dim)``).  ``tree``: a ``cKDTree`` of ``x``, to reuse over requesters.
    Not collective."""
    if not len(boxes) or not len(x):
        return np.zeros(0, dtype=np.int64)
    from scipy.spatial import cKDTree
    dim = x.shape[1]
    tree = cKDTree(x) if tree is None else tree
    lo, hi = boxes[:, :dim] - radius, boxes[:, dim:] + radius
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # Chebyshev balls around the boxes hold them; the exact per-axis test keeps those inside.
    found = tree.query_ball_point(centre, half.max(axis=1) * (1 + 1e-12), p=np.inf)
    counts = np.array([len(f) for f in found], dtype=np.int64)          # a loop over boxes
    idx = np.concatenate([np.asarray(f, dtype=np.int64) for f in found])
    box = np.repeat(np.arange(len(boxes)), counts)
    inside = np.all((x[idx] >= lo[box]) & (x[idx] <= hi[box]), axis=1)
    return np.unique(idx[inside])


def halo_replies(x, theirs, radius):
    """What an owner sends each requester: for each of ``theirs`` (a requester's boxes), the
    indices (increasing) of the points ``x`` within ``radius`` of one of them.  Not collective.

    The k-d tree holds only the points near some requester's box (a strip along the owner's
    outline), found by one vectorised test against the boxes' common extent.
    """
    dim = x.shape[1]
    received = [b for b in theirs if len(b)]
    if not len(x) or not received:
        return [np.zeros(0, dtype=np.int64) for _ in theirs]
    every = np.concatenate(received)
    near = np.flatnonzero(np.all((x >= every[:, :dim].min(axis=0) - radius)
                                 & (x <= every[:, dim:].max(axis=0) + radius), axis=1))
    if not len(near):
        return [near for _ in theirs]
    from scipy.spatial import cKDTree
    xn = x[near]
    tree = cKDTree(xn)
    return [near[select_halo(xn, b, radius, tree)] for b in theirs]      # a loop over requesters


def gather_halo(comm, part, radius):
    """Return ``(halo, halo_unknown)`` for this rank's rows: the copies and their unknown numbers.

    Collective.
    """
    p = part.particles
    rank, dim = comm.Get_rank(), p.x.shape[1]
    rows = p.kind == INTERIOR
    key = part.key[rows] if part.key is not None else None
    boxes = row_boxes(p.x[rows], key)
    extents = np.array(comm.allgather(rank_extent(boxes, p.x)))
    owners, requesters = partners(extents, rank, radius)
    # My boxes to the ranks that may hold my halo; theirs from the ranks whose halo I may hold.
    theirs = exchange_with(comm, [(o, boxes_for(boxes, extents[o], radius)) for o in owners], requesters,
                           2 * dim, BOX_TAG)
    sends = [(r, _pack(p.take(idx), extra=(part.unknown[idx],)))
             for r, idx in zip(requesters, halo_replies(p.x, theirs, radius))]
    recv = exchange_with(comm, sends, owners, dim + 4, HALO_TAG)
    halo, (unknown,) = _unpack(np.concatenate(recv) if recv else np.empty((0, dim + 4)), dim, n_extra=1)
    return halo, np.ascontiguousarray(unknown).view(np.int64).copy()


def gather_near(comm, part, select, boxes, radius, shifts=None):
    """The owned particles ``select`` (a mask) of every rank within ``radius`` (per axis) of one
    of this rank's ``boxes`` (``(k, 2 dim)``; moved by each of ``shifts``, as :func:`partners`),
    this rank's own selected particles all included: the exchange of :func:`gather_halo`, for
    another selection and reach.

    Collective.  Returns a dict of arrays (``x``, ``volume``, ``kind``, ``gid``, ``unknown``) in
    global-id order: a particle's data are its owner's, so whatever it is computed from them is
    the same on every rank that holds it.
    """
    p = part.particles
    rank, dim = comm.Get_rank(), p.x.shape[1]
    mine = np.flatnonzero(select)
    extents = np.array(comm.allgather(rank_extent(boxes, p.x[mine])))
    owners, requesters = partners(extents, rank, radius, shifts)
    theirs = exchange_with(comm, [(o, boxes_for(boxes, extents[o], radius, shifts)) for o in owners], requesters,
                           2 * dim, NEAR_BOX_TAG)
    sends = [(r, _pack(p.take(mine[idx]), extra=(part.unknown[mine[idx]],)))
             for r, idx in zip(requesters, halo_replies(p.x[mine], theirs, radius))]
    recv = exchange_with(comm, sends, owners, dim + 4, NEAR_TAG)
    got, (unknown,) = _unpack(np.concatenate(recv) if recv else np.empty((0, dim + 4)), dim, n_extra=1)
    out = {"x": np.concatenate([p.x[mine], got.x]), "volume": np.concatenate([p.volume[mine], got.volume]),
           "kind": np.concatenate([p.kind[mine], got.kind]), "gid": np.concatenate([p.gid[mine], got.gid]),
           "unknown": np.concatenate([part.unknown[mine], np.ascontiguousarray(unknown).view(np.int64)])}
    order = np.argsort(out["gid"], kind="stable")
    return {k: v[order] for k, v in out.items()}
