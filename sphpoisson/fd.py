"""Cell-centred finite-difference reference solver for ``lap(u) = f`` on a box.

The unknowns sit at the cell centres ``x_i = lo + (i + 1/2) dx`` of ``n`` cells per axis, i.e.
exactly on the uniform SPH lattice, so both methods report errors on the same point set.
``fd.order`` picks the scheme (``D_a`` is the 3-point second difference along axis ``a``):

* ``2``: the (2d+1)-point Laplacian ``sum_a D_a u = f``.
* ``4``: the compact Mehrstellen scheme ``(sum_a D_a + sum_{a<b} (h_a^2 + h_b^2)/12 D_a D_b) u
  = f + sum_a h_a^2/12 f_aa`` (3, 9, 19 points in 1D, 2D, 3D; any spacing per axis).
* ``6``: the same stencil plus ``h^4/30 D_x D_y D_z`` in 3D (27 points), with the sixth-order
  right-hand side ``f + h^2/12 lap(f) + h^4/360 (sum_a f_aaaa + 4 sum_{a<b} f_aabb)``.  A
  nine-point (2D) or 27-point (3D) stencil is sixth order only when every axis has the same
  spacing (the h^4 term of an anisotropic stencil is not a multiple of the Laplacian), so
  ``fd.order = 6`` requires it.

Both corrections come from ``L = (1 + P) lap + O(h^{order})``: with ``lap u = f`` the scheme is
``L_h u = (1 + P) f``.  The second derivatives ``f_aa`` are exact (automatic differentiation of
``problem.source``); the fourth derivatives of order 6 are 3-point differences of those, so the
source is evaluated up to one cell (half a cell beyond the wall) outside the box.

Walls close the stencil with one layer of ghost cells.  A ghost on one wall is the value at
``-dx/2`` of the polynomial through the wall datum (the Dirichlet value, or the normal derivative
of a Neumann wall) and the first ``q`` cells inward (``q = 1, 5, 6`` for orders 2, 4, 6; ``q = 1``
is the antisymmetric ghost ``2 g - u_0`` and the Neumann ghost ``u_0 + dx q_n``).  A ghost beyond
two or three walls (the corners of the 9/19/27-point stencils) is extrapolated along its first
such axis from ``q + 1`` ghosts beyond the remaining walls, with no wall datum (the datum would
lie outside the box).  Order 2 changes only the diagonal and the right-hand side, so its matrix
stays symmetric (CG); orders 4 and 6 are not symmetric: GMRES, right-preconditioned by
BoomerAMG built on the second-order matrix of the same walls (AMG on the compact matrices
themselves, whose wall rows are far from an M-matrix, stalls in 3D).  The closure polynomials
(``q`` = 5, 6) were chosen by measurement: ``q = order`` for order 4 left a pre-asymptotic
cancellation between wall and interior errors (3.70 then 3.84 on sin(pi x) sin(pi y)); at least
``2 (q + 1)`` cells per axis keep the two walls' polynomials apart.  At least one wall must be
Dirichlet (a pure Neumann problem has no unique solution).

The system is assembled as ``A = -V L_h``, ``b = -V (rhs - wall terms)`` with the cell volume
``V = prod(dx_a)``.  A PETSc DMDA distributes the grid (:class:`sphpoisson.solver.BoxGrid`;
PETSc picks the process grid); every owned row is built with numpy from its global multi-index
(a ghost's interior cells may lie on another rank: only their global numbers are needed) and
handed to :func:`sphpoisson.solver.create_matrix` in the DMDA's global ordering.
"""

import itertools
import math
import types

import numpy as np
import scipy.sparse as sp
from mpi4py import MPI

from . import solver
from .diagnostics import relative_errors
from .geometry.shapes import box_parts
from .expressions import compile_expression
from .wall_extrapolation import extrapolation_weights
from .timing import StageTimer

#: The orders ``fd.order`` accepts.
ORDERS = (2, 4, 6)
#: Interior cells in the polynomial of a wall's ghost cell, per order.
EXTRAPOLATION_CELLS = {2: 1, 4: 5, 6: 6}


def min_cells(order):
    """The fewest cells per axis for ``order``: the two walls' ghost polynomials share no cell.

    (Overlapping closures were measured to give a singular matrix, order 6 with 8 cells.)
    """
    return 1 if order == 2 else 2 * (EXTRAPOLATION_CELLS[order] + 1)


def _grid(case):
    """Cells per axis, lower corners, spacings and the cell volume of the case's box."""
    n = [int(m) for m in case["particles"]["n"]]
    lo = np.array([b[0] for b in case["domain"]["box"]], dtype=float)
    hi = np.array([b[1] for b in case["domain"]["box"]], dtype=float)
    dx = (hi - lo) / np.array(n)
    return n, lo, hi, dx, float(np.prod(dx))


def _order(case):
    return int(case.get("fd", {}).get("order", 2))


