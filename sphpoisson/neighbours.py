"""Neighbour search: pairs (row particle, neighbour) within the support radius, in chunks.

Rows are this rank's owned interior particles; neighbours are every particle it holds (owned
and halo copies).  One k-d tree over the neighbours is built once; rows are queried in chunks so
that the pair arrays (24 bytes per pair from scipy) never hold more than ``chunk`` rows at once.
"""

import numpy as np
from scipy.spatial import cKDTree

DEFAULT_CHUNK = 1 << 17


def pair_chunks(row_x, row_index, all_x, radius, chunk=DEFAULT_CHUNK):
    """Yield ``(start, i, j, r)`` per chunk of rows; self pairs excluded.

    ``i`` is the row number within the chunk (int32), ``j`` the index into ``all_x`` (int32
    where it fits), ``r`` the distance; ``row_index[k]`` is the index of row k in ``all_x``, used to
    drop the self pair.  Not collective.
    """
    tree = cKDTree(all_x)
    jtype = np.int32 if len(all_x) < 2**31 else np.int64
    for start in range(0, len(row_x), chunk):
        stop = min(start + chunk, len(row_x))
        pairs = cKDTree(row_x[start:stop]).sparse_distance_matrix(tree, radius, output_type="ndarray")
        i = pairs["i"].astype(np.int32)
        j = pairs["j"].astype(jtype)
        r = pairs["v"]
        del pairs
        keep = j != row_index[start:stop][i]
        yield start, i[keep], j[keep], r[keep]
