"""Halo exchange: copies of other ranks' particles within the support radius of my rows.

Each rank publishes the bounding box of its owned interior particles (the rows it assembles);
every rank then sends each other rank its particles that lie within ``radius`` of that box.
Boxes of space-filling-curve segments can be loose, so a few surplus copies travel; they simply
find no pairs.  Copies carry their global id and unknown number, so rows can address them.
"""

import numpy as np

from .partition import _pack, _unpack, exchange
from .particles import INTERIOR, bounding_box


def gather_halo(comm, part, radius):
    """Return ``(halo, halo_unknown)`` for this rank's rows: the copies and their unknown numbers.

    Collective.
    """
    p = part.particles
    size, rank, dim = comm.Get_size(), comm.Get_rank(), p.x.shape[1]
    rows = p.x[p.kind == INTERIOR]
    box = np.full(2 * dim, np.nan)
    if len(rows):
        lo, hi = bounding_box(rows)
        box = np.concatenate([lo - radius, hi + radius])
    boxes = np.array(comm.allgather(box))
    dest, src = [], []
    for r in range(size):      # loop over ranks, not particles
        if r == rank or np.isnan(boxes[r, 0]):
            continue
        inside = np.all((p.x >= boxes[r, :dim]) & (p.x <= boxes[r, dim:]), axis=1)
        idx = np.flatnonzero(inside)
        src.append(idx)
        dest.append(np.full(len(idx), r, dtype=np.int64))
    src = np.concatenate(src) if src else np.empty(0, np.int64)
    dest = np.concatenate(dest) if dest else np.empty(0, np.int64)
    buf = _pack(p.take(src), extra=(part.unknown[src],))
    recv = exchange(comm, buf.reshape(len(src), -1) if len(src) else np.empty((0, dim + 4)), dest)
    halo, (unknown,) = _unpack(recv, dim, n_extra=1)
    return halo, np.ascontiguousarray(unknown).view(np.int64).copy()
