"""From CSR rows to PETSc and through the solve: split-array matrices and the hypre operator."""

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

import sph_helpers  # noqa: F401  (initialises petsc4py)
from petsc4py import PETSc
from sph_helpers import collective_assert, discretise
from sphpoisson import assembly, solver


def _global_matrix(n, seed=5):
    """A random SPD matrix with a few long-range couplings (off-rank entries on any split)."""
    rng = np.random.default_rng(seed)
    B = sp.random(n, n, density=6.0 / n, random_state=rng, format="csr")
    B = B + B.T + sp.diags(np.full(n, 10.0))
    B.sort_indices()
    return B.tocsr()


def _my_rows(comm, B):
    n = B.shape[0]
    size, rank = comm.Get_size(), comm.Get_rank()
    lo, hi = n * rank // size, n * (rank + 1) // size
    return lo, hi, B[lo:hi]


@pytest.mark.mpi
@pytest.mark.parametrize("shuffle, consume", [(False, False), (True, False), (False, True)])
def test_create_matrix_equals_the_csr_rows(comm, shuffle, consume):
    """Also with ``consume``: the split into PETSc's blocks made in place in our arrays."""
    n = 97
    B = _global_matrix(n)
    lo, hi, mine = _my_rows(comm, B)
    indptr, indices, data = mine.indptr.copy(), mine.indices.astype(np.int32), mine.data.copy()
    if shuffle:           # any order within a row is accepted
        rng = np.random.default_rng(comm.Get_rank())
        for r in range(hi - lo):
            p = slice(indptr[r], indptr[r + 1])
            perm = rng.permutation(indptr[r + 1] - indptr[r])
            indices[p], data[p] = indices[p][perm], data[p][perm]
    A = solver.create_matrix(comm, hi - lo, n, indptr, indices, data, symmetric=True, consume=consume)
    assert A.getSize() == (n, n) and A.getOwnershipRange() == (lo, hi)
    if consume and comm.Get_size() > 1:           # our arrays hold the diagonal block now
        assert len(indices) == int(((mine.indices >= lo) & (mine.indices < hi)).sum())
    v = np.arange(1.0, n + 1.0)
    x, y = A.createVecs()
    x.setArray(v[lo:hi])
    A.mult(x, y)
    ok = np.allclose(y.getArray(), (B @ v)[lo:hi], rtol=1e-14, atol=0)
    assert comm.allreduce(ok, op=MPI.LAND)
    assert A.isSymmetric(1e-14)
    # Entry by entry, through PETSc's own row access.
    for r in range(lo, hi, 7):
        cols, vals = A.getRow(r)
        ref = B[r]
        assert np.array_equal(cols, ref.indices) and np.allclose(vals, ref.data, rtol=0, atol=0)
    for o in (A, x, y):
        o.destroy()


@pytest.mark.mpi
def test_rows_without_couplings_to_other_ranks(comm):
    n = 40
    B = sp.diags(np.arange(1.0, n + 1.0)).tocsr()
    lo, hi, mine = _my_rows(comm, B)
    A = solver.create_matrix(comm, hi - lo, n, mine.indptr, mine.indices, mine.data)
    d = A.getDiagonal()
    assert np.array_equal(d.getArray(), np.arange(lo + 1.0, hi + 1.0))
    d.destroy()
    A.destroy()


def _system(comm, *overrides):
    d = discretise(comm, "particles.n=[24,24]", *overrides)
    s, part = d.system, d.particles.part
    A = solver.create_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data, symmetric=s.symmetric)
    b = solver.vector(comm, s.rhs, part.n_global)
    return A, b, s, part


