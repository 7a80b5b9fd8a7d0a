"""The cell-centred finite-difference reference solver (sphpoisson.fd).

Every test is collective and passes at any communicator size.
"""

import math

import numpy as np
import petsc4py

petsc4py.init([])

import pytest  # noqa: E402
from mpi4py import MPI  # noqa: E402

from sphpoisson.fd import assemble_fd, solve_fd  # noqa: E402
from sphpoisson.timing import StageTimer  # noqa: E402

SIN2 = ("sin(pi*x)*sin(pi*y)", "-2*pi^2*sin(pi*x)*sin(pi*y)")
SIN3 = ("sin(pi*x)*sin(pi*y)*sin(pi*z)", "-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)")


def make_case(dim, n, exact, source, box=None, rtol=1e-10, order=2, neumann=(), **solver):
    """A resolved-case dict with just the keys the FD solver reads (``neumann``: part names)."""
    return {
        "method": "fd",
        "fd": {"order": order},
        "boundary": {"periodic": [], "conditions": {p: {"type": "neumann", "value": None} for p in neumann}},
        "domain": {"dim": dim, "box": box or [[0.0, 1.0]] * dim},
        "particles": {"n": [n] * dim if isinstance(n, int) else list(n),
                      "distribution": "uniform"},
        "problem": {"exact": exact, "source": source},
        "solver": {"rtol": rtol, "atol": 0.0, "max_it": 10000, "ksp_type": "auto",
                   "pc_type": "hypre", "petsc": {}, **solver},
    }


def l2_errors(comm, dim, ns, exact, source, box=None, **kw):
    out = []
    for n in ns:
        res = solve_fd(comm, make_case(dim, n, exact, source, box, **kw))
        assert res["ksp"]["converged"]
        out.append(res["errors"]["l2"])
    return np.array(out)


def orders(errors, ns=None):
    if ns is None:
        return np.log2(errors[:-1] / errors[1:])
    ns = np.asarray(ns, dtype=float)
    return np.log(errors[:-1] / errors[1:]) / np.log(ns[1:] / ns[:-1])


# A manufactured solution that is no polynomial and no eigenfunction of the box, with the
# Neumann walls of the mixed problem.
MIXED2 = ("exp(x)*cos(2*y) + x*y", "-3*exp(x)*cos(2*y)")
MIXED3 = ("sin(pi*x)*sin(pi*y)*cos(z) + x*y*z", "-(2*pi^2 + 1)*sin(pi*x)*sin(pi*y)*cos(z)")
LEAST_ORDER = {2: 1.9, 4: 3.8, 6: 5.5}


@pytest.mark.mpi
@pytest.mark.parametrize("order", [2, 4, 6])
@pytest.mark.parametrize("neumann", [(), ("xmin", "ymax")], ids=["dirichlet", "mixed"])
@pytest.mark.parametrize("exact, source", [SIN2, MIXED2], ids=["sin", "exp"])
def test_compact_orders_2d(comm, order, neumann, exact, source):
    e = l2_errors(comm, 2, [16, 32, 64], exact, source, order=order, neumann=neumann, rtol=1e-13)
    p = orders(e)
    assert np.all(p >= LEAST_ORDER[order]), (e, p)


@pytest.mark.mpi
@pytest.mark.parametrize("order", [4, 6])
@pytest.mark.parametrize("neumann", [(), ("xmin", "zmax")], ids=["dirichlet", "mixed"])
def test_compact_orders_3d(comm, order, neumann):
    ns = [16, 24]
    e = l2_errors(comm, 3, ns, *MIXED3, order=order, neumann=neumann, rtol=1e-13)
    p = orders(e, ns)
    assert np.all(p >= LEAST_ORDER[order]), (e, p)


@pytest.mark.mpi
@pytest.mark.parametrize("order", [4, 6])
def test_compact_orders_1d(comm, order):
    e = l2_errors(comm, 1, [16, 32, 64], "exp(x) + cos(3*x)", "exp(x) - 9*cos(3*x)",
                  box=[[-1.0, 2.0]], order=order, neumann=("xmin",), rtol=1e-13)
    p = orders(e)
    assert np.all(p >= LEAST_ORDER[order]), (e, p)