def stencil(order, dx):
    """Offsets ``(k, d)`` and weights ``(k,)`` of the scheme's Laplacian with spacings ``dx``.

    Built as the products of 3-point second differences ``D_a`` described in the module
    docstring, so the weights of every order and dimension come from one formula.
    """
    dim = len(dx)
    d1 = np.array([1.0, -2.0, 1.0])                       # D_a, times dx_a^2

    def product(axes):
        """Offsets and weights of prod_{a in axes} D_a (unscaled)."""
        offs, wts = [], []
        for pick in itertools.product((-1, 0, 1), repeat=len(axes)):
            o = np.zeros(dim, dtype=np.int64)
            o[list(axes)] = pick
            offs.append(o)
            wts.append(np.prod([d1[p + 1] for p in pick]))
        return offs, wts

    terms = [((a,), 1.0 / dx[a] ** 2) for a in range(dim)]
    if order >= 4:
        terms += [((a, b), (dx[a] ** 2 + dx[b] ** 2) / 12.0 / (dx[a] * dx[b]) ** 2)
                  for a, b in itertools.combinations(range(dim), 2)]
    if order >= 6 and dim == 3:
        terms.append(((0, 1, 2), dx[0] ** 4 / 30.0 / np.prod(dx) ** 2))
    table = {}
    for axes, scale in terms:
        for o, w in zip(*product(axes)):
            table[tuple(o)] = table.get(tuple(o), 0.0) + scale * w
    offsets = np.array(sorted(table), dtype=np.int64).reshape(-1, dim)
    return offsets, np.array([table[tuple(o)] for o in offsets])


def rhs_values(order, source, points, dx):
    """The scheme's right-hand side ``(1 + P) f`` at ``points`` (see the module docstring)."""
    f = source.at(points)
    if order == 2:
        return f
    dim = len(dx)
    faa = source.second_derivatives(points)               # (n, d), exact
    out = f + faa @ (dx ** 2 / 12.0)
    if order == 6:
        h4 = dx[0] ** 4 / 360.0
        fourth = np.zeros(len(points))
        for b in range(dim):
            step = np.zeros(dim)
            step[b] = dx[b]
            # 3-point differences of the exact f_aa along b: f_aabb (O(h^2), enough at h^4).
            dbb = (source.second_derivatives(points + step) - 2.0 * faa
                   + source.second_derivatives(points - step)) / dx[b] ** 2
            fourth += dbb[:, b] + 2.0 * (dbb.sum(axis=1) - dbb[:, b])   # f_bbbb + 2 sum_{a!=b} f_aabb
        out += h4 * fourth
    return out


def _box_conditions(case):
    from .boundary import Conditions
    dim = case["domain"]["dim"]
    exact = compile_expression(case["problem"]["exact"], "problem.exact")
    parts = types.SimpleNamespace(parts=box_parts(dim))
    return Conditions(case, parts, exact), exact


def _close_walls(order, n, lo, hi, dx, rows, idx, w, rhs, cond):
    """Replace ghost-cell terms (indices -1 or n_a) by interior terms and wall data.

    ``rows``, ``idx`` (terms x d) and ``w`` are the stencil terms; wall data enter ``rhs``.
    Returns the terms with every index inside the grid.
    """
    dim = len(n)
    q = EXTRAPOLATION_CELLS[order]
    for a in range(dim):
        for side in (0, 1):
            ghost_cell = idx[:, a] == (-1 if side == 0 else n[a])
            if not ghost_cell.any():
                continue
            later = np.zeros(len(idx), dtype=bool)
            for b in range(a + 1, dim):
                later |= (idx[:, b] < 0) | (idx[:, b] >= n[b])
            part = 2 * a + side
            keep = ~ghost_cell
            new_rows, new_idx, new_w = [rows[keep]], [idx[keep]], [w[keep]]
            for pure in (False, True):
                sel = np.flatnonzero(ghost_cell & (later == pure))
                if not len(sel):
                    continue
                datum = None if pure else ("neumann" if cond.neumann[part] else "dirichlet")
                cells, wall = extrapolation_weights(q + 1 if pure else q, datum)
                for m, c in enumerate(cells):
                    t = idx[sel].copy()
                    t[:, a] = m if side == 0 else n[a] - 1 - m
                    new_rows.append(rows[sel])
                    new_idx.append(t)
                    new_w.append(w[sel] * c)
                if datum is None:
                    continue
                foot = lo + (idx[sel] + 0.5) * dx
                foot[:, a] = lo[a] if side == 0 else hi[a]
                pid = np.full(len(sel), part)
                if datum == "dirichlet":
                    g = cond.dirichlet(pid, foot)
                else:
                    normal = np.zeros((len(sel), dim))
                    normal[:, a] = -1.0 if side == 0 else 1.0
                    g = -dx[a] * cond.flux(pid, foot, normal)      # du/ds, s inward in cells
                np.subtract.at(rhs, rows[sel], w[sel] * wall * g)
            rows = np.concatenate(new_rows)
            idx = np.concatenate(new_idx)
            w = np.concatenate(new_w)
    return rows, idx, w