@pytest.mark.mpi
def test_hypre_solve_works_on_one_hypre_copy_and_consumes_the_matrix(comm):
    case = {"rtol": 1e-12, "atol": 0.0, "max_it": 500, "ksp_type": "auto", "pc_type": "hypre", "petsc": {}}
    A, b, s, part = _system(comm, "particles.distribution=perturbed", "particles.eta=0.3")
    # keep_matrix: A stays usable, as an AIJ matrix with its entries.
    u_keep, info = solver.solve(comm, A, b, case, symmetric=True, keep_matrix=True)
    assert info["converged"] and A.getType() in ("seqaij", "mpiaij")
    r = b.duplicate()
    x = b.duplicate()
    x.setArray(u_keep)
    A.mult(x, r)
    r.axpy(-1.0, b)
    assert r.norm() <= 1e-9 * b.norm()
    # Default: the solve runs on a MATHYPRE copy and destroys A (destroying it again is a no-op).
    u, info = solver.solve(comm, A, b, case, symmetric=True)
    assert info["converged"] and info["pc_type"] == "hypre" and info["ksp_type"] == "cg"
    assert A.handle == 0
    A.destroy()
    assert np.allclose(u, u_keep, rtol=0, atol=1e-10 * np.abs(u_keep).max())
    # Another preconditioner leaves A alone, and agrees.
    A, b2, _, _ = _system(comm, "particles.distribution=perturbed", "particles.eta=0.3")
    u_j, info = solver.solve(comm, A, b2, {**case, "pc_type": "jacobi"}, symmetric=True, prefix="jac_")
    assert info["pc_type"] == "jacobi" and A.handle != 0
    err = comm.allreduce(float(np.abs(u_j - u).max(initial=0.0)), op=MPI.MAX)
    scale = comm.allreduce(float(np.abs(u).max(initial=0.0)), op=MPI.MAX)
    collective_assert(comm, comm.Get_rank() != 0 or err <= 1e-8 * scale, f"jacobi vs hypre: {err}")
    for o in (A, b, b2, r, x):
        o.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("blocks, symmetric", [(1, True), (5, True), (1000, True), (5, False)])
def test_streamed_hypre_matrix_equals_the_aij_one_and_consumes_the_rows(comm, blocks, symmetric):
    n = 97
    B = _global_matrix(n)
    if not symmetric:                 # the norm bound then sums the columns too
        B = (B + 3.0 * sp.triu(B, 1)).tocsr()
        B.sort_indices()
    lo, hi, mine = _my_rows(comm, B)
    A = solver.create_matrix(comm, hi - lo, n, mine.indptr.copy(), mine.indices.copy(), mine.data.copy(),
                             symmetric=symmetric)
    indices, data = mine.indices.copy(), mine.data.copy()
    H = solver.create_hypre_matrix(comm, hi - lo, n, mine.indptr.copy(), indices, data, symmetric=symmetric,
                                   blocks=blocks)
    assert H.getType() == "hypre" and H.getOwnershipRange() == (lo, hi)
    assert len(indices) == 0 and len(data) == 0          # shrunk as their rows went in
    C = H.convert("aij", PETSc.Mat())
    for r in range(lo, hi):                               # entry by entry, bit for bit
        cols, vals = A.getRow(r)
        got_cols, got_vals = C.getRow(r)
        assert np.array_equal(cols, got_cols) and np.array_equal(vals, got_vals)
    # The norms of the rounding bound of solve, which MATHYPRE itself cannot give.
    ref, got = solver._norm_bound(A), solver._norm_bound(H)
    assert got[0] == pytest.approx(ref[0], rel=1e-12) and got[1] == pytest.approx(ref[1], rel=1e-12)
    for o in (A, H, C):
        o.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("consume", [False, True])
@pytest.mark.parametrize("symmetric", [True, False])
def test_create_matrix_sums_the_norms_of_the_rounding_bound(comm, symmetric, consume):
    """``norms=True``: ``sqrt(||A||_1 ||A||_inf)`` and the entries per row from our blocks, the
    columns of other ranks included, as PETSc's MatNorm gives them (and the dense sums)."""
    n = 97
    B = _global_matrix(n)
    if not symmetric:                 # column sums unlike the row sums
        B = (B + 3.0 * sp.triu(B, 1)).tocsr()
        B.sort_indices()
    lo, hi, mine = _my_rows(comm, B)
    rows = (mine.indptr.copy(), mine.indices.copy(), mine.data.copy())
    A = solver.create_matrix(comm, hi - lo, n, *rows, symmetric=symmetric, consume=consume, norms=True)
    ref = solver.create_matrix(comm, hi - lo, n, mine.indptr.copy(), mine.indices.copy(), mine.data.copy(),
                               symmetric=symmetric)
    bound, per_row = solver._norm_bound(A)
    petsc_bound, petsc_per_row = solver._norm_bound(ref)          # MatNorm
    dense = np.sqrt(abs(B).sum(axis=0).max() * abs(B).sum(axis=1).max())
    assert bound == pytest.approx(dense, rel=1e-13) and bound == pytest.approx(petsc_bound, rel=1e-13)
    assert per_row == pytest.approx(B.nnz / n) and per_row == pytest.approx(petsc_per_row)
    for o in (A, ref):
        o.destroy()


