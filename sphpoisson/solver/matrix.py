"""PETSc's matrices and vectors of a solve, from this rank's rows in CSR form.

:func:`create_matrix` makes an MPIAIJ matrix that keeps our arrays; :func:`create_hypre_matrix`
streams the rows into a MATHYPRE matrix, one copy of the matrix at a time (the memory peak of a
3D run on several ranks); :func:`~sphpoisson.solver.options.hypre_matrix_wanted` says which of
the two a solve gets.
:func:`create_upper_matrix` keeps a symmetric matrix as its upper triangle, on our arrays (the
operator of a solve whose preconditioner has a matrix of its own, from
:func:`~sphpoisson.assembly.small_entries.drop_small_entries`).
"""

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc

from ..assembly.csr import rows_are_sorted, sorted_copy, upper_triangle
from ..assembly.small_entries import drop_small_entries
from ..resources import release_freed_memory
from .library import _libpetsc
from .lifetimes import Owned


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


def column_scales(comm, n_local, n_global, indices, diagonal):
    """The ``scales`` of :func:`drop_small_entries`: ``(diagonal, off_cols, off_diagonal)``, the
    other ranks' columns that this rank's rows reach (sorted) and their rows' ``|a_jj|``.

    Collective (a PETSc scatter of the diagonal).  Rank r owns the global numbers from the
    exclusive prefix sum of ``n_local``.
    """
    row0 = comm.exscan(n_local) or 0
    indices = np.asarray(indices)
    parts = []
    for lo in range(0, len(indices), 1 << 22):        # blocks: no mask as long as the matrix
        cols = indices[lo:lo + (1 << 22)]
        parts.append(np.unique(cols[(cols < row0) | (cols >= row0 + n_local)]))
    off_cols = np.unique(np.concatenate(parts)).astype(np.int32) if parts else np.zeros(0, dtype=np.int32)
    del parts
    with Owned() as own:
        d = own(PETSc.Vec().createMPI((n_local, n_global), comm=comm))
        d.setArray(np.ascontiguousarray(diagonal, dtype=PETSc.ScalarType))
        got = own(PETSc.Vec().createSeq(len(off_cols), comm=PETSc.COMM_SELF))
        where = own(PETSc.IS().createGeneral(off_cols.astype(PETSc.IntType), comm=PETSc.COMM_SELF))
        scatter = own(PETSc.Scatter().create(d, where, got, None))
        scatter.scatter(d, got, addv=PETSc.InsertMode.INSERT_VALUES)
        off_diagonal = got.getArray().copy()
    return np.asarray(diagonal), off_cols, off_diagonal


def filtered_from_upper(comm, n_local, n_global, indptr, indices, data, tol, scales, engine="compiled"):
    """The whole rows of :func:`drop_small_entries`' symmetric copy (``scales`` given) of a
    symmetric matrix, from this rank's rows of its upper triangle.

    Collective.  Each upper entry is tested once, by the rank of its row; a dropped ``a_ij`` goes
    into both ``a_ii`` and ``a_jj`` (the latter through a PETSc vector where row ``j`` is another
    rank's), and a kept one into both rows (the mirrored entries of another rank's rows through
    one all-to-all).  Returns ``(indptr int64, indices int32, data)``, the rows sorted: the same
    entries as the copy made from the whole rows, the lumped diagonals equal to round-off.
    """
    import scipy.sparse as sp
    it = PETSc.IntType
    row0 = comm.exscan(n_local) or 0
    off_cols = scales[1]
    col_lump, off_lump = np.zeros(n_local), np.zeros(len(off_cols))
    kp, kj, kv = drop_small_entries(indptr, indices, data, row0, tol, engine=engine, scales=scales,
                                    lumps=(col_lump, off_lump))
    # The dropped entries of other ranks' rows in this rank's columns.
    with Owned() as own:
        lumps = own(PETSc.Vec().createMPI((n_local, n_global), comm=comm))
        lumps.set(0.0)
        if len(off_cols):
            lumps.setValues(off_cols.astype(it), off_lump, addv=PETSc.InsertMode.ADD_VALUES)
        lumps.assemblyBegin()
        lumps.assemblyEnd()
        col_lump += lumps.getArray()
    first = kp[:-1][np.diff(kp) > 0]
    own = np.flatnonzero(np.diff(kp) > 0)
    on_diag = kj[first] == row0 + own
    kv[first[on_diag]] += col_lump[own[on_diag]]
    del first, own, on_diag, col_lump
    received = _mirror_to_other_ranks(comm, row0, n_local, kp, kj, kv)
    if engine == "compiled" and kj.dtype == np.int32:
        from ..compiled import mirror_upper
        return mirror_upper(kp, kj, kv, row0, received)
    # The reference: the mirrored entries of this rank's rows through scipy.
    rows = np.repeat(np.arange(n_local, dtype=np.int64), np.diff(kp))
    mine = (kj != rows + row0) & (kj < row0 + n_local)
    mirrored = sp.csr_matrix((kv[mine], (kj[mine] - row0, rows[mine] + row0)), shape=(n_local, n_global))
    other = sp.csr_matrix((received[2], received[1], received[0]), shape=(n_local, n_global))
    whole = sp.csr_matrix((kv, kj, kp), shape=(n_local, n_global)) + mirrored + other
    whole.sort_indices()
    return whole.indptr.astype(np.int64), whole.indices.astype(np.int32, copy=False), whole.data


