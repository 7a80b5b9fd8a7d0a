"""Every PETSc call of the pipeline lives here: distributed matrix assembly and the KSP solve.

Options precedence (highest first): the command line / ``PETSC_OPTIONS``, then the case's
``[solver.petsc]`` table, then the case's ``solver.*`` keys, then our defaults (CG for symmetric
matrices, GMRES otherwise, hypre BoomerAMG with :data:`BOOMERAMG_DEFAULTS`).  All options use
the prefix ``sph_`` for the SPH solve and ``fd_`` for the finite-difference reference, e.g.
``-sph_ksp_monitor``.
"""

import contextlib
import os
import sys

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from . import console
from .resources import release_freed_memory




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


def hypre_matrix_wanted(comm, solver_case, prefix="sph_"):
    """Whether :func:`create_hypre_matrix` should build the matrix of a solve.

    Collective.  True on more than one rank when the solve's preconditioner is hypre (the
    command line, then ``[solver.petsc]``, then ``solver.pc_type``, as :func:`solve` resolves
    it) and this PETSc offers ``MatHYPRESetPreallocation``.  On one rank PETSc 3.18 gives hypre
    only row sizes (``HYPRE_IJMatrixSetRowSizes``), so hypre fills an auxiliary copy first and
    streaming would save nothing: the AIJ matrix of :func:`create_matrix`, which shares our
    arrays there, is as small.  Every rank decides alike (same options, same size).
    """
    given = PETSc.Options().getAll()        # not getString: that would mark the option used
    pc_type = given.get(prefix + "pc_type", solver_case.get("petsc", {}).get("pc_type",
                                                                         solver_case.get("pc_type", "hypre")))
    return comm.Get_size() > 1 and str(pc_type) == "hypre" and _hypre_preallocation() is not None


def _hypre_preallocation():
    """PETSc's ``MatHYPRESetPreallocation`` through ctypes (petsc4py 3.18's ``setPreallocationNNZ``
    leaves a MATHYPRE matrix unallocated), or None where this PETSc has none."""
    import ctypes
    lib = _libpetsc()
    fn = getattr(lib, "MatHYPRESetPreallocation", None) if lib is not None else None
    if fn is None:
        return None
    pint = ctypes.c_int64 if np.dtype(PETSc.IntType).itemsize == 8 else ctypes.c_int32
    fn.argtypes = [ctypes.c_void_p, pint, ctypes.c_void_p, pint, ctypes.c_void_p]
    fn.restype = ctypes.c_int
    return fn


def _diagonal_counts(row0, n_local, indptr, indices, block):
    """Entries per row inside the diagonal block ``[row0, row0 + n_local)``, in blocks of rows."""
    it = PETSc.IntType
    dnnz = np.empty(n_local, dtype=it)
    for lo in range(0, n_local, block):
        hi = min(lo + block, n_local)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        cols = indices[p0:p1]
        inside = np.zeros(p1 - p0 + 1, dtype=np.int64)
        np.cumsum((cols >= row0) & (cols < row0 + n_local), out=inside[1:])
        ends = np.asarray(indptr[lo:hi + 1], dtype=np.int64) - p0
        dnnz[lo:hi] = np.diff(inside[ends])
    return dnnz