@pytest.mark.mpi
def test_streamed_hypre_matrix_solves_as_the_converted_aij_one(comm):
    case = {"rtol": 1e-10, "atol": 0.0, "max_it": 500, "ksp_type": "auto", "pc_type": "hypre", "petsc": {}}
    A, b, s, part = _system(comm, "particles.distribution=perturbed", "particles.eta=0.3")
    u_ref, info_ref = solver.solve(comm, A, b, case, symmetric=True)
    A.destroy()
    d = discretise(comm, "particles.n=[24,24]", "particles.distribution=perturbed", "particles.eta=0.3")
    s = d.system
    H = solver.create_hypre_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data, symmetric=True)
    u, info = solver.solve(comm, H, b, case, symmetric=True)
    assert info["iterations"] == info_ref["iterations"] and info["converged"]
    assert info["true_residual_rounding"] == pytest.approx(info_ref["true_residual_rounding"], rel=1e-9)
    assert np.allclose(u, u_ref, rtol=0, atol=1e-12 * np.abs(u_ref).max(initial=1.0))
    for o in (H, b):
        o.destroy()


@pytest.mark.mpi
def test_the_streamed_hypre_matrix_is_the_default_on_several_ranks(comm, monkeypatch):
    """The memory path is taken by default (several ranks, hypre), the AIJ matrix otherwise."""
    from sph_helpers import solve
    several = comm.Get_size() > 1
    assert solver.hypre_matrix_wanted(comm, {"pc_type": "hypre"}) == several
    assert not solver.hypre_matrix_wanted(comm, {"pc_type": "jacobi"})
    assert not solver.hypre_matrix_wanted(comm, {"pc_type": "hypre", "petsc": {"pc_type": "gamg"}})
    made = []
    for name in ("create_matrix", "create_hypre_matrix"):
        real = getattr(solver, name)
        monkeypatch.setattr(solver, name, lambda *a, _real=real, _name=name, **k: made.append(_name) or _real(*a, **k))
    _, out = solve(comm, "particles.n=[24,24]")
    assert out["ksp"]["converged"]
    assert made == ["create_hypre_matrix" if several else "create_matrix"]
    made.clear()
    _, out = solve(comm, "particles.n=[24,24]", 'solver.pc_type="jacobi"')
    assert out["ksp"]["converged"] and made == ["create_matrix"]


@pytest.mark.mpi
@pytest.mark.parametrize("pc_type", ["hypre", "jacobi"])
def test_a_solve_lets_go_of_the_matrix_and_its_preconditioner(comm, pc_type):
    """After solve only the caller holds the matrix: petsc4py's deferred destruction of the PC
    (which holds the operator and the AMG hierarchy) is collected, not left until exit."""
    case = {"rtol": 1e-8, "atol": 0.0, "max_it": 500, "ksp_type": "auto", "pc_type": pc_type, "petsc": {}}
    A, b, _, _ = _system(comm)
    _, info = solver.solve(comm, A, b, case, symmetric=True, prefix="gc_", keep_matrix=True)
    assert info["converged"]
    collective_assert(comm, A.refcount == 1, f"the matrix is still referenced {A.refcount - 1} more time(s)")
    for o in (A, b):
        o.destroy()


def test_split_rows_blocks():
    indptr = np.array([0, 3, 5, 6])
    indices = np.array([0, 4, 9, 5, 6, 2])
    data = np.arange(6.0)
    (di, dj, da), (oi, oj, oa) = solver.split_rows(4, 3, indptr, indices, data)
    assert list(di) == [0, 1, 3, 3] and list(dj) == [0, 1, 2] and list(da) == [1.0, 3.0, 4.0]
    assert list(oi) == [0, 2, 2, 3] and list(oj) == [0, 9, 2] and list(oa) == [0.0, 2.0, 5.0]
    assert dj.dtype == PETSc.IntType and oj.dtype == PETSc.IntType