# Polynomials each compact scheme must reproduce to round-off (its truncation error and its
# ghost polynomials vanish on them), and one degree beyond that it must not.
POLY5 = ("x^5 - 2*x^3*y^2 + y^4*x + x*y + 3", "16*x^3 - 12*x*y^2 + 12*y^2*x")
POLY6 = ("x^6 + x^3*y^3 - 3*x^2*y^4 + y^5 + x",
         "30*x^4 + 6*x*y^3 - 6*y^4 + 6*x^3*y - 36*x^2*y^2 + 20*y^3")


@pytest.mark.mpi
@pytest.mark.parametrize("order, poly", [(4, POLY5), (6, POLY6)])
@pytest.mark.parametrize("neumann", [(), ("xmin", "ymax")], ids=["dirichlet", "mixed"])
def test_compact_schemes_exact_on_polynomials(comm, order, poly, neumann):
    case = make_case(2, 14, *poly, box=[[-0.5, 1.0], [0.0, 1.5]], rtol=1e-14, order=order,
                     neumann=neumann)
    res = solve_fd(comm, case)
    assert res["ksp"]["converged"] and res["errors"]["linf"] < 1e-11, res["errors"]
    if order == 4:                        # the fourth-order scheme does not reproduce degree 6
        res = solve_fd(comm, {**case, "problem": dict(zip(("exact", "source"), POLY6))})
        assert res["errors"]["linf"] > 1e-8, res["errors"]