def create_hypre_matrix(comm, n_local, n_global, indptr, indices, data, symmetric=False, blocks=16):
    """Return an assembled MATHYPRE matrix from this rank's owned rows, consuming ``indices`` and ``data``.

    Collective.  The arguments are those of :func:`create_matrix` (global columns, no
    duplicates), but the rows go to hypre without an AIJ matrix in between: hypre's arrays are
    preallocated with the exact diagonal/off-diagonal counts of every row (with
    ``MAT_SORTED_FULL``, so hypre writes the rows straight into its CSR, no auxiliary copy),
    then filled with ``blocks`` blocks of rows from the last to the first, and after each block
    ``indices`` and ``data`` are shrunk in place (``ndarray.resize``, a ``realloc`` that returns
    the tail's pages) to the rows still to go.  At any moment the rank holds one copy of the
    matrix and one block, where :func:`create_matrix` followed by :func:`solve`'s conversion
    holds two.  ``indices``/``data`` must be arrays that own their memory and have no other
    views (what :mod:`sphpoisson.assembly` returns); otherwise they are left whole, and freed
    with the caller's last reference.  After each block the freed pages go back to the OS
    (:func:`sphpoisson.resources.release_freed_memory`): arrays served from inside the heap would
    keep them resident.  :func:`solve` hands the result to hypre as it is.
    """
    it = PETSc.IntType
    if not _rows_sorted(indptr, indices):
        indptr, indices, data = _sorted_rows(indptr, indices, data)
    indptr = np.asarray(indptr)
    row0 = comm.exscan(n_local) or 0
    block = max(-(-n_local // max(blocks, 1)), 1)
    # One C pass where the columns are int32 (the assembly's rows): diagonal-block counts and the
    # largest absolute row sum; numpy by blocks otherwise.
    row_max = None
    if np.dtype(it) == np.int32 and np.asarray(indices).dtype == np.int32:
        from .compiled import row_stats
        dnnz, row_max = row_stats(indptr, indices, data, row0, n_local)
    else:
        dnnz = _diagonal_counts(row0, n_local, indptr, indices, block)
    onnz = (np.diff(indptr) - dnnz).astype(it)
    A = PETSc.Mat().create(comm=comm)
    A.setSizes(((n_local, n_global), (n_local, n_global)))
    A.setType("hypre")
    # Set before the preallocation: it decides whether hypre keeps an auxiliary copy.
    A.setOption(PETSc.Mat.Option.SORTED_FULL, True)
    A.setOption(PETSc.Mat.Option.NO_OFF_PROC_ENTRIES, True)
    if _hypre_preallocation()(A.handle, 0, dnnz.ctypes.data, 0, onnz.ctypes.data) != 0:
        A.destroy()
        raise RuntimeError("MatHYPRESetPreallocation failed")
    del dnnz, onnz
    shrink = all(isinstance(a, np.ndarray) and a.flags.owndata and a.flags.c_contiguous for a in (indices, data))
    # ||A||_1 and ||A||_inf for the rounding bound of solve (MATHYPRE has no MatNorm), summed
    # as the blocks go: |a| by row, and by column unless the matrix is symmetric (then the two
    # norms agree); the columns of other ranks through a vector.
    col_abs = None if symmetric else PETSc.Vec().createMPI((n_local, n_global), comm=comm)
    if col_abs is not None:
        col_abs.set(0.0)
        own_cols = np.zeros(n_local)
    sum_rows = row_max is None
    row_max = row_max or 0.0
    for hi in range(n_local, 0, -block):
        lo = max(hi - block, 0)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        ptr = (indptr[lo:hi + 1] - p0).astype(it)
        cols = np.asarray(indices[p0:p1], dtype=it)
        vals = np.asarray(data[p0:p1], dtype=PETSc.ScalarType)
        A.setValuesIJV(ptr, cols, vals, rowmap=np.arange(row0 + lo, row0 + hi, dtype=it))
        if sum_rows or col_abs is not None:
            mag = np.abs(vals)
        if sum_rows:
            run = np.empty(len(mag) + 1)
            run[0] = 0.0
            np.cumsum(mag, out=run[1:])
            row_max = max(row_max, float(np.max(np.diff(run[ptr]), initial=0.0)))
            del run
        if col_abs is not None:
            mine = (cols >= row0) & (cols < row0 + n_local)
            _add_bins(own_cols, cols[mine] - row0, mag[mine])
            if not mine.all():
                away = ~mine
                col_abs.setValues(cols[away], mag[away], addv=PETSc.InsertMode.ADD_VALUES)
            del mine
        del cols, vals
        if shrink:
            try:
                indices.resize(p0, refcheck=False)
                data.resize(p0, refcheck=False)
            except ValueError:        # pragma: no cover - a view of the arrays exists
                shrink = False
            release_freed_memory()    # arrays inside the heap: their tail is freed, not unmapped
    A.assemble()
    norm_inf = comm.allreduce(row_max, op=MPI.MAX)
    norm_1 = norm_inf
    if col_abs is not None:
        col_abs.assemblyBegin()
        col_abs.assemblyEnd()
        with col_abs as values:
            values += own_cols
        norm_1 = col_abs.max()[1] if n_global else 0.0
        col_abs.destroy()
    nnz = comm.allreduce(int(indptr[-1]))
    A.setAttr(_NORM_BOUND, (float(np.sqrt(norm_1 * norm_inf)), nnz / max(n_global, 1)))
    if symmetric:
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    return A


_NORM_BOUND = "sph_norm_bound"     # the attribute that carries _norm_bound's figures


def _add_bins(target, index, weights):
    """``target[index] += weights`` (repeated indices summed)."""
    if len(index):
        add = np.bincount(index, weights=weights)
        target[:len(add)] += add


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
# For the CG solves of 3D SPH sets (70-odd neighbours per row at h = 1.3 dx): classical coarsening
# of such rows is slow and its coarse grids dense (operator complexity 1.55 at 48^3 with
# BOOMERAMG_DEFAULTS), so the setup dominated the solve (100^3, 2 ranks: setup 7.5 s, solve 3.0 s).
# Measured at 80^3 on 2 ranks, three rounds interleaved (KSP setup + solve, best; CG iterations):
# BOOMERAMG_DEFAULTS 6.75 s (5), the PMIS table 5.92 s (17), HMIS + ext+i (P_max 4) + one level of
# aggressive coarsening 4.63 s (14); then with two paths 3.80 s (12) against 4.63 s in the same
# rounds, a strong threshold of 0.5 5.2 s (12), P_max 3 4.9 s (15).  Operator complexity 1.02.
#  * HMIS coarsening (PMIS seeded by a first independent set: fewer iterations than PMIS here);
#  * extended+i interpolation truncated to 4 entries per row;
#  * aggressive coarsening on the finest level, two paths.
BOOMERAMG_3D_DEFAULTS = (
    BOOMERAMG_DEFAULTS[0],
    BOOMERAMG_DEFAULTS[1],
    {"pc_hypre_boomeramg_coarsen_type": "HMIS"},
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
    given = opts.getAll()          # not hasName: that would mark the options used (check_options)
    for group in groups:
        if any(prefix + k in given for k in group):
            continue                 # the user set this group: their choice stands
        for key, value in group.items():
            if value is not None:
                opts[prefix + key] = value
                _OURS.add(prefix + key)


def _push_case_options(prefix, solver_case):
    """Put the case's ``[solver.petsc]`` keys into the options database unless the command line
    gave them."""
    opts = PETSc.Options()
    given = opts.getAll()
    for key, value in solver_case.get("petsc", {}).items():
        if prefix + key not in given:
            opts[prefix + key] = value
            _OURS.add(prefix + key)


def _norm_bound(A):
    """``(sqrt(||A||_1 ||A||_inf), mean entries per row)``: ``|| |A| |x| ||_2`` is at most the first
    times ``||x||_2``.  ``(0, 0)`` for a matrix type without norms, unless
    :func:`create_hypre_matrix` summed them.  Collective."""
    given = A.getAttr(_NORM_BOUND)
    if given is not None:
        return given
    try:
        info = A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
        per_row = info["nz_used"] / max(A.getSize()[0], 1)
        inf = A.norm(PETSc.NormType.NORM_INFINITY)
        known, symmetric = A.isSymmetricKnown()
        # A symmetric matrix has ||A||_1 = ||A||_inf: one pass, and no column sums across ranks.
        one = inf if known and symmetric else A.norm(PETSc.NormType.NORM_1)
        return float(np.sqrt(one * inf)), per_row
    except PETSc.Error:
        return 0.0, 0.0


def true_residual_failure(true_rel, rtol, atol, b_norm, petsc_reason, rounding=0.0):
    """Why a solve PETSc calls converged is not, or None if its true residual meets the tolerance.

    The tolerance is the one the case asked for, ``max(rtol, atol / ||b||)`` relative to
    ``||b||``, plus ``rounding``: the relative accuracy to which ``b - A x`` itself can be
    computed (a tolerance near machine precision is met when the residual is zero to rounding).
    An ``atol`` that accepts the initial guess x = 0 (``atol >= ||b||``) solves nothing, so a true
    relative residual of 1 or more never counts as converged.
    """
    tol = (max(rtol, atol / b_norm) if b_norm > 0 else max(rtol, atol)) + rounding
    if true_rel <= tol and (true_rel < 1.0 or b_norm == 0):
        return None
    asked = (f"rtol {rtol:.0e}" + (f", atol {atol:.1e} (= {atol / b_norm:.1e} relative)" if atol > 1e-40 and b_norm > 0 else "")
             + (f", rounding {rounding:.0e}" if rounding > 1e-3 * rtol else ""))
    if true_rel <= tol:
        return (f"true relative residual {true_rel:.2e}: the tolerance ({asked}) accepts x = 0, nothing was "
                f"solved although PETSc reports {petsc_reason}")
    return (f"true relative residual {true_rel:.2e} > the tolerance asked for ({asked}) although PETSc "
            f"reports {petsc_reason}")


_NORM_NAMES = {int(v): k for k, v in vars(PETSc.KSP.NormType).items() if k.isupper() and isinstance(v, int)}
_SIDE_NAMES = {int(v): k for k, v in vars(PETSc.PC.Side).items() if k.isupper() and isinstance(v, int)}


def _norm_settings(ksp_type, side):
    """``(norm type, PC side)`` under which ``ksp_type`` stops on the true residual, or None.

    Found by setting up a 1x1 probe (PETSc refuses an unsupported pair at setup), so that it
    holds for every Krylov method of this PETSc: CG keeps its side, GMRES goes to right
    preconditioning, preonly has no residual to test (None).  Not collective.
    """
    key = (ksp_type, int(side))
    if key not in _NORM_CACHE:
        _NORM_CACHE[key] = None
        A = PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF)
        A.setValue(0, 0, 1.0)
        A.assemble()
        for try_side in dict.fromkeys((int(side), int(PETSc.PC.Side.RIGHT))):
            probe = PETSc.KSP().create(PETSc.COMM_SELF)
            try:
                probe.setType(ksp_type)
                probe.getPC().setType("none")
                probe.setOperators(A)
                probe.setPCSide(try_side)
                probe.setNormType(PETSc.KSP.NormType.UNPRECONDITIONED)
                probe.setUp()
                _NORM_CACHE[key] = (PETSc.KSP.NormType.UNPRECONDITIONED, try_side)
                break
            except PETSc.Error:
                continue
            finally:
                probe.destroy()
        A.destroy()
    return _NORM_CACHE[key]


_NORM_CACHE = {}


def _configured_ksp(comm, A, solver_case, symmetric, prefix, amg_defaults=None):
    """A KSP on ``A`` with the options of :func:`solve` (case, command line, defaults) applied.

    Collective on ``comm``.  Unless the options choose the norm or the PC side themselves, the
    Krylov method is made to test the true (unpreconditioned) residual where it can, so that
    ``rtol`` means what the case says: ``||b - A x|| <= rtol ||b||``.
    """
    _clear_ours(prefix)
    _push_case_options(prefix, solver_case)
    _push_defaults(prefix, (BOOMERAMG_DEFAULTS if symmetric else ()) if amg_defaults is None else amg_defaults)
    ksp = PETSc.KSP().create(comm)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp_type = solver_case.get("ksp_type", "auto")
    ksp.setType(("cg" if symmetric else "gmres") if ksp_type == "auto" else ksp_type)
    pc = ksp.getPC()
    pc.setType(solver_case.get("pc_type", "hypre"))
    if pc.getType() == "hypre":
        pc.setHYPREType("boomeramg")
    atol = solver_case.get("atol", 0.0) or PETSc.DEFAULT
    ksp.setTolerances(rtol=solver_case.get("rtol", 1e-8), atol=atol,
                      max_it=solver_case.get("max_it", 10000))
    ksp.setFromOptions()
    given = PETSc.Options().getAll()
    if prefix + "ksp_norm_type" not in given and prefix + "ksp_pc_side" not in given:
        setting = _norm_settings(ksp.getType(), ksp.getPCSide())
        if setting is not None:
            ksp.setPCSide(setting[1])
            ksp.setNormType(setting[0])
    return ksp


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
    ksp = _configured_ksp(comm, A, solver_case, symmetric, prefix, amg_defaults)
    pc = ksp.getPC()
    b_norm = b.norm()          # of the data as given (the projection below may remove most of it)
    if nullspace is not None:
        # Singular system: project the right-hand side on the range (the least-squares solution
        # for incompatible data; the caller reports the compatibility it measured).
        A.setNullSpace(nullspace)
        nullspace.remove(b)
    x = b.duplicate()
    a_norm = _norm_bound(A)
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
    # The true residual, measured whatever the Krylov method tested: a preconditioned residual
    # (left-preconditioned GMRES with a broken BoomerAMG), no residual at all (preonly, a fixed
    # number of Richardson steps) or a loose atol can all end "converged" with a wrong solution.
    res = b.duplicate()
    op.mult(x, res)
    res.aypx(-1.0, b)                        # b - A x
    true_rel = res.norm() / b_norm if b_norm > 0 else res.norm()
    res.destroy()
    rtol_used, atol_used = (float(t) for t in ksp.getTolerances()[:2])
    # What b - A x can be computed to in floating point (componentwise gamma (|b| + |A||x|)): a
    # true residual below it cannot be told from zero.
    rounding = (np.finfo(float).eps * (a_norm[1] + 2) * (b_norm + a_norm[0] * x.norm()) / b_norm
                if b_norm > 0 else 0.0)
    converged, failure = reason > 0, None
    if converged:
        failure = true_residual_failure(true_rel, rtol_used, atol_used, b_norm, reason_name(reason), rounding)
        converged = failure is None
    info = {
        "iterations": int(ksp.getIterationNumber()),
        "reason": reason,
        "reason_name": reason_name(reason) if failure is None else "DIVERGED_TRUE_RESIDUAL",
        "petsc_reason_name": reason_name(reason),
        "converged": converged,
        "true_residual_relative": float(true_rel),
        "true_residual_rounding": float(rounding),
        "residual_norm": float(ksp.getResidualNorm()),
        "ksp_type": ksp.getType(),
        "pc_type": ksp.getPC().getType(),
        "rtol": rtol_used,
        "norm_type": _NORM_NAMES.get(int(ksp.getNormType()), str(int(ksp.getNormType()))),
        "pc_side": _SIDE_NAMES.get(int(ksp.getPCSide()), str(int(ksp.getPCSide()))),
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
    del pc
    _collect_garbage(comm)
    return out, info


def _collect_garbage(comm):
    """Destroy the parallel PETSc objects whose Python wrappers were dropped.  Collective.

    petsc4py (3.18 on) defers the destruction of a parallel object until a collective cleanup:
    the PC wrapper of :func:`solve` outlives ``ksp.destroy()``, so without this the PC, and
    with it the operator and the whole AMG hierarchy, stayed alive until the process ended
    (measured: the memory of the solve never came back for the output stage, nor between the
    solves of a study).  Older petsc4py destroys at once and has no cleanup to call.
    """
    cleanup = getattr(PETSc, "garbage_cleanup", None)
    if cleanup is not None:
        cleanup(comm)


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


# --------------------------------------------------------------------------------------------
# Validation of the PETSc options before any work
# --------------------------------------------------------------------------------------------


def _libpetsc():
    """The PETSc library this process has loaded (ctypes), or None where it cannot be found."""
    import ctypes
    try:
        with open("/proc/self/maps", encoding="utf-8") as fh:
            paths = {line.split()[-1] for line in fh if "libpetsc" in line and "/" in line}
    except OSError:
        return None
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
            lib.PetscOptionsUsed.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.POINTER(ctypes.c_int)]
            return lib
        except (OSError, AttributeError):
            continue
    return None


def _used(lib, name):
    """PETSc's own record (``PetscOptionsUsed``) of whether option ``name`` was ever read."""
    import ctypes
    flag = ctypes.c_int(0)
    if lib.PetscOptionsUsed(None, name.encode(), ctypes.byref(flag)) != 0:
        return True                     # cannot tell: never refuse on a failed query
    return bool(flag.value)


@contextlib.contextmanager
def _quiet():
    """Send what PETSc prints (monitors, viewers of the probe solve) to /dev/null."""
    import ctypes
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        os.dup2(null, 2)
        yield
    finally:
        libc.fflush(None)
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in saved + [null]:
            os.close(fd)


def _probe(solver_case, symmetric, prefix, names=()):
    """Configure, set up and run a 1x1 solve with the options of a real one.

    Returns the options among ``names`` (database keys) that PETSc read; raises ``PETSc.Error``
    if it rejects one.  The case's options leave the database afterwards.
    """
    lib = _libpetsc()
    A = PETSc.Mat().createAIJ((1, 1), nnz=1, comm=PETSc.COMM_SELF)
    A.setValue(0, 0, 1.0)
    A.assemble()
    b = A.createVecLeft()
    b.set(1.0)
    x = b.duplicate()
    ksp = None
    try:
        ksp = _configured_ksp(PETSc.COMM_SELF, A, solver_case, symmetric, prefix)
        ksp.setUp()
        ksp.solve(b, x)
        return {n for n in names if lib is None or _used(lib, n)}
    finally:
        for obj in (ksp, x, b, A):
            if obj is not None:
                obj.destroy()
        _clear_ours(prefix)


def _petsc_message(exc):
    """The last line of a PETSc error: what is wrong (the others are the call stack)."""
    lines = [ln.split("] ", 1)[-1].strip() for ln in str(exc).splitlines() if ln.strip()]
    return lines[-1] if lines else str(exc)


def check_options(case, command_line=()):
    """Refuse (``CaseError``, exit 2) PETSc options that the case's solve would reject or never read.

    Not collective: every rank probes alone (``PETSC_COMM_SELF``) and finds the same.  The probe
    is a 1x1 solve configured exactly like the real one (:func:`_configured_ksp`), with CG and
    with GMRES when ``solver.ksp_type = "auto"`` (the matrix decides later), its output sent to
    /dev/null.  A rejected value is traced to its ``[solver.petsc]`` key by adding the keys one
    at a time.  An option of the solve's prefix (``sph_``, ``fd_``) in the case, or among
    ``command_line`` (the options given on the command line or in ``PETSC_OPTIONS``, written
    ``-name``), that no probe read is unknown: PETSc's own record of used options
    (``PetscOptionsUsed``) decides.  Options of other prefixes and global ones (``-log_view``)
    are left to PETSc.
    """
    from .errors import CaseError
    if case["task"] != "solve":
        return
    prefix = "fd_" if case["method"] == "fd" else "sph_"
    solver_case = case["solver"]
    table = solver_case.get("petsc", {})
    command_line = [k[1:] for k in command_line if k.startswith("-" + prefix)]
    names = set(command_line) | {prefix + k for k in table}
    variants = (True, False) if solver_case.get("ksp_type", "auto") == "auto" else (True,)
    used, failure = set(), None
    with _quiet():
        for symmetric in variants:
            try:
                used |= _probe(solver_case, symmetric, prefix, names)
                continue
            except PETSc.Error as exc:
                failure = ("-" + " -".join(command_line) if command_line else "solver", exc)
            for k in range(len(table) + 1):
                keys = list(table)[:k]
                try:
                    _probe({**solver_case, "petsc": {kk: table[kk] for kk in keys}}, symmetric, prefix)
                except PETSc.Error as exc:
                    failure = (f"solver.petsc.{keys[-1]}" if keys else failure[0], exc)
                    break
            break
    if failure:
        raise CaseError(f"{failure[0]}: PETSc rejects the options: {_petsc_message(failure[1])}")
    for key in table:
        if prefix + key not in used:
            raise CaseError(f"solver.petsc.{key}: unknown PETSc option (the solver never reads -{prefix}{key})")
    for key in command_line:
        if key not in used:
            raise CaseError(f"-{key}: unknown PETSc option (the solver never reads it)")