@pytest.mark.mpi
def test_boomeramg_defaults_yield_to_given_options(comm):
    """Our BoomerAMG defaults fill in what nobody set; a group the user touches is theirs."""
    opts = PETSc.Options()
    case = {"rtol": 1e-10, "atol": 0.0, "max_it": 500, "ksp_type": "auto", "pc_type": "hypre", "petsc": {}}
    A, b, _, _ = _system(comm)
    u0, info = solver.solve(comm, A, b, case, symmetric=True, prefix="tdef_")
    assert info["converged"] and info["iterations"] <= 10
    assert opts.getString("tdef_pc_hypre_boomeramg_relax_type_down") == "SOR/Jacobi"
    assert opts.getString("tdef_pc_hypre_boomeramg_interp_type") == "direct"
    # The case (or the command line) sets the relaxation for all sweeps: our down/up go away,
    # the other groups stay.
    A, b2, _, _ = _system(comm)
    petsc = {"pc_hypre_boomeramg_relax_type_all": "symmetric-SOR/Jacobi"}
    u1, info = solver.solve(comm, A, b2, {**case, "petsc": petsc}, symmetric=True, prefix="tdef_")
    assert info["converged"]
    assert not opts.hasName("tdef_pc_hypre_boomeramg_relax_type_down")
    assert not opts.hasName("tdef_pc_hypre_boomeramg_relax_type_up")
    assert opts.getString("tdef_pc_hypre_boomeramg_coarsen_type") == "modifiedRuge-Stueben"
    scale = comm.allreduce(float(np.abs(u0).max(initial=0.0)), op=MPI.MAX)
    err = comm.allreduce(float(np.abs(u1 - u0).max(initial=0.0)), op=MPI.MAX)
    assert err <= 1e-7 * scale
    for key in list(opts.getAll()):
        if key.startswith("tdef_"):
            opts.delValue(key)
    solver._OURS.difference_update({k for k in solver._OURS if k.startswith("tdef_")})
    for o in (A, b, b2):
        o.destroy()


def test_count_outside_against_numpy():
    from sphpoisson.compiled import count_outside
    rng = np.random.default_rng(4)
    x = rng.integers(-50, 3_000_000, 2_500_000).astype(np.int32)      # more than one block of 2**20
    x[:3] = [np.iinfo(np.int32).min, np.iinfo(np.int32).max, 0]
    for lo, hi in ((100, 2_000_000), (0, 2**31), (-2**40, 7), (5, 5), (9, 3), (2**31, 2**32), (-2**40, -2**35),
                   (np.iinfo(np.int32).min, np.iinfo(np.int32).max)):
        assert count_outside(x, lo, hi) == int(np.count_nonzero((x < lo) | (x >= hi))), (lo, hi)


@pytest.mark.parametrize("index_type", [np.int32, np.int64], ids=["compiled", "numpy"])
def test_rows_sorted_check_against_brute_force(index_type):
    rng = np.random.default_rng(2)
    for _ in range(300):
        m, n = int(rng.integers(1, 30)), int(rng.integers(1, 40))
        A = sp.random(m, n, density=rng.random(), random_state=rng, format="csr")
        A.sort_indices()
        ip, ix = A.indptr, A.indices.astype(index_type)
        block = int(rng.integers(1, 8))
        assert assembly.rows_are_sorted(ip, ix, block=block)
        if A.nnz > 1:
            k = int(rng.integers(0, A.nnz - 1))
            ix[k], ix[k + 1] = ix[k + 1], ix[k]
            want = all(np.all(np.diff(ix[ip[r]:ip[r + 1]]) > 0) for r in range(m))
            assert assembly.rows_are_sorted(ip, ix, block=block) == want


