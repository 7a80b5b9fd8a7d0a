"""Every PETSc call of the pipeline lives here: distributed matrix assembly and the KSP solve.

Options precedence (highest first): the command line / ``PETSC_OPTIONS``, then the case's
``[solver.petsc]`` table, then the case's ``solver.*`` keys, then our defaults (CG for symmetric
matrices, GMRES otherwise, hypre BoomerAMG with :data:`BOOMERAMG_DEFAULTS`).  All options use
the prefix ``sph_`` for the SPH solve and ``fd_`` for the finite-difference reference, e.g.
``-sph_ksp_monitor``.
"""

import numpy as np
from petsc4py import PETSc

from . import console




def reason_name(reason):
    """Name of a KSP converged reason (built at run time: the names changed after 3.18)."""
    names = {v: k for k, v in vars(PETSc.KSP.ConvergedReason).items()
             if isinstance(v, int) and not k.startswith("_")}
    return names.get(int(reason), str(int(reason)))


def _rows_sorted(indptr, indices, block=1 << 20):
    """True if the column indices increase strictly within every row (CSR).

    Checked in blocks of entries, so that the temporaries stay small.
    """
    indices = np.asarray(indices)
    n = len(indices)
    if n < 2:
        return True
    starts = np.asarray(indptr[1:-1])
    starts = starts[(starts > 0) & (starts < n)]          # a row may start below the last one
    for lo in range(1, n, block):
        hi = min(lo + block, n)
        up = indices[lo:hi] > indices[lo - 1:hi - 1]
        first, last = np.searchsorted(starts, [lo, hi])
        up[starts[first:last] - lo] = True
        if not up.all():
            return False
    return True


def _sorted_rows(indptr, indices, data):
    """A copy of the CSR with columns sorted within rows (scipy's canonical format)."""
    import scipy.sparse as sp
    n_cols = int(np.max(indices, initial=0)) + 1
    c = sp.csr_matrix((data, indices, indptr), shape=(len(indptr) - 1, n_cols))
    c.sort_indices()
    return c.indptr, c.indices, c.data


def split_rows(row0, n_local, indptr, indices, data):
    """Split owned CSR rows (global, sorted columns) into PETSc's diagonal and off-diagonal blocks.

    Returns ``((di, dj, da), (oi, oj, oa))`` in PETSc's integer type: the diagonal block with
    local column numbers ``column - row0`` and the off-diagonal block with global ones, each
    with its own row pointers and columns still sorted within rows.  One pass over the entries;
    the off-diagonal entries (couplings to other ranks) are few.
    """
    it = PETSc.IntType
    indptr = np.asarray(indptr)
    indices = np.asarray(indices)
    data = np.asarray(data, dtype=PETSc.ScalarType)
    outside = indices < row0
    outside |= indices >= row0 + n_local
    off_pos = np.flatnonzero(outside)
    off_rows = np.searchsorted(indptr, off_pos, side="right") - 1
    off_count = np.bincount(off_rows, minlength=n_local)
    oi = np.zeros(n_local + 1, dtype=it)
    np.cumsum(off_count, out=oi[1:])
    di = np.zeros(n_local + 1, dtype=it)
    np.cumsum(np.diff(indptr) - off_count, out=di[1:])
    oj = indices[off_pos].astype(it)
    oa = data[off_pos]
    del off_pos, off_rows, off_count
    if len(oj):
        inside = np.logical_not(outside, out=outside)
        dj = indices[inside].astype(it, copy=False)
        da = data[inside]
        del inside
    else:
        del outside
        dj = indices.astype(it, copy=True)
        da = data.copy()
    if row0:
        dj -= it(row0)
    return (di, dj, da), (oi, oj, oa)


