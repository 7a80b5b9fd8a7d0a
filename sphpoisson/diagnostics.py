"""Error norms of a solution against the exact one (relative, volume-weighted)."""

import numpy as np
from mpi4py import MPI


def relative_errors(comm, u, u_exact, volume):
    """Relative discrete L2 and max errors over the unknowns of all ranks.

    Collective.

    ``l2 = sqrt(sum V_i (u_i - ue_i)^2 / sum V_i ue_i^2)`` and
    ``linf = max |u_i - ue_i| / max |ue_i|`` (docs/guide/output.md).  When the exact solution vanishes on
    every unknown the relative norms are undefined; the absolute norms are returned instead and
    ``relative`` is False.  For vector fields (``(n, d)`` arrays) ``|.|`` is the Euclidean norm
    of each particle's vector.
    """
    u, u_exact = np.asarray(u, dtype=float), np.asarray(u_exact, dtype=float)
    err2 = (u - u_exact) ** 2
    ex2 = u_exact ** 2
    if err2.ndim == 2:
        err2, ex2 = err2.sum(axis=1), ex2.sum(axis=1)
    local = np.array([np.sum(volume * err2), np.sum(volume * ex2)])
    sums = np.empty(2)
    comm.Allreduce(local, sums, op=MPI.SUM)
    maxes = np.empty(2)
    comm.Allreduce(np.array([np.sqrt(np.max(err2, initial=0.0)),
                             np.sqrt(np.max(ex2, initial=0.0))]), maxes, op=MPI.MAX)
    if sums[1] > 0 and maxes[1] > 0:
        return {"l2": float(np.sqrt(sums[0] / sums[1])), "linf": maxes[0] / maxes[1],
                "relative": True}
    return {"l2": float(np.sqrt(sums[0])), "linf": maxes[0], "relative": False}