def test_boomeramg_defaults_switch_with_the_solve_and_never_override_the_user():
    opts = PETSc.Options()
    solver._clear_ours("tspd_")
    solver._push_defaults("tspd_", solver.BOOMERAMG_DEFAULTS)
    assert opts.getString("tspd_pc_hypre_boomeramg_coarsen_type") == "modifiedRuge-Stueben"
    assert not opts.hasName("tspd_pc_hypre_boomeramg_agg_nl")
    solver._clear_ours("tspd_")                      # a corrected-form solve next: its own table only
    solver._push_defaults("tspd_", solver.BOOMERAMG_PMIS_DEFAULTS)
    assert opts.getString("tspd_pc_hypre_boomeramg_coarsen_type") == "PMIS"
    assert opts.getString("tspd_pc_hypre_boomeramg_agg_nl") == "1"
    assert opts.getString("tspd_pc_hypre_boomeramg_interp_type") == "ext+i"
    # A case's option wins over its group's defaults, and is gone again for the next case.
    solver._clear_ours("tspd_")
    solver._push_case_options("tspd_", {"petsc": {"pc_hypre_boomeramg_P_max": "2"}})
    solver._push_defaults("tspd_", solver.BOOMERAMG_PMIS_DEFAULTS)
    assert opts.getString("tspd_pc_hypre_boomeramg_P_max") == "2"
    assert not opts.hasName("tspd_pc_hypre_boomeramg_interp_type")
    solver._clear_ours("tspd_")
    solver._push_case_options("tspd_", {"petsc": {}})
    solver._push_defaults("tspd_", solver.BOOMERAMG_PMIS_DEFAULTS)
    assert opts.getString("tspd_pc_hypre_boomeramg_P_max") == "4"
    # The command line (in the database before any solve, not ours) is never touched.
    solver._clear_ours("tspd_")
    opts["tspd_pc_hypre_boomeramg_agg_nl"] = "0"
    solver._push_defaults("tspd_", solver.BOOMERAMG_PMIS_DEFAULTS)
    assert opts.getString("tspd_pc_hypre_boomeramg_agg_nl") == "0"
    solver._clear_ours("tspd_")
    assert opts.getString("tspd_pc_hypre_boomeramg_agg_nl") == "0"
    opts.delValue("tspd_pc_hypre_boomeramg_agg_nl")
    assert not any(k.startswith("tspd_") for k in opts.getAll())


@pytest.mark.parametrize("overrides,coarsening", [
    ((), "modifiedRuge-Stueben"),                                              # CG, lattice
    (("particles.distribution=perturbed", "particles.eta=0.3215"), "PMIS"),    # CG, disordered
    (("particles.distribution=chaotic", "sph.h_over_dx=2.0"), "PMIS"),
    (("sph.laplacian=fatehi_manzari",), "PMIS"),                               # GMRES, corrected form
    (("boundary.conditions.ymin={type=\"neumann\"}",), None),                  # GMRES, MCG: hypre's own
    (("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[8,8,8]",       # CG in 3D
      'problem.exact="x*y*z"', 'problem.source="0"'), "HMIS"),
], ids=["lattice", "perturbed", "chaotic", "corrected", "gmres-mcg", "3d"])
def test_the_boomeramg_defaults_each_solve_gets(overrides, coarsening):
    from sph_helpers import solve
    _, s = solve(MPI.COMM_SELF, "particles.n=[16,16]", *overrides)
    assert s["ksp"]["converged"]
    used = solver.options_used().get("sph_pc_hypre_boomeramg_coarsen_type")
    assert used == coarsening, (used, s["ksp"]["ksp_type"])


def _rows_with_offsets(seed=3, m=60, n_global=200, row0=70):
    """CSR rows ``[row0, row0 + m)`` of a random matrix with columns on other ranks, sorted rows,
    diagonals of either sign and one row without its diagonal."""
    rng = np.random.default_rng(seed)
    B = sp.random(m, n_global, density=0.08, random_state=rng, format="lil")
    for i in range(m):
        B[i, row0 + i] = rng.choice([-1.0, 1.0]) * (1.0 + rng.random())
    B[7, row0 + 7] = 0.0                      # no diagonal entry at all (kept whole)
    B = B.tocsr()
    B.eliminate_zeros()
    B.sort_indices()
    return B, row0


@pytest.mark.parametrize("tol", [0.0, 0.05, 0.3, 0.9])
def test_drop_small_entries_drops_exactly_the_small_ones_and_keeps_row_sums(tol):
    B, row0 = _rows_with_offsets()
    m = B.shape[0]
    out = {}
    for engine in ("compiled", "numpy"):
        ip, ix, dv = assembly.drop_small_entries(B.indptr.astype(np.int64), B.indices.astype(np.int32), B.data,
                                               row0, tol, engine=engine, block=16)
        out[engine] = sp.csr_matrix((dv, ix, ip), shape=B.shape)
        assert all(np.all(np.diff(ix[ip[i]:ip[i + 1]]) > 0) for i in range(m))      # rows stay sorted
    C, R = out["compiled"], out["numpy"]
    assert np.array_equal(C.indptr, R.indptr) and np.array_equal(C.indices, R.indices)
    np.testing.assert_allclose(C.data, R.data, rtol=1e-15, atol=0)
    np.testing.assert_allclose(np.asarray(C.sum(axis=1)).ravel(), np.asarray(B.sum(axis=1)).ravel(),
                               rtol=1e-13, atol=1e-13)
    for i in range(m):
        row = B.getrow(i)
        diag = B[i, row0 + i]
        kept = set(C.getrow(i).indices)
        for j, a in zip(row.indices, row.data):
            if j == row0 + i or diag == 0:
                assert j in kept
            else:
                assert (j in kept) == (abs(a) >= tol * abs(diag)), (i, j, a, diag)
            if j in kept and j != row0 + i:
                assert C[i, j] == a                                  # kept entries unchanged
    if tol == 0.0:
        assert C.nnz == B.nnz
    if tol == 0.9:
        assert C.nnz < B.nnz // 2


