"""Consistency residuals and disorder of a particle set (docs/guide/methods.md, "Consistency diagnostics").

Per evaluated particle i, from the kernel moments of :func:`sphpoisson.operators.moments`, the
reference study's conditions ``C_i^j`` (``i`` the degree of the field reproduced, ``j`` the
derivative: ``j = 0`` the interpolant, ``j = 1`` its gradient):

* ``C_0^0 = sum_j V_j W_ij - 1``                          (zeroth moment; signed)
* ``C_1^0 = |sum_j V_j (x_j - x_i) W_ij| / h``            (first moment)
* ``C_0^1 = h |sum_j V_j grad_i W_ij|``                   (gradient of a constant)
* ``C_1^1 = || sum_j V_j (x_j - x_i) grad_i W_ij^T - I ||_F``  (gradient of a linear field)

These names are used in the summary, the VTU arrays and ``diagnostics.consistency``; the
earlier names ``c00 c01 c10 c11`` ran the indices the other way (``c10`` was ``C_0^1``) and are
refused with the new name (:data:`RENAMED`).

The global figures are the RMS and the maximum of ``|c|`` over the particles of all ranks.
They vanish in the continuous limit; on a lattice they measure the discretisation error the
operators inherit, under disorder they grow (``C_0^1``, ``C_1^1`` roughly in proportion to eta).

Disorder of the set, two measures that need no lattice and one that does:

* ``nn_cv`` - coefficient of variation (std / mean) of the nearest-neighbour distance: 0 on a
  lattice, about 0.52 for a Poisson (chaotic) set in 2D;
* ``C_0^1_rms`` - RMS of ``C_0^1 = h |sum_j V_j grad_i W_ij|``, the kernel-based stand-in of
  docs/guide/theory.md §3.3;
* ``displacement_mean`` - mean ``|x_i - x_i^lattice| / dx`` for lattice-based sets (uniform:
  0, perturbed: ``0.765 eta`` in 2D, the mean length of a vector uniform in the square
  ``[-eta, eta]^2``), ``None``
  for chaotic sets.  The Antuono et al. 2014 measure is not implemented: its formula is
  not confirmed here.
"""

import numpy as np
from mpi4py import MPI
from scipy.spatial import cKDTree

NAMES = ("C_0^0", "C_1^0", "C_0^1", "C_1^1")
#: The earlier names and the conditions they stood for.
RENAMED = {"c00": "C_0^0", "c01": "C_1^0", "c10": "C_0^1", "c11": "C_1^1"}


def symmetric_components(d):
    """The distinct components ``(k, l), k <= l`` of a symmetric ``d x d`` matrix, in the order
    the moment sums hold them (``M_upper``; the compiled moment loop writes the same order)."""
    return [(k, l) for k in range(d) for l in range(k, d)]


def residuals(sums, h, block=1 << 16):
    """Per-particle residuals from the moment sums.  Not collective.

    ``sums`` hold ``M`` (rows, d, d) whole, as :func:`sphpoisson.operators.moments` gives it, or
    its distinct components ``M_upper`` (rows, d (d + 1) / 2, in :func:`symmetric_components`' order)
    as the assembly sums them (:class:`sphpoisson.assembly.moments.RowMoments`; ``M`` is
    symmetric there by construction).  From ``M``, ``C_1^1`` is taken by blocks of ``block``
    rows: its temporaries are three matrices a row (the memory peak of a 3D run with the
    diagnostics on, where they come after the matrix); from ``M_upper`` as
    ``sqrt(sum_k (M_kk - 1)^2 + 2 sum_{k<l} M_kl^2)``, a column at a time.
    """
    if "M" in sums:
        M = sums["M"]
        d = M.shape[1] if M.ndim == 3 else 0
        c11 = np.zeros(len(M))
        for lo in range(0, len(M), block):
            c11[lo:lo + block] = np.linalg.norm(np.swapaxes(M[lo:lo + block], 1, 2) - np.eye(d), axis=(1, 2))
    else:
        upper = sums["M_upper"]
        d = sums["m1"].shape[1]
        c11 = np.zeros(len(upper))
        term = np.empty(len(upper))
        for c, (k, l) in enumerate(symmetric_components(d)):
            if k == l:
                np.subtract(upper[:, c], 1.0, out=term)
                c11 += term * term
            else:
                np.multiply(upper[:, c], upper[:, c], out=term)
                term *= 2.0
                c11 += term
        np.sqrt(c11, out=c11)
    return {"C_0^0": sums["m0"] - 1.0, "C_1^0": np.linalg.norm(sums["m1"], axis=1) / h,
            "C_0^1": h * np.linalg.norm(sums["g0"], axis=1), "C_1^1": c11}


def rms_max(comm, values):
    """RMS and maximum of ``|values|`` over all ranks.  Collective."""
    a = np.abs(np.asarray(values, dtype=float))
    total = comm.allreduce(np.array([np.sum(a * a), len(a)]))
    hi = comm.allreduce(float(a.max()) if len(a) else 0.0, op=MPI.MAX)
    return {"rms": float(np.sqrt(total[0] / total[1])) if total[1] else 0.0, "max": hi}


def summarise(comm, per_particle):
    """Global figures of every residual in ``per_particle``.  Collective."""
    return {name: rms_max(comm, values) for name, values in per_particle.items()}


def requested(setting):
    """The residual names ``diagnostics.consistency`` asks for (true: all; a list: those)."""
    return list(NAMES) if setting is True else [n for n in NAMES if n in (setting or ())]


def nearest_distances(held_x, row_x):
    """Distance from each row point to its nearest other held point.  Not collective.

    The halo covers the support radius, so the answer is exact whenever the nearest neighbour
    lies within the support (always on lattice-based sets; on chaotic sets a lone particle may
    see a farther one only if the halo holds it).
    """
    if len(row_x) == 0:
        return np.zeros(0)
    dist, _ = cKDTree(held_x).query(row_x, k=2)
    return dist[:, 1]


def disorder(comm, nn_distance, gradient_of_constant, displacement=None):
    """Global disorder measures of the set (see the module docstring).  Collective."""
    nn = np.asarray(nn_distance, dtype=float)
    nn = nn[np.isfinite(nn)]
    count, total = comm.allreduce(np.array([len(nn), nn.sum()]))
    mean = float(total / count) if count else 0.0
    # Two passes (mean, then centred squares): E[d^2] - E[d]^2 cancels badly on a lattice.
    var = comm.allreduce(float(np.sum((nn - mean) ** 2))) / count if count else 0.0
    out = {"nn_cv": float(np.sqrt(var) / mean) if mean > 0 else 0.0,
           "C_0^1_rms": rms_max(comm, gradient_of_constant)["rms"], "displacement_mean": None}
    if displacement is not None:
        t = comm.allreduce(np.array([np.sum(displacement), len(displacement)]))
        out["displacement_mean"] = float(t[0] / t[1]) if t[1] else 0.0
    return out