@pytest.mark.mpi
def test_compact_matrix_structure(comm):
    # 9 points per row inside (the 2D Mehrstellen stencil); GMRES preconditioned by AMG on the
    # second-order matrix.
    case = make_case(2, [20, 14], *MIXED2, order=4, neumann=("ymin",))
    A, b, meta = assemble_fd(comm, case)
    try:
        assert not meta["symmetric"] and meta["preconditioner"] is not None
        rs, re = A.getOwnershipRange()
        counts = [len(A.getRow(r)[0]) for r in range(rs, re)]
        inner = [c for c, g in zip(counts, meta["global_id"])
                 if 0 < g % 20 < 19 and 0 < g // 20 < 13]
        assert comm.allreduce(all(c == 9 for c in inner), op=MPI.LAND)
    finally:
        A.destroy()
        b.destroy()
        meta["preconditioner"].destroy()
    res = solve_fd(comm, case)
    assert res["ksp"]["ksp_type"] == "gmres" and res["ksp"]["converged"]


@pytest.mark.mpi
def test_second_order_2d(comm):
    e = l2_errors(comm, 2, [16, 32, 64, 128], *SIN2)
    p = orders(e)
    assert np.all((p >= 1.9) & (p <= 2.1)), (e, p)


@pytest.mark.mpi
def test_second_order_3d(comm):
    e = l2_errors(comm, 3, [8, 16, 32], *SIN3)
    p = orders(e)
    assert np.all((p >= 1.85) & (p <= 2.15)), (e, p)


@pytest.mark.mpi
def test_non_homogeneous_dirichlet_anisotropic_spacing(comm):
    # Non-zero wall data on every side, non-unit box, dx != dy.
    e = l2_errors(comm, 2, [[32, 16], [64, 32], [128, 64]], "exp(x)*sin(y)", "0",
                  box=[[0.0, 2.0], [-1.0, 1.0]])
    p = orders(e)
    assert np.all((p >= 1.9) & (p <= 2.1)), (e, p)


@pytest.mark.mpi
def test_second_order_1d(comm):
    e = l2_errors(comm, 1, [32, 64, 128, 256], "exp(x) + cos(3*x)", "exp(x) - 9*cos(3*x)",
                  box=[[-1.0, 2.0]])
    p = orders(e)
    assert np.all((p >= 1.9) & (p <= 2.1)), (e, p)


@pytest.mark.mpi
def test_result_layout(comm):
    case = make_case(2, [12, 7], *SIN2, box=[[0.0, 1.5], [-0.5, 0.5]])
    timer = StageTimer()
    res = solve_fd(comm, case, timer)
    assert list(timer.seconds) == ["grid", "assembly", "ksp_setup", "ksp_solve", "errors"]
    n_local = len(res["u"])
    assert res["points"].shape == (n_local, 2) and res["global_id"].dtype == np.int64
    assert res["n_unknowns"] == 84 == comm.allreduce(n_local)
    # 5 entries per row minus one per wall face adjacent to a cell: 5N - 2(nx + ny).
    assert res["nnz"] == 5 * 84 - 2 * (12 + 7)
    assert np.allclose(res["volume"], (1.5 / 12) * (1.0 / 7))
    # The point of each unknown is the cell centre of its natural index (x fastest).
    i, j = res["global_id"] % 12, res["global_id"] // 12
    assert np.allclose(res["points"], np.c_[(i + 0.5) * 1.5 / 12, -0.5 + (j + 0.5) / 7])
    ids = np.concatenate(comm.allgather(res["global_id"]))
    assert np.array_equal(np.sort(ids), np.arange(84))


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("dim, n, order", [(1, [40], 2), (2, [24, 17], 2), (3, [9, 7, 6], 2),
                                           (2, [24, 17], 4), (2, [20, 20], 6), (3, [14, 14, 14], 6)])
def test_rank_count_independent(comm, dim, n, order):
    exact, source = {1: ("exp(x)", "exp(x)"), 2: SIN2, 3: SIN3}[dim]
    case = make_case(dim, n, exact, source, rtol=1e-12, order=order,
                     neumann=("xmin",) if order > 2 else ())
    world = solve_fd(comm, case)
    gathered = comm.gather((world["global_id"], world["u"]), root=0)
    verdict = None
    if comm.rank == 0:
        alone = solve_fd(MPI.COMM_SELF, case)
        gid = np.concatenate([g for g, _ in gathered])
        u = np.empty(math.prod(n))
        u[gid] = np.concatenate([v for _, v in gathered])
        ref = np.empty_like(u)
        ref[alone["global_id"]] = alone["u"]
        verdict = float(np.max(np.abs(u - ref)) / np.max(np.abs(ref)))
    verdict = comm.bcast(verdict, root=0)
    assert verdict < 1e-10, verdict


@pytest.mark.mpi
@pytest.mark.parametrize("dim, n, box", [(2, [10, 13], [[0.0, 2.0], [-1.0, 1.0]]),
                                         (3, [5, 6, 4], None)])
def test_matrix_symmetric_and_diagonally_dominant(comm, dim, n, box):
    exact, source = (SIN2 if dim == 2 else SIN3)
    A, b, meta = assemble_fd(comm, make_case(dim, n, exact, source, box))
    try:
        assert A.isSymmetric(1e-12)                     # collective
        # Weakly diagonally dominant rows, strictly at the walls: an SPD M-matrix.
        rs, re = A.getOwnershipRange()
        ok = True
        for r in range(rs, re):
            cols, vals = A.getRow(r)
            d = vals[cols == r][0]
            ok &= d > 0 and np.all(vals[cols != r] < 0) and d >= -vals[cols != r].sum() - 1e-12
        assert comm.allreduce(ok, op=MPI.LAND)
        assert A.getSize() == (meta["n_unknowns"],) * 2
    finally:
        A.destroy()
        b.destroy()


@pytest.mark.mpi
def test_cg_boomeramg_iterations(comm, record_property):
    res = solve_fd(comm, make_case(2, 128, *SIN2, rtol=1e-8))
    info = res["ksp"]
    record_property("fd_2d_128_iterations", info["iterations"])
    assert info["reason"] > 0 and info["converged"]
    assert (info["ksp_type"], info["pc_type"], info["hypre_type"]) == ("cg", "hypre", "boomeramg")
    assert 0 < info["iterations"] < 30, info
    assert res["errors"]["l2"] < 1e-4


@pytest.mark.parametrize("datum, q, degree", [("dirichlet", 5, 5), ("neumann", 6, 6), (None, 6, 5)])
@pytest.mark.parametrize("at", [-0.5, -1.5, 0.0, -2.25])
def test_ghost_polynomial_reproduces_its_degree(datum, q, degree, at):
    from sphpoisson.wall_extrapolation import extrapolation_weights
    rng = np.random.default_rng(7)
    c = rng.normal(size=degree + 1)
    p = np.polynomial.Polynomial(c)
    cells, wall = extrapolation_weights(q, datum, at=at)
    data = {"dirichlet": p(0.0), "neumann": p.deriv()(0.0), None: 0.0}[datum]
    assert abs(cells @ p(np.arange(q) + 0.5) + wall * data - p(at)) < 1e-9 * np.abs(c).sum()