def create_matrix(comm, n_local, n_global, indptr, indices, data, symmetric=False):
    """Return an assembled MPIAIJ matrix from this rank's owned rows in CSR form.

    Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    n_local, n_global : int
        Owned rows (and columns) on this rank, and in all.  Rank r owns the contiguous block of
        global numbers that starts at the exclusive prefix sum of ``n_local``.
    indptr, indices, data : arrays
        Local row pointers, *global* column indices (no duplicates) and values.  Columns in any
        order within a row; sorted rows (what :mod:`sphpoisson.assembly` and :mod:`sphpoisson.fd`
        build) are used as they are, others are sorted first.
    symmetric : bool
        Flag the matrix symmetric (CG, and the transpose null space falls back on the null space).

    No copy of the entries through PETSc's preallocation: the matrix is made from arrays that
    it keeps (``MatCreateMPIAIJWithSplitArrays``; on one rank ``MatCreateSeqAIJWithArrays``, which
    then shares the caller's arrays when they already have PETSc's types, so they must not be
    changed while the matrix lives).
    """
    it = PETSc.IntType
    if not _rows_sorted(indptr, indices):
        indptr, indices, data = _sorted_rows(indptr, indices, data)
    size = ((n_local, n_global), (n_local, n_global))
    if comm.Get_size() == 1:
        csr = (np.ascontiguousarray(indptr, dtype=it), np.ascontiguousarray(indices, dtype=it),
               np.ascontiguousarray(data, dtype=PETSc.ScalarType))
    else:
        row0 = comm.exscan(n_local) or 0
        csr = split_rows(row0, n_local, indptr, indices, data)
    A = PETSc.Mat().createAIJWithArrays(size, csr, comm=comm)
    del csr
    A.assemble()
    if symmetric:
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    return A


# BoomerAMG settings that differ from hypre's defaults, for every symmetric positive definite
# solve, SPH and FD alike (each group is left out as a whole when any of its options is given).
# Measured on the benchmark
# (1024^2, 2 ranks; KSP setup + solve: SPH 1.82 s -> 0.96 s, FD 0.89 s -> 0.73 s, same CG
# iteration counts give or take one) and checked on perturbed/chaotic sets, MEA, h/dx = 2, 3D and
# the GMRES forms:
#  * forward hybrid Gauss-Seidel down and backward up, without C/F ordering: one sweep per
#    smoothing step instead of symmetric-SOR's two, and the V-cycle stays symmetric (CG);
#  * modified Ruge-Stueben coarsening with direct interpolation: a cheaper setup.
BOOMERAMG_DEFAULTS = (
    {"pc_hypre_boomeramg_relax_type_down": "SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_up": "backward-SOR/Jacobi",
     "pc_hypre_boomeramg_relax_type_all": None},            # given: the user's choice stands
    {"pc_hypre_boomeramg_no_CF": "1"},
    {"pc_hypre_boomeramg_coarsen_type": "modifiedRuge-Stueben"},
    {"pc_hypre_boomeramg_interp_type": "direct"},
)
# For the GMRES solves of the corrected Laplacians (``fatehi_manzari`` and the others; the other
# matrices that are not SPD keep hypre's defaults: the indefinite second-derivative form, for
# one, stops converging in 10,000 iterations with these).  Measured on the issue-5 benchmark
# (Fatehi-Manzari, eta = 0.4999, 1024^2, 2 ranks; KSP setup + solve, GMRES iterations):
# hypre's defaults 4.84 s (11), HMIS + ext+i (P_max 4) + the hybrid Gauss-Seidel above 2.30 s
# (9), plus one level of aggressive coarsening 1.91 s (16), PMIS with two paths 1.81 s (15):
#  * PMIS coarsening with extended+i interpolation truncated to 4 entries per row: sparse
#    coarse grids for a matrix with ~21 entries per row;
#  * aggressive coarsening on the finest level (two paths): a much cheaper setup, a few more
#    iterations.
# The same table serves the CG solves of disordered particle sets (perturbed with eta > 0,
# chaotic), where it beats the lattice table (MCG, KSP setup + solve, 2 ranks): eta = 0.4999
# 1024^2 2.51 s -> 1.62 s, eta = 0.3215 512^2 0.59 -> 0.47 s, chaotic h = 2 dx 512^2 1.14 ->
# 0.94 s; on the lattice it loses (0.96 s -> 1.45 s), so the lattice keeps BOOMERAMG_DEFAULTS.
# The smoother stays the symmetric forward/backward pair, so the V-cycle suits CG.
BOOMERAMG_PMIS_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "PMIS"},
    {"pc_hypre_boomeramg_interp_type": "ext+i", "pc_hypre_boomeramg_P_max": "4"},
    {"pc_hypre_boomeramg_agg_nl": "1", "pc_hypre_boomeramg_agg_num_paths": "2"},
)
_OURS = set()      # options database keys set by a case or by our defaults (not the command line)


def _clear_ours(prefix):
    """Take the previous solve's case options and defaults under ``prefix`` out of the database,
    so that they never leak into the next solve of the same process (a study)."""
    opts = PETSc.Options()
    for key in [k for k in _OURS if k.startswith(prefix)]:
        opts.delValue(key)
        _OURS.discard(key)


