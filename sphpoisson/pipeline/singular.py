"""Singular SPH systems (pure Neumann, fully periodic): compatibility, pinning, the mean.

A symmetric singular matrix gets the constant null space (its left null space too); a
non-symmetric one has an unknown left null vector, so the equation of unknown 0 is dropped and
that unknown pinned instead (the data's incompatibility then sits in that one equation, whose
residual is reported).  Either way the solution is fixed by zero mean after the solve.
"""

import numpy as np

from ..particles import id_slice
from .results import fetch


def compatibility(comm, disc, f=None):
    """Compatibility of pure Neumann (or periodic) data.  Collective.

    The discrete condition for the singular symmetric system is ``sum_i b_i = 0`` (b orthogonal
    to the constants, its null space); the continuous one is ``int f dOmega = oint q dS``.  Both
    are reported; the data are flagged incompatible when the continuous mismatch exceeds 5 % of
    ``int |f| + oint |q|`` (quadrature of both integrals is accurate to far better than that at any
    resolution the solver accepts, while truly incompatible data miss by order one).  The solve
    goes on either way: the right-hand side is projected on the range and the least-squares
    solution is returned.  ``disc`` is the :class:`~sphpoisson.pipeline.Discretisation`; ``f``
    the source at its rows where the caller has it.
    """
    particles, rows = disc.particles, disc.rows
    part = particles.part
    if f is None:
        f = disc.problem.source.at(part.particles.x[rows])
    vol = part.particles.volume[rows]
    rhs = disc.system.rhs
    flux = flux_abs = 0.0
    cond, walls, domain = particles.conditions, particles.walls, particles.domain
    if cond.present.any():
        # Each rank its id slice of the wall points: every point counted once, none generated twice.
        dx = particles.lattice.dx
        x, normal, _, weight = domain.wall_points_range(dx, *id_slice(domain.wall_point_count(dx), comm.Get_rank(),
                                                                         comm.Get_size()))
        _, _, wpart = walls.closest(x)
        keep = cond.present[wpart] & (weight > 0)
        q = cond.flux(wpart[keep], x[keep], normal[keep])
        flux, flux_abs = np.sum(weight[keep] * q), np.sum(weight[keep] * np.abs(q))
    local = np.array([rhs.sum(), np.abs(rhs).sum(), np.sum(vol * f), np.sum(vol * np.abs(f)), flux, flux_abs])
    tot = comm.allreduce(local)
    flux, flux_abs = float(tot[4]), float(tot[5])
    scale = tot[3] + flux_abs
    mismatch = abs(tot[2] - flux) / scale if scale > 0 else 0.0
    return {"rhs_sum_relative": float(abs(tot[0]) / tot[1]) if tot[1] > 0 else 0.0,
            "rhs_abs_mean": float(tot[1] / max(comm.allreduce(len(rhs)), 1)),
            "source_integral": float(tot[2]), "boundary_flux": flux, "mismatch_relative": float(mismatch),
            "compatible": bool(mismatch <= 0.05)}


def pin_unknown_zero(part, s):
    """Drop the equation of unknown 0 and pin it (u_0 = 0), in place.  Not collective.

    Returns the dropped row ``(columns, values, rhs)`` on the rank that owns it (else an empty
    one), so that its residual can be measured after the solve.
    """
    dropped = (np.empty(0, np.int64), np.empty(0), 0.0)
    if part.row0 == 0 and part.n_local > 0:
        lo, hi = int(s.indptr[0]), int(s.indptr[1])
        cols, vals = s.indices[lo:hi].astype(np.int64), s.data[lo:hi].copy()
        dropped = (cols, vals, float(s.rhs[0]))
        diag = vals[cols == 0].sum()
        s.data[lo:hi] = np.where(cols == 0, diag, 0.0)
        s.rhs[0] = 0.0
    # Column 0 leaves every other row (u_0 = 0 is known).
    col0 = s.indices == 0
    if part.row0 == 0 and part.n_local > 0:
        col0[int(s.indptr[0]):int(s.indptr[1])] = False
    s.data[col0] = 0.0
    return dropped


def dropped_residual(comm, part, u, dropped, neumann):
    """``|b_0 - (A u)_0|`` of the dropped equation over the mean |b_i|.  Collective."""
    cols, vals, rhs0 = dropped
    values = fetch(comm, part, u, cols)
    r = abs(rhs0 - float(np.dot(vals, values))) if len(cols) else 0.0
    r = comm.allreduce(r)
    n = comm.allreduce(part.n_local)
    return float(r / max(neumann["rhs_abs_mean"], 1e-300)) if n else 0.0


def zero_mean_shift(comm, u, vol, exact_rows):
    """The constant that gives ``u`` the (volume-weighted) mean of the exact solution at the rows,
    or zero mean without one (``exact_rows`` None).  Collective."""
    ref = np.sum(vol * exact_rows) if exact_rows is not None else 0.0
    sums = comm.allreduce(np.array([np.sum(vol * u), ref, np.sum(vol)]))
    return (sums[1] - sums[0]) / sums[2]