def _symmetric_rows(comm, n=120, seed=11):
    """This rank's rows of a random symmetric, diagonally dominant matrix (a graph Laplacian plus
    a diagonal shift, with entries spanning three decades) and the whole matrix."""
    rng = np.random.default_rng(seed)
    U = sp.random(n, n, density=10.0 / n, random_state=rng, format="csr")
    U.data = 10.0 ** rng.uniform(-3, 0, U.nnz)
    L = sp.triu(U, 1)
    L = L + L.T
    B = (sp.diags(np.asarray(abs(L).sum(axis=1)).ravel() + 0.5) - L).tocsr()
    B.sort_indices()
    lo, hi, mine = _my_rows(comm, B)
    return B, lo, hi, mine


@pytest.mark.mpi
@pytest.mark.parametrize("tol", [0.0, 0.02, 0.2])
def test_the_symmetric_drop_keeps_a_symmetric_matrix_symmetric(comm, tol):
    """With :func:`solver.column_scales` the drop test is ``|a_ij| < tol sqrt(|a_ii| |a_jj|)``: the
    filtered copy of a symmetric matrix is symmetric on any split (the other ranks' diagonals
    come through the scatter), both engines agree, and every row sum is kept."""
    B, lo, hi, mine = _symmetric_rows(comm)
    n = B.shape[0]
    diag = B.diagonal()
    rows = (mine.indptr.astype(np.int64), mine.indices.astype(np.int32), mine.data)
    diagonal = assembly.row_diagonal(*rows, lo)
    np.testing.assert_array_equal(assembly.row_diagonal(*rows, lo, engine="numpy", block=5), diagonal)
    scales = solver.column_scales(comm, hi - lo, n, mine.indices.astype(np.int32), diagonal)
    np.testing.assert_array_equal(scales[0], np.abs(diag[lo:hi]))
    np.testing.assert_array_equal(scales[2], np.abs(diag[scales[1]]))
    out = {}
    for engine in ("compiled", "numpy"):
        ip, ix, dv = assembly.drop_small_entries(mine.indptr.astype(np.int64), mine.indices.astype(np.int32),
                                               mine.data, lo, tol, engine=engine, block=7, scales=scales)
        out[engine] = sp.csr_matrix((dv, ix, ip), shape=(hi - lo, n))
    C, R = out["compiled"], out["numpy"]
    assert np.array_equal(C.indptr, R.indptr) and np.array_equal(C.indices, R.indices)
    np.testing.assert_allclose(C.data, R.data, rtol=1e-15, atol=0)
    whole = sp.vstack(comm.allgather(C)).tocsr()
    assert abs(whole - whole.T).max() == 0.0                        # symmetric, bit for bit
    np.testing.assert_allclose(np.asarray(whole.sum(axis=1)).ravel(), np.asarray(B.sum(axis=1)).ravel(),
                               rtol=1e-13, atol=1e-13)
    off = sp.triu(B, 1).tocoo()
    small = np.abs(off.data) < tol * np.sqrt(diag[off.row] * diag[off.col])
    kept = np.asarray(whole[off.row, off.col]).ravel() != 0
    assert np.array_equal(kept, ~small)
    if tol == 0.2:
        assert 0 < small.sum() < len(small)


