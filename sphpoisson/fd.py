"""Cell-centred finite-difference reference solver for ``lap(u) = f`` with Dirichlet walls.

The unknowns sit at the cell centres ``x_i = lo + (i + 1/2) dx`` of ``n`` cells per axis, i.e.
exactly on the uniform SPH lattice, so both methods report errors on the same point set.  The
(2d+1)-point Laplacian uses each axis' own spacing; a wall closes the stencil with the
antisymmetric ghost ``u_ghost = 2 g(x_wall) - u_i`` (second order, and only the diagonal and the
right-hand side change, so the matrix stays symmetric).  The system is assembled in the SPD form
``A = -V L_h``, ``b = -V f + boundary terms`` with the cell volume ``V = prod(dx_a)``, so that
CG + BoomerAMG applies.

A PETSc DMDA distributes the grid (PETSc picks the process grid); the owned rows are built with
numpy in one pass and handed to :func:`sphpoisson.solver.create_matrix` in the DMDA's global
ordering.
"""

import math

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from . import solver
from .diagnostics import relative_errors
from .expressions import compile_expression
from .timing import StageTimer


def _grid(case):
    """Cells per axis, lower corners, spacings and the cell volume of the case's box."""
    n = [int(m) for m in case["particles"]["n"]]
    lo = np.array([b[0] for b in case["domain"]["box"]], dtype=float)
    hi = np.array([b[1] for b in case["domain"]["box"]], dtype=float)
    dx = (hi - lo) / np.array(n)
    return n, lo, hi, dx, float(np.prod(dx))