def _mirror_to_other_ranks(comm, row0, n_local, kp, kj, kv):
    """The mirrored entries ``(j, i, a_ij)`` of this rank's upper rows ``i`` whose column ``j`` is
    another rank's row, sent to that rank (one all-to-all); returns what this rank receives, a
    CSR ``(ptr int64, cols int32, vals)`` of its rows, sorted.  Collective."""
    starts = np.asarray(comm.allgather(row0), dtype=np.int64)
    away = np.flatnonzero(kj >= row0 + n_local)
    cols = np.asarray(kj[away], dtype=np.int64)
    rows = np.searchsorted(kp, away, side="right") - 1
    owner = np.searchsorted(starts, cols, side="right") - 1
    order = np.argsort(owner, kind="stable")
    counts = np.bincount(owner, minlength=comm.Get_size())
    send = (cols[order].astype(np.int32), (rows + row0)[order].astype(np.int32), np.asarray(kv)[away][order])
    del rows, away, cols, owner, order
    got = comm.alltoall(counts.tolist())
    recv = [np.empty(sum(got), dtype=t) for t in (np.int32, np.int32, np.float64)]
    for out, buf, mpi in zip(recv, send, (MPI.INT32_T, MPI.INT32_T, MPI.DOUBLE)):
        comm.Alltoallv([np.ascontiguousarray(buf), (counts, None), mpi], [out, (got, None), mpi])
    r = recv[0].astype(np.int64) - row0
    order = np.lexsort((recv[1], r))
    ptr = np.zeros(n_local + 1, dtype=np.int64)
    np.cumsum(np.bincount(r, minlength=n_local), out=ptr[1:])
    return ptr, recv[1][order], recv[2][order]


def create_upper_matrix(comm, n_local, n_global, indptr, indices, data):
    """Return the symmetric matrix of this rank's owned rows of a symmetric matrix, kept as its
    upper triangle ``U``: a PETSc "python" matrix that multiplies with ``U + U^T - D`` (``D`` the
    diagonal), consuming ``indptr``, ``indices`` and ``data``.

    Collective.  Half the memory of the whole matrix, for an operator that the Krylov method only
    multiplies with while its preconditioner is built from another matrix (``solver.pc_drop``).
    The arguments are those of :func:`create_hypre_matrix`: the whole rows or their upper
    triangle (the lower entries are dropped, so the rows of a symmetric matrix give the matrix
    itself).

    No copy of the triangle: the rows are cut to it in place (:func:`upper_triangle`), then split
    in place into PETSc's diagonal block (kept in ``indices``/``data``, with local columns) and
    the few entries beyond it (:func:`sphpoisson.compiled.split_block`), and ``U`` is an AIJ
    matrix on those arrays (``MatCreateMPIAIJWithSplitArrays``; on one rank
    ``MatCreateSeqAIJWithArrays``), so the caller must not use them again.  PETSc's own symmetric
    format (SBAIJ) would copy them into arrays it zeroes on allocation, all its pages at once:
    a second half matrix at the memory peak.  This needs int32 columns and float64 values that
    own their memory; otherwise the triangle is split into new arrays (:func:`create_matrix`).
    """
    if not rows_are_sorted(indptr, indices):
        indptr, indices, data = sorted_copy(indptr, indices, data)
    row0 = comm.exscan(n_local) or 0
    indptr, indices, data = upper_triangle(indptr, indices, data, row0)      # a no-op pass on upper rows
    release_freed_memory()
    # The rounding bound of solve: ||A||_1 = ||A||_inf for a symmetric matrix, and the entries per
    # row of the whole matrix (each strict upper entry twice).
    norm_inf = _symmetric_norm_inf(comm, row0, n_local, n_global, indptr, indices, data)
    nnz = 2 * comm.allreduce(int(indptr[-1])) - n_global
    with Owned() as own:          # on an error, the triangle and its diagonal go
        U = own(create_matrix(comm, n_local, n_global, indptr, indices, data, consume=True))
        del indptr, indices, data
        diagonal = own(U.createVecLeft())
        U.getDiagonal(diagonal)
        context = _UpperTriangleOperator(own.release(U), own.release(diagonal))      # the matrix owns them
        A = PETSc.Mat().createPython(((n_local, n_global), (n_local, n_global)), context, comm=comm)
    A.setUp()
    A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    A.setAttr(_NORM_BOUND, (norm_inf, nnz / max(n_global, 1)))
    return A