def assemble_fd(comm, case, timer=None):
    """Assemble the FD system of ``case`` on ``comm`` without solving it.

    Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    case : dict
        A resolved case (``domain``, ``particles.n``, ``problem.exact``/``source``,
        ``boundary.conditions``, ``fd.order``; ``boundary`` and ``fd`` may be left out: all
        walls Dirichlet, order 2).
    timer : StageTimer, optional
        Receives the stages ``"grid"`` and ``"assembly"``.

    Returns
    -------
    A : PETSc.Mat
        The matrix ``-V L_h`` (flagged symmetric for order 2); the caller destroys it.
    b : PETSc.Vec
        The right-hand side in the same row layout; the caller destroys it.
    meta : dict
        ``points`` (n_local, dim), ``global_id`` (natural lexicographic index, x fastest, int64),
        ``volume`` (n_local,), ``u_exact`` (n_local,), ``n_unknowns`` and ``nnz`` (global),
        ``order``, ``symmetric`` and ``preconditioner`` (for orders 4 and 6 the second-order
        matrix of the same walls, which the preconditioner is built from; the caller hands it
        to :func:`solver.solve` or destroys it; None for order 2).
    """
    timer = timer or StageTimer()
    dim = case["domain"]["dim"]
    order = _order(case)
    n, lo, hi, dx, vol = _grid(case)
    n_glob = math.prod(n)
    case = {**case, "boundary": case.get("boundary", {"conditions": {}, "periodic": []})}
    cond, exact = _box_conditions(case)
    if np.all(cond.neumann):
        raise ValueError("fd: a pure Neumann problem has no unique solution; make one wall Dirichlet")
    source = compile_expression(case["problem"]["source"], "problem.source")

    grid = None
    try:                     # the DMDA goes however the assembly ends
        with timer.stage("grid"):
            grid = solver.BoxGrid(comm, n)
            ranges = grid.ranges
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
            rhs = rhs_values(order, source, points, dx)
            # Natural -> PETSc numbering (collective: the ordering is built on first use).
            petsc_id = grid.to_petsc(global_id)
            row0 = comm.exscan(n_loc) or 0
            diag_ok = np.array_equal(petsc_id, row0 + lin)
            del petsc_id
            # create_matrix owns rows by rank-ordered blocks; the DMDA numbering must match it.
            if not comm.allreduce(bool(diag_ok), op=MPI.LAND):
                raise RuntimeError("fd: DMDA ownership differs from the matrix row block")

            def matrix(order, rhs):
                offsets, weights = stencil(order, dx)
                rows = np.repeat(lin, len(offsets))
                idx = (ijk[:, None, :] + offsets[None, :, :]).reshape(-1, dim)
                w = np.tile(weights, n_loc)
                rows, idx, w = _close_walls(order, n, lo, hi, dx, rows, idx, w, rhs, cond)
                cols = grid.to_petsc(idx @ gstride).astype(np.int64)
                # Sum the terms per (row, column): sorted CSR without duplicates.
                csr = sp.csr_matrix((-vol * w, (rows, cols)), shape=(n_loc, n_glob))
                csr.sort_indices()
                return csr, solver.create_matrix(comm, n_loc, n_glob, csr.indptr.astype(np.int64),
                                                 csr.indices.astype(np.int64), csr.data,
                                                 symmetric=order == 2)

            csr, A = matrix(order, rhs)
            # The second-order matrix (SPD, same walls) preconditions the compact schemes: BoomerAMG
            # on their own matrices, far from M-matrices at the walls, stalls in 3D.
            P = matrix(2, np.zeros(n_loc))[1] if order > 2 else None
            b = solver.vector(comm, -vol * rhs, n_glob)
            nnz = comm.allreduce(int(csr.nnz))
    finally:
        if grid is not None:
            grid.destroy()

    meta = {"points": points, "global_id": global_id, "volume": np.full(n_loc, vol),
            "u_exact": exact.at(points), "n_unknowns": n_glob, "nnz": nnz,
            "order": order, "symmetric": order == 2, "preconditioner": P}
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
    with solver.LinearProblem(comm, A, b, meta["symmetric"], preconditioner=meta.pop("preconditioner")) as problem:
        # A preconditioner from the SPD second-order matrix gets the SPD BoomerAMG table.
        u, info = problem.solve(case["solver"], prefix="fd_", amg_defaults=solver.BOOMERAMG_DEFAULTS)
    # solve() times its own setup and solve; book them as stages.
    for stage, key in (("ksp_setup", "setup_seconds"), ("ksp_solve", "solve_seconds")):
        timer.seconds[stage] = timer.seconds.get(stage, 0.0) + info[key]
    with timer.stage("errors"):
        errors = relative_errors(comm, u, meta["u_exact"], meta["volume"])
    return {**meta, "u": u, "ksp": info, "errors": errors}