def assemble_fd(comm, case, timer=None):
    """Assemble the FD system of ``case`` on ``comm`` without solving it.

    Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    case : dict
        A resolved case (``domain``, ``particles.n``, ``problem.exact``/``source``).
    timer : StageTimer, optional
        Receives the stages ``"grid"`` and ``"assembly"``.

    Returns
    -------
    A : PETSc.Mat
        The SPD matrix ``-V L_h`` (flagged symmetric); the caller destroys it.
    b : PETSc.Vec
        The right-hand side in the same row layout; the caller destroys it.
    meta : dict
        ``points`` (n_local, dim), ``global_id`` (natural lexicographic index, x fastest, int64),
        ``volume`` (n_local,), ``u_exact`` (n_local,), ``n_unknowns`` and ``nnz`` (global).
    """
    timer = timer or StageTimer()
    dim = case["domain"]["dim"]
    n, lo, hi, dx, vol = _grid(case)
    n_glob = math.prod(n)
    exact = compile_expression(case["problem"]["exact"], "problem.exact")
    source = compile_expression(case["problem"]["source"], "problem.source")

    with timer.stage("grid"):
        da = PETSc.DMDA().create(dim=dim, sizes=tuple(n), dof=1, stencil_width=1,
                                 stencil_type=PETSc.DMDA.StencilType.STAR,
                                 comm=comm)
        ranges = da.getRanges()
        start = np.array([r[0] for r in ranges], dtype=np.int64)
        m = np.array([r[1] - r[0] for r in ranges], dtype=np.int64)
        n_loc = int(np.prod(m))
        # Owned box in local lexicographic order (x fastest): this is the order of the rank's
        # block of the DMDA's global (PETSc) numbering.
        lin = np.arange(n_loc, dtype=np.int64)
        lstride = np.concatenate(([1], np.cumprod(m)[:-1]))
        ijk = start + (lin[:, None] // lstride) % m            # (n_loc, dim) global indices
        gstride = np.concatenate(([1], np.cumprod(n)[:-1])).astype(np.int64)
        global_id = ijk @ gstride
        points = lo + (ijk + 0.5) * dx

    with timer.stage("assembly"):
        # Entries per row: the centre, then the -/+ neighbour along each axis.
        cols = np.empty((n_loc, 2 * dim + 1), dtype=np.int64)
        vals = np.zeros((n_loc, 2 * dim + 1))
        valid = np.ones((n_loc, 2 * dim + 1), dtype=bool)
        cols[:, 0] = global_id
        rhs = -vol * source.at(points)
        diag = np.zeros(n_loc)
        for a in range(dim):                                   # loop over axes, not rows
            w = vol / dx[a] ** 2
            for s, side in ((-1, 0), (1, 1)):
                k = 1 + 2 * a + side
                inside = (ijk[:, a] + s >= 0) & (ijk[:, a] + s < n[a])
                cols[:, k] = global_id + s * gstride[a]
                vals[:, k] = -w
                valid[:, k] = inside
                # Wall: the ghost 2g - u_i doubles this side's diagonal share, adds 2 w g to b.
                wall = ~inside
                diag += np.where(wall, 2.0 * w, w)
                if wall.any():
                    xw = points[wall].copy()
                    xw[:, a] = lo[a] if s < 0 else hi[a]
                    rhs[wall] += 2.0 * w * exact.at(xw)
        vals[:, 0] = diag
        cols[~valid] = 0                       # off-grid slots: any valid id for the AO
        # Natural -> PETSc numbering (collective: the AO is built on first use).
        ao = da.getAO()
        cols = ao.app2petsc(cols.ravel().astype(PETSc.IntType)).astype(np.int64)
        cols = cols.reshape(n_loc, 2 * dim + 1)
        da.destroy()
        # create_matrix owns rows by rank-ordered blocks; the DMDA numbering must match it.
        row0 = comm.exscan(n_loc) or 0
        if not comm.allreduce(bool(np.array_equal(cols[:, 0], row0 + lin)), op=MPI.LAND):
            raise RuntimeError("fd: DMDA ownership differs from the matrix row block")
        # Sorted columns per row: push the unused slots past every real column.
        cols[~valid] = np.iinfo(np.int64).max
        order = np.argsort(cols, axis=1, kind="stable")
        cols = np.take_along_axis(cols, order, axis=1)
        vals = np.take_along_axis(vals, order, axis=1)
        keep = np.take_along_axis(valid, order, axis=1)
        indptr = np.concatenate(([0], np.cumsum(keep.sum(axis=1))))
        A = solver.create_matrix(comm, n_loc, n_glob, indptr, cols[keep], vals[keep],
                                 symmetric=True)
        b = solver.vector(comm, rhs, n_glob)
        nnz = comm.allreduce(int(indptr[-1]))

    meta = {"points": points, "global_id": global_id, "volume": np.full(n_loc, vol),
            "u_exact": exact.at(points), "n_unknowns": n_glob, "nnz": nnz}
    return A, b, meta


def solve_fd(comm, case, timer=None):
    """Solve the case with the cell-centred FD reference scheme.

    Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    case : dict
        A resolved case; ``case["solver"]`` sets the KSP (options prefix ``fd_``).
    timer : StageTimer, optional
        Receives the stages ``"grid"``, ``"assembly"``, ``"ksp_setup"``, ``"ksp_solve"`` and
        ``"errors"``.

    Returns
    -------
    dict
        ``points``, ``u``, ``u_exact``, ``volume``, ``global_id`` (this rank's unknowns),
        ``n_unknowns``, ``nnz`` (global), ``ksp`` (the info of :func:`solver.solve`) and
        ``errors`` (the dict of :func:`relative_errors`).
    """
    timer = timer or StageTimer()
    A, b, meta = assemble_fd(comm, case, timer)
    try:
        u, info = solver.solve(comm, A, b, case["solver"], symmetric=True, prefix="fd_")
    finally:
        A.destroy()
        b.destroy()
    # solve() times its own setup and solve; book them as stages.
    for stage, key in (("ksp_setup", "setup_seconds"), ("ksp_solve", "solve_seconds")):
        timer.seconds[stage] = timer.seconds.get(stage, 0.0) + info[key]
    with timer.stage("errors"):
        errors = relative_errors(comm, u, meta["u_exact"], meta["volume"])
    return {**meta, "u": u, "ksp": info, "errors": errors}