def _symmetric_norm_inf(comm, row0, n_local, n_global, indptr, indices, data, block=1 << 14):
    """``max_i sum_j |a_ij|`` of the symmetric matrix whose upper triangle these rows are: each
    row's own sum plus its column's in the strict upper triangle (the other ranks' columns
    through a PETSc vector).  By blocks of ``block`` rows.  Collective."""
    indptr = np.asarray(indptr, dtype=np.int64)
    row_abs, col_abs = np.zeros(n_local), np.zeros(n_local)
    away_cols, away_vals = [np.zeros(0, dtype=np.int64)], [np.zeros(0)]
    for lo in range(0, n_local, block):
        hi = min(lo + block, n_local)
        p0, p1 = int(indptr[lo]), int(indptr[hi])
        row = np.repeat(np.arange(lo, hi), np.diff(indptr[lo:hi + 1]))
        cols, vals = np.asarray(indices[p0:p1], dtype=np.int64), np.abs(data[p0:p1])
        _add_bins(row_abs, row, vals)
        strict = cols != row + row0
        local = strict & (cols < row0 + n_local)
        _add_bins(col_abs, cols[local] - row0, vals[local])
        away = strict & ~local
        away_cols.append(cols[away])
        away_vals.append(vals[away])
    away_cols, away_vals = np.concatenate(away_cols), np.concatenate(away_vals)
    with Owned() as own:
        sums = own(PETSc.Vec().createMPI((n_local, n_global), comm=comm))
        sums.set(0.0)
        if len(away_cols):
            sums.setValues(away_cols.astype(PETSc.IntType), away_vals, addv=PETSc.InsertMode.ADD_VALUES)
        sums.assemblyBegin()
        sums.assemblyEnd()
        col_abs += sums.getArray()
    norm = float(np.max(row_abs + col_abs, initial=0.0))
    return comm.allreduce(norm, op=MPI.MAX)


class _UpperTriangleOperator:
    """The context of :func:`create_upper_matrix`'s matrix: ``y = U x + U^T x - D x``."""

    def __init__(self, upper, diagonal):
        self.upper, self.diagonal, self.work = upper, diagonal, None

    def mult(self, mat, x, y):
        self.upper.mult(x, y)
        self.upper.multTransposeAdd(x, y, y)
        if self.work is None:
            self.work = x.duplicate()
        self.work.pointwiseMult(self.diagonal, x)
        y.axpy(-1.0, self.work)

    def multTranspose(self, mat, x, y):
        self.mult(mat, x, y)

    def getDiagonal(self, mat, d):
        self.diagonal.copy(d)

    def destroy(self, mat):
        for obj in (self.upper, self.diagonal, self.work):
            if obj is not None:
                obj.destroy()
        self.upper = self.diagonal = self.work = None


