"""Neighbour search: pairs (row particle, neighbour) within the support radius, in chunks.

Rows are this rank's owned interior particles; neighbours are every particle it holds (owned
and halo copies).  One k-d tree over the neighbours is built once; rows are queried in chunks so
that the pair arrays (24 bytes per pair from scipy) never hold more than ``chunk`` rows at once.
"""

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_CHUNK = 1 << 15   # rows per chunk: about 16 MB of pair arrays in 2D at h = 1.3 dx


class CoincidentParticles(Exception):
    """Two distinct particles sit at the same position (their pair has no direction)."""


def pair_chunks(row_x, all_x, radius, chunk=DEFAULT_CHUNK):
    """Yield ``(start, i, j, r)`` per chunk of rows, self pairs included (``r == 0``).

    ``i`` is the row number within the chunk, ``j`` the index into ``all_x``, ``r`` the distance.
    Every row is also one of the points of ``all_x``, so each row has exactly one pair at distance
    0 (itself); more zero-distance pairs mean coincident particles, which raise
    :class:`CoincidentParticles` (the caller makes that collective).  Not collective.
    """
    tree = cKDTree(all_x)
    for start in range(0, len(row_x), chunk):
        stop = min(start + chunk, len(row_x))
        pairs = cKDTree(row_x[start:stop]).sparse_distance_matrix(tree, radius, output_type="ndarray")
        r = np.ascontiguousarray(pairs["v"])
        n_zero = len(r) - int(np.count_nonzero(r))
        if n_zero != stop - start:
            raise CoincidentParticles(f"{n_zero - (stop - start)} pairs of coincident particles")
        yield start, np.ascontiguousarray(pairs["i"]), np.ascontiguousarray(pairs["j"]), r
        del pairs, r
