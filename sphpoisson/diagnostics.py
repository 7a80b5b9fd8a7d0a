"""Error norms of a solution against the exact one (relative, volume-weighted)."""

import numpy as np
from mpi4py import MPI


def relative_errors(comm, u, u_exact, volume):
    """Relative discrete L2 and max errors over the unknowns of all ranks.

    Collective.

    ``l2 = sqrt(sum V_i (u_i - ue_i)^2 / sum V_i ue_i^2)`` and
    ``linf = max |u_i - ue_i| / max |ue_i|`` (PRODUCT.md).  When the exact solution vanishes on
    every unknown the relative norms are undefined; the absolute norms are returned instead and
    ``relative`` is False.
    """
    err = np.asarray(u) - np.asarray(u_exact)
    local = np.array([np.sum(volume * err**2), np.sum(volume * np.asarray(u_exact) ** 2)])
    sums = np.empty(2)
    comm.Allreduce(local, sums, op=MPI.SUM)
    maxes = np.empty(2)
    comm.Allreduce(np.array([np.max(np.abs(err), initial=0.0),
                             np.max(np.abs(u_exact), initial=0.0)]), maxes, op=MPI.MAX)
    if sums[1] > 0 and maxes[1] > 0:
        return {"l2": float(np.sqrt(sums[0] / sums[1])), "linf": maxes[0] / maxes[1],
                "relative": True}
    return {"l2": float(np.sqrt(sums[0])), "linf": maxes[0], "relative": False}