@pytest.mark.mpi
def test_the_upper_triangle_matrix_is_the_symmetric_matrix_and_consumes_the_rows(comm):
    """:func:`solver.create_upper_matrix` (the upper triangle, cut and split in place) multiplies like
    the whole matrix, has its diagonal, carries its norm bound, and keeps the rows it is given
    without a copy; the in-place and the copying cuts give the same rows."""
    B, lo, hi, mine = _symmetric_rows(comm, seed=4)
    n = B.shape[0]
    ref = [assembly.upper_triangle(mine.indptr.copy(), mine.indices.astype(np.int64), mine.data.copy(), lo)]
    indptr, indices, data = mine.indptr.astype(np.int64), mine.indices.astype(np.int32), mine.data.copy()
    got = assembly.upper_triangle(indptr.copy(), indices.copy(), data.copy(), lo)
    for a, b in zip(ref[0], got):
        np.testing.assert_array_equal(a, b)
    up = sp.csr_matrix((got[2], got[1], got[0]), shape=(hi - lo, n))
    assert np.array_equal(up.toarray(), sp.triu(B, 0).tocsr()[lo:hi].toarray())
    A = solver.create_upper_matrix(comm, hi - lo, n, indptr, indices, data)
    # No copy: our arrays now hold the diagonal block of the triangle, which the matrix keeps.
    block = sp.triu(B, 0).tocsr()[lo:hi, lo:hi].nnz if comm.Get_size() > 1 else up.nnz
    assert len(indices) == len(data) == block
    assert A.getType() == "python" and A.isSymmetricKnown() == (True, True)
    x = np.random.default_rng(comm.Get_rank()).random(hi - lo)
    xv, yv = solver.vector(comm, x, n), solver.vector(comm, np.zeros(hi - lo), n)
    A.mult(xv, yv)
    whole_x = np.concatenate(comm.allgather(x))
    np.testing.assert_allclose(yv.getArray(), (B @ whole_x)[lo:hi], rtol=1e-13, atol=1e-13)
    A.getDiagonal(yv)
    np.testing.assert_array_equal(yv.getArray(), B.diagonal()[lo:hi])
    copied = solver.create_upper_matrix(comm, hi - lo, n, mine.indptr, mine.indices.astype(np.int64),
                                        mine.data)                      # the copying path
    xv.set(1.0)
    copied.mult(xv, yv)
    np.testing.assert_allclose(yv.getArray(), np.asarray(B[lo:hi].sum(axis=1)).ravel(), rtol=1e-13, atol=1e-13)
    copied.destroy()
    bound, per_row = solver._norm_bound(A)
    assert per_row == pytest.approx(B.nnz / n)
    assert bound == pytest.approx(abs(B).sum(axis=1).max(), rel=1e-14)
    for obj in (A, xv, yv):
        obj.destroy()


@pytest.mark.mpi
@pytest.mark.parametrize("engine", ["compiled", "numpy"])
@pytest.mark.parametrize("tol", [0.0, 0.02, 0.2])
def test_the_filtered_copy_from_the_upper_triangle_is_the_one_from_the_whole_rows(comm, tol, engine):
    """:func:`solver.filtered_from_upper`: the symmetric copy made from this rank's rows of the upper
    triangle (dropped entries lumped into both diagonals, kept ones mirrored across ranks) has the
    entries of the copy made from the whole rows, and its values to round-off."""
    B, lo, hi, mine = _symmetric_rows(comm, seed=8)
    n = B.shape[0]
    whole_rows = (mine.indptr.astype(np.int64), mine.indices.astype(np.int32), mine.data)
    ref = assembly.drop_small_entries(*whole_rows, lo, tol, scales=solver.column_scales(
        comm, hi - lo, n, whole_rows[1], assembly.row_diagonal(*whole_rows, lo)))
    up = assembly.upper_triangle(whole_rows[0].copy(), whole_rows[1].copy(), whole_rows[2].copy(), lo)
    scales = solver.column_scales(comm, hi - lo, n, up[1], assembly.row_diagonal(*up, lo, engine=engine))
    got = solver.filtered_from_upper(comm, hi - lo, n, *up, tol, scales, engine=engine)
    R = sp.csr_matrix((ref[2], ref[1], ref[0]), shape=(hi - lo, n))
    G = sp.csr_matrix((got[2], got[1], got[0]), shape=(hi - lo, n))
    same = np.array_equal(R.indptr, G.indptr) and np.array_equal(R.indices, G.indices)
    close = same and np.allclose(G.data, R.data, rtol=1e-13, atol=1e-14)
    collective_assert(comm, same and close, "the copies differ")
    if tol == 0.2:
        assert comm.allreduce(G.nnz) < B.nnz