def _push_defaults(prefix, groups):
    """Put BoomerAMG defaults (a table such as :data:`BOOMERAMG_DEFAULTS`) into the options
    database where nothing else is given: a group of options is left out as a whole when the
    command line or the case gave any of its keys.
    """
    opts = PETSc.Options()
    for group in groups:
        if any(opts.hasName(prefix + k) for k in group):
            continue                 # the user set this group: their choice stands
        for key, value in group.items():
            if value is not None:
                opts[prefix + key] = value
                _OURS.add(prefix + key)


def _push_case_options(prefix, solver_case):
    """Put the case's ``[solver.petsc]`` keys into the options database unless the command line
    gave them."""
    opts = PETSc.Options()
    for key, value in solver_case.get("petsc", {}).items():
        if not opts.hasName(prefix + key):
            opts[prefix + key] = value
            _OURS.add(prefix + key)


def _hypre_operator(A, pc):
    """Whether the solve should run on a MATHYPRE copy of ``A`` (see :func:`solve`)."""
    return pc.getType() == "hypre" and A.getType() in ("seqaij", "mpiaij")


def solve(comm, A, b, solver_case, symmetric, prefix="sph_", nullspace=None, keep_matrix=False,
          amg_defaults=None, preconditioner=None):
    """Solve ``A x = b`` with KSP; return ``(x_local, info)``.

    Collective.  ``x_local`` is a numpy copy of this rank's entries; ``info`` holds the
    iterations, the converged reason (integer and name), ``converged``, the final residual
    norm, the KSP and PC types actually used and the setup/solve seconds.

    With a hypre preconditioner the matrix is handed to hypre once: ``A`` (AIJ) is converted to
    PETSc's MATHYPRE type, which the Krylov method multiplies with and BoomerAMG builds its
    hierarchy from (PCHYPRE would otherwise keep a private hypre copy next to ``A``: two
    copies of the matrix at the memory peak).  Unless ``keep_matrix`` is true, ``A`` is then
    destroyed, so the caller may only call ``A.destroy()`` (a no-op) after the solve.  The
    conversion is timed as part of the setup, where PCHYPRE does it too.

    ``amg_defaults`` is the table of BoomerAMG defaults (default: :data:`BOOMERAMG_DEFAULTS` for
    a symmetric matrix, none, i.e. hypre's own, otherwise).

    ``preconditioner``, a matrix of ``A``'s layout, is the one the preconditioner is built from
    in place of ``A`` (``KSPSetOperators(A, P)``); it is handed to hypre and destroyed after the
    solve, while ``A`` stays an AIJ matrix that the Krylov method multiplies with (and that the
    caller destroys).
    """
    import time
    _clear_ours(prefix)
    _push_case_options(prefix, solver_case)
    _push_defaults(prefix, (BOOMERAMG_DEFAULTS if symmetric else ()) if amg_defaults is None else amg_defaults)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp_type = solver_case.get("ksp_type", "auto")
    ksp.setType(("cg" if symmetric else "gmres") if ksp_type == "auto" else ksp_type)
    if preconditioner is not None and ksp.getType() in ("gmres", "fgmres", "lgmres"):
        # Preconditioned by another matrix, left preconditioning would stop on |P^-1 r|, which
        # can be orders of magnitude below |r|: the right-preconditioned residual is the true one.
        ksp.setPCSide(PETSc.PC.Side.RIGHT)
    pc = ksp.getPC()
    pc.setType(solver_case.get("pc_type", "hypre"))
    if pc.getType() == "hypre":
        pc.setHYPREType("boomeramg")
    atol = solver_case.get("atol", 0.0) or PETSc.DEFAULT
    ksp.setTolerances(rtol=solver_case.get("rtol", 1e-8), atol=atol,
                      max_it=solver_case.get("max_it", 10000))
    b_norm = b.norm()          # of the data as given (the projection below may remove most of it)
    if nullspace is not None:
        # Singular system: project the right-hand side on the range (the least-squares solution
        # for incompatible data; the caller reports the compatibility it measured).
        A.setNullSpace(nullspace)
        nullspace.remove(b)
    ksp.setFromOptions()
    x = b.duplicate()
    t0 = time.perf_counter()
    console.started("ksp_setup")
    op = A
    if preconditioner is not None:
        pmat = preconditioner
        if _hypre_operator(preconditioner, pc):
            pmat = preconditioner.convert("hypre", PETSc.Mat())
            preconditioner.destroy()
        ksp.setOperators(A, pmat)
    elif _hypre_operator(A, pc):
        op = A.convert("hypre", PETSc.Mat())
        if symmetric:
            op.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        if nullspace is not None:
            op.setNullSpace(nullspace)
        ksp.setOperators(op)
        if not keep_matrix:
            A.destroy()
    ksp.setUp()
    t1 = time.perf_counter()
    console.done("ksp_setup", t1 - t0)
    monitor = console.ksp_monitor(solver_case.get("rtol", 1e-8))
    if monitor is not None:
        ksp.setMonitor(monitor)
    console.started("ksp_solve")
    ksp.solve(b, x)
    t2 = time.perf_counter()
    console.done("ksp_solve", t2 - t1)
    reason = int(ksp.getConvergedReason())
    # The true residual: left-preconditioned GMRES stops on the preconditioned one, which a broken
    # preconditioner (BoomerAMG on a matrix far from an M-matrix) can make tiny while the solution
    # is garbage.  A solve stopped by rtol whose true relative residual exceeds sqrt(rtol), or is
    # not finite (a singular matrix under LU), is reported as not converged
    # (DIVERGED_TRUE_RESIDUAL, PETSc's own reason kept alongside).
    res = b.duplicate()
    op.mult(x, res)
    res.aypx(-1.0, b)                        # b - A x
    true_rel = res.norm() / b_norm if b_norm > 0 else res.norm()
    res.destroy()
    rtol_used = float(ksp.getTolerances()[0])
    converged = reason > 0
    failure = None
    if converged and reason == int(PETSc.KSP.ConvergedReason.CONVERGED_RTOL) and not true_rel <= rtol_used ** 0.5:
        converged = False
        failure = (f"true relative residual {true_rel:.2e} > sqrt(rtol) = {rtol_used ** 0.5:.0e} although PETSc "
                   f"reports {reason_name(reason)} on the preconditioned residual")
    info = {
        "iterations": int(ksp.getIterationNumber()),
        "reason": reason,
        "reason_name": reason_name(reason) if failure is None else "DIVERGED_TRUE_RESIDUAL",
        "petsc_reason_name": reason_name(reason),
        "converged": converged,
        "true_residual_relative": float(true_rel),
        "residual_norm": float(ksp.getResidualNorm()),
        "ksp_type": ksp.getType(),
        "pc_type": ksp.getPC().getType(),
        "rtol": rtol_used,
        "setup_seconds": t1 - t0,
        "solve_seconds": t2 - t1,
    }
    if failure is not None:
        info["failure"] = failure
    if info["pc_type"] == "hypre":
        info["hypre_type"] = ksp.getPC().getHYPREType()
    out = x.getArray().copy()
    x.destroy()
    ksp.destroy()
    if op is not A:
        op.destroy()
    if preconditioner is not None:
        pmat.destroy()
    return out, info