def create_matrix(comm, n_local, n_global, indptr, indices, data, symmetric=False, consume=False, norms=False):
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

    ``consume``: the caller gives ``indptr``, ``indices`` and ``data`` up.  On several ranks the
    split into PETSc's blocks is then made in place (:func:`sphpoisson.compiled.split_block`: the
    diagonal block stays in ``indices``/``data`` with local columns, only the entries beyond it
    are copied out) where the columns are int32 and the values float64 arrays that own their
    memory, instead of into a second copy of the rows (:func:`split_rows`).

    ``norms``: sum ``||A||_1`` and ``||A||_inf`` from PETSc's blocks (:func:`_block_norms`) for
    the rounding bound of :func:`~sphpoisson.solver.ksp.solve` (PETSc's own ``NORM_1`` of an
    MPIAIJ matrix reduces a vector of every global column over the ranks).
    """
    it = PETSc.IntType
    if not rows_are_sorted(indptr, indices):
        indptr, indices, data = sorted_copy(indptr, indices, data)
    size = ((n_local, n_global), (n_local, n_global))
    in_place = (consume and comm.Get_size() > 1 and np.dtype(it) == np.int32 and isinstance(indices, np.ndarray)
                and isinstance(data, np.ndarray) and indices.dtype == np.int32 and data.dtype == np.float64
                and all(a.flags.owndata and a.flags.c_contiguous and a.flags.writeable for a in (indices, data)))
    if in_place:
        from ..compiled import count_outside, split_block
        row0 = comm.exscan(n_local) or 0
        indptr = np.array(indptr, dtype=np.int64)
        n_off = count_outside(indices, row0, row0 + n_local)
        inside, off = split_block(indptr, indices, data, row0, n_local, n_off)
        try:
            indices.resize(inside, refcheck=False)
            data.resize(inside, refcheck=False)
        except ValueError:        # pragma: no cover - a view of the arrays exists
            pass
        release_freed_memory()
        csr = ((indptr.astype(it), indices, data), (off[0].astype(it), off[1], off[2]))
    elif comm.Get_size() == 1:
        csr = (np.ascontiguousarray(indptr, dtype=it), np.ascontiguousarray(indices, dtype=it),
               np.ascontiguousarray(data, dtype=PETSc.ScalarType))
    else:
        row0 = comm.exscan(n_local) or 0
        csr = split_rows(row0, n_local, indptr, indices, data)
    del indptr, indices, data
    # Before the matrix is made: PETSc renumbers the off-diagonal block's columns in our arrays.
    bound = _block_norms(comm, n_local, n_global, *(csr if comm.Get_size() > 1 else (csr, None)),
                         symmetric=symmetric) if norms else None
    A = PETSc.Mat().createAIJWithArrays(size, csr, comm=comm)
    if bound is not None:
        A.setAttr(_NORM_BOUND, bound)
    del csr
    A.assemble()
    if symmetric:
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
    return A


def _block_norms(comm, n_local, n_global, diagonal, off, symmetric=False):
    """What :func:`_norm_bound` gives of the matrix of PETSc's blocks ``diagonal`` (row pointers,
    local columns, values) and ``off`` (global columns; None on one rank): ``||A||_inf`` from the
    row sums, ``||A||_1`` from the column sums, those of other ranks' columns added through a
    vector (equal to the first where ``symmetric``).  Collective."""
    def by_row(ptr, mag):
        return np.bincount(np.repeat(np.arange(n_local), np.diff(ptr)), weights=mag, minlength=n_local)

    row_sums, col_sums = np.zeros(n_local), np.zeros(n_local)
    if np.asarray(diagonal[1]).dtype == np.int32:
        from ..compiled import abs_sums
        abs_sums(*diagonal, row_sums, col_sums)
    else:                                                 # 64-bit PETSc indices: numpy
        mag = np.abs(diagonal[2])
        row_sums += by_row(diagonal[0], mag)
        col_sums += np.bincount(diagonal[1], weights=mag, minlength=n_local)
    nnz = len(diagonal[1])
    col_abs = None if symmetric else PETSc.Vec().createMPI((n_local, n_global), comm=comm)
    if col_abs is not None:
        col_abs.set(0.0)
    if off is not None and len(off[1]):
        mag = np.abs(off[2])
        row_sums += by_row(off[0], mag)
        if col_abs is not None:
            col_abs.setValues(np.asarray(off[1]).astype(PETSc.IntType), mag, addv=PETSc.InsertMode.ADD_VALUES)
        nnz += len(off[1])
    return _norm_figures(comm, n_global, float(row_sums.max(initial=0.0)), nnz, col_abs, col_sums)


def _norm_figures(comm, n_global, row_max, nnz, col_abs=None, own_cols=None):
    """``(sqrt(||A||_1 ||A||_inf), mean entries per row)`` (:func:`_norm_bound`) from what each
    rank summed over its rows: its largest absolute row sum ``row_max``, its entries ``nnz`` and,
    unless the matrix is symmetric (``col_abs`` None: the two norms agree), its absolute column
    sums, ``own_cols`` for its own columns and the other ranks' added into the vector ``col_abs``
    (assembled and destroyed here).  Collective."""
    norm_inf = comm.allreduce(row_max, op=MPI.MAX)
    norm_1 = norm_inf
    if col_abs is not None:
        with Owned() as own:
            own(col_abs)
            col_abs.assemblyBegin()
            col_abs.assemblyEnd()
            with col_abs as values:
                values += own_cols
            norm_1 = col_abs.max()[1] if n_global else 0.0
    nnz = comm.allreduce(nnz)
    return float(np.sqrt(norm_1 * norm_inf)), nnz / max(n_global, 1)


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


def create_hypre_matrix(comm, n_local, n_global, indptr, indices, data, symmetric=False, blocks=16, norms=True):
    """Return an assembled MATHYPRE matrix from this rank's owned rows, consuming ``indices`` and ``data``.

    Collective.  The arguments are those of :func:`create_matrix` (global columns, no
    duplicates), but the rows go to hypre without an AIJ matrix in between: hypre's arrays are
    preallocated with the exact diagonal/off-diagonal counts of every row (with
    ``MAT_SORTED_FULL``, so hypre writes the rows straight into its CSR, no auxiliary copy),
    then filled with ``blocks`` blocks of rows from the last to the first, and after each block
    ``indices`` and ``data`` are shrunk in place (``ndarray.resize``, a ``realloc`` that returns
    the tail's pages) to the rows still to go.  At any moment the rank holds one copy of the
    matrix and one block, where :func:`create_matrix` followed by :func:`~sphpoisson.solver.ksp.solve`'s conversion
    holds two.  ``indices``/``data`` must be arrays that own their memory and have no other
    views (what :mod:`sphpoisson.assembly` returns); otherwise they are left whole, and freed
    with the caller's last reference.  After each block the freed pages go back to the OS
    (:func:`sphpoisson.resources.release_freed_memory`): arrays served from inside the heap would
    keep them resident.  :func:`~sphpoisson.solver.ksp.solve` hands the result to hypre as it is.
    ``norms``: sum ``||A||_1`` and ``||A||_inf`` on the way (the rounding bound of the solve's true
    residual); a matrix that only builds the preconditioner needs neither.
    """
    it = PETSc.IntType
    if not rows_are_sorted(indptr, indices):
        indptr, indices, data = sorted_copy(indptr, indices, data)
    indptr = np.asarray(indptr)
    row0 = comm.exscan(n_local) or 0
    block = max(-(-n_local // max(blocks, 1)), 1)
    # One C pass where the columns are int32 (the assembly's rows): diagonal-block counts and the
    # largest absolute row sum; numpy by blocks otherwise.
    row_max = None
    if np.dtype(it) == np.int32 and np.asarray(indices).dtype == np.int32:
        from ..compiled import row_stats
        dnnz, row_max = row_stats(indptr, indices, data, row0, n_local)
    else:
        dnnz = _diagonal_counts(row0, n_local, indptr, indices, block)
    onnz = (np.diff(indptr) - dnnz).astype(it)
    with Owned() as own:          # on an error, the matrix and the vector go
        A = own(PETSc.Mat().create(comm=comm))
        A.setSizes(((n_local, n_global), (n_local, n_global)))
        A.setType("hypre")
        # Set before the preallocation: it decides whether hypre keeps an auxiliary copy.
        A.setOption(PETSc.Mat.Option.SORTED_FULL, True)
        A.setOption(PETSc.Mat.Option.NO_OFF_PROC_ENTRIES, True)
        if _hypre_preallocation()(A.handle, 0, dnnz.ctypes.data, 0, onnz.ctypes.data) != 0:
            raise RuntimeError("MatHYPRESetPreallocation failed")
        del dnnz, onnz
        shrink = all(isinstance(a, np.ndarray) and a.flags.owndata and a.flags.c_contiguous for a in (indices, data))
        # ||A||_1 and ||A||_inf for the rounding bound of solve (MATHYPRE has no MatNorm), summed
        # as the blocks go: |a| by row, and by column unless the matrix is symmetric (then the two
        # norms agree); the columns of other ranks through a vector.
        col_abs = own(None if symmetric or not norms else PETSc.Vec().createMPI((n_local, n_global), comm=comm))
        own_cols = None
        if col_abs is not None:
            col_abs.set(0.0)
            own_cols = np.zeros(n_local)
        sum_rows = row_max is None and norms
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
        if norms:
            A.setAttr(_NORM_BOUND, _norm_figures(comm, n_global, row_max, int(indptr[-1]), own.release(col_abs),
                                                 own_cols))
        if symmetric:
            A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        return own.release(A)


_NORM_BOUND = "sph_norm_bound"     # the attribute that carries _norm_bound's figures


def _add_bins(target, index, weights):
    """``target[index] += weights`` (repeated indices summed)."""
    if len(index):
        add = np.bincount(index, weights=weights)
        target[:len(add)] += add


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


def vector(comm, values, n_global):
    """A distributed PETSc vector holding this rank's ``values``.  Collective."""
    v = PETSc.Vec().createMPI((len(values), n_global), comm=comm)
    v.setArray(np.ascontiguousarray(values, dtype=PETSc.ScalarType))
    return v


def constant_nullspace(comm):
    """The null space of the constants (pure Neumann, fully periodic).  Collective."""
    return PETSc.NullSpace().create(constant=True, comm=comm)