def vector(comm, values, n_global):
    """A distributed PETSc vector holding this rank's ``values``.  Collective."""
    v = PETSc.Vec().createMPI((len(values), n_global), comm=comm)
    v.setArray(np.ascontiguousarray(values, dtype=PETSc.ScalarType))
    return v


def options_used():
    """All options in the PETSc database (recorded in the summary).  Not collective."""
    return {k: str(v) for k, v in PETSc.Options().getAll().items()}


def hypre_version():
    """The version of the hypre library PETSc loaded ("2.26.0"), or None if it cannot be told.

    Not collective.  hypre's own ``HYPRE_VersionNumber`` (hypre >= 2.20), asked through ctypes
    of the library this process mapped (petsc4py does not expose it).
    """
    import ctypes
    try:
        with open("/proc/self/maps") as f:
            path = next((line.split()[-1] for line in f if "libHYPRE" in line), None)
        if path is None:
            return None
        lib = ctypes.CDLL(path)
        parts = [ctypes.c_int() for _ in range(3)]
        if lib.HYPRE_VersionNumber(*(ctypes.byref(p) for p in parts), None) != 0:
            return None
        return ".".join(str(p.value) for p in parts)
    except (OSError, AttributeError):
        return None


def versions():
    """PETSc/petsc4py/hypre version strings.  Not collective."""
    import petsc4py
    return {"petsc": ".".join(map(str, PETSc.Sys.getVersion())), "petsc4py": petsc4py.__version__,
            "hypre": hypre_version()}


def constant_nullspace(comm):
    """The null space of the constants (pure Neumann, fully periodic).  Collective."""
    return PETSc.NullSpace().create(constant=True, comm=comm)
