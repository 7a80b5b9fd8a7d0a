"""The SPH Poisson solve against theory, and its independence of the rank count.

Theory used (docs/guide/theory.md §7): on a uniform
lattice a pair-weight Laplacian reproduces ``kappa * lap(u)`` with the lattice constant
``kappa = sum_j w_ij r_ij^2 / (2 d)`` (1 in the continuum).  With dummy particles carrying the exact
solution, refining at fixed h/dx therefore converges to ``u / kappa`` for the eigenfunction
``sin(pi x) sin(pi y)``: the error stalls at the floor ``|1/kappa - 1|`` plus an O(h^2) smoothing
term.  MCG has a large lattice constant error (~1 %); MEA's regulariser nearly cancels it, so its
error first falls at second order and then stalls at a much lower floor.
"""

import numpy as np
import pytest
from mpi4py import MPI

from sph_helpers import discretise, same_solution_on_any_ranks, solve
from sphpoisson import kernels, laplacians


def lattice_kappa(form, h_over_dx=1.3, kernel="cubic_spline"):
    """``sum_j w_ij r_ij^2 / (2 d)`` for an interior particle of the unit 2D lattice."""
    k = kernels.get(kernel, 2)
    a = np.arange(-6, 7)
    off = np.array([(p, q) for p in a for q in a if (p, q) != (0, 0)], dtype=float)
    r = np.hypot(off[:, 0], off[:, 1])
    w = laplacians.weights(form, k, r, h_over_dx, 1.0, {"regularization": 0.01})
    return float(np.sum(w * r**2) / 4.0)


def errors(comm, form, ns):
    return np.array([solve(comm, f"particles.n=[{n},{n}]", f"sph.laplacian={form}",
                           "solver.rtol=1e-12")[1]["error"]["l2"] for n in ns])


@pytest.mark.mpi
def test_mcg_stalls_at_the_lattice_floor(comm):
    floor = abs(1.0 / lattice_kappa("mcg") - 1.0)
    assert 0.005 < floor < 0.02            # cubic spline, h = 1.3 dx: about 1 %
    e = errors(comm, "mcg", [32, 64, 128])
    order = np.log2(e[1] / e[2])
    assert abs(order) < 0.1, f"MCG should stall, observed order {order:.2f}, errors {e}"
    assert abs(e[2] / floor - 1.0) < 0.02, f"floor {floor:.4e} predicted, {e[2]:.4e} measured"


@pytest.mark.mpi
def test_mea_converges_at_second_order_to_its_floor(comm):
    floor = abs(1.0 / lattice_kappa("mea") - 1.0)
    assert floor < 5e-4
    e = errors(comm, "mea", [32, 64, 128])
    excess = e - floor
    orders = np.log2(excess[:-1] / excess[1:])
    assert np.all((orders > 1.8) & (orders < 2.2)), f"orders of (error - floor): {orders}, errors {e}"
    assert e[-1] > floor


def _signed_error(n, kernel, form):
    """``sum (u - ue) ue / sum ue^2``: for an eigenfunction the discrete solution is ``u / kappa_h``,
    so this is ``1/kappa_h - 1`` with its sign (the L2 norm would fold a sign change)."""
    f, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", f"sph.kernel={kernel}", f"sph.laplacian={form}",
                 "solver.rtol=1e-12")
    assert s["ksp"]["converged"] and s["ksp"]["ksp_type"] == "cg"
    a = f["arrays"]
    m = a["kind"] == 0
    return np.sum((a["u"][m] - a["u_exact"][m]) * a["u_exact"][m]) / np.sum(a["u_exact"][m] ** 2)


@pytest.mark.parametrize("form", ["mcg", "mea"])
@pytest.mark.parametrize("kernel", kernels.names())
def test_every_kernel_stalls_at_its_lattice_floor(kernel, form):
    """At fixed h/dx the error is ``1/kappa - 1`` (the kernel's lattice constant) plus O(h^2):
    Richardson extrapolation of n = 64, 128 must land on the floor theory predicts."""
    floor = 1.0 / lattice_kappa(form, kernel=kernel) - 1.0
    e64, e128 = _signed_error(64, kernel, form), _signed_error(128, kernel, form)
    extrapolated = (4.0 * e128 - e64) / 3.0
    assert abs(extrapolated / floor - 1.0) < 0.03, \
        f"{kernel}/{form}: floor {floor:+.4e} predicted, {extrapolated:+.4e} extrapolated ({e64:+.3e}, {e128:+.3e})"


@pytest.mark.mpi
def test_second_derivative_laplacian_is_solved_with_gmres(comm):
    # lap W changes sign inside the support: the matrix is not SPD, so "auto" must not pick CG.
    s = _local_vs_serial(comm, "particles.n=[24,24]", "sph.laplacian=second_derivative")
    assert s["ksp"]["ksp_type"] == "gmres" and s["ksp"]["converged"]


@pytest.mark.mpi
@pytest.mark.parametrize("form", ["mcg", "mea"])
def test_linear_field_is_exact_on_a_lattice(comm, form):
    # Interior and dummy particles form one full lattice: sum_j w_ij (x_j - x_i) = 0 by symmetry.
    _, s = solve(comm, "particles.n=[24,24]", f"sph.laplacian={form}", 'problem.exact="1 + x + 2*y"',
                 'problem.source="0"', "solver.rtol=1e-13")
    assert s["error"]["linf"] < 1e-9


@pytest.mark.mpi
def test_linear_field_is_not_exact_under_disorder(comm):
    # The failure theory predicts (C^1_1 != 0 on a perturbed set) must show, not be hidden.
    _, s = solve(comm, "particles.n=[24,24]", "particles.distribution=perturbed", "particles.eta=0.3215",
                 'problem.exact="1 + x + 2*y"', 'problem.source="0"', "solver.rtol=1e-12")
    assert s["error"]["linf"] > 1e-4


@pytest.mark.mpi
@pytest.mark.parametrize("form", ["mcg", "mea"])
@pytest.mark.parametrize("dist", ["uniform", "perturbed", "chaotic"])
def test_matrix_symmetric_positive_definite(comm, form, dist):
    from sphpoisson import solver
    eta = ["particles.eta=0.4999"] if dist == "perturbed" else []
    d = discretise(comm, "particles.n=[20,20]", f"particles.distribution={dist}", f"sph.laplacian={form}", *eta)
    s, part = d.system, d.particles.part
    A = solver.create_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data)
    assert A.isSymmetric(1e-12)
    diag = A.getDiagonal()
    assert diag.min()[1] > 0
    # -V L has zero row sums except for the couplings to the known boundary values.
    ones = A.createVecRight()
    ones.set(1.0)
    y = A.createVecLeft()
    A.mult(ones, y)
    assert y.min()[1] > -1e-12 * diag.max()[1]
    for v in (diag, ones, y, A):
        v.destroy()


_local_vs_serial = same_solution_on_any_ranks



@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("overrides", [
    ("particles.n=[40,40]",),
    ("particles.n=[40,32]", "particles.distribution=perturbed", "particles.eta=0.4999", "sph.laplacian=mea"),
    ("particles.n=[30,30]", "particles.distribution=chaotic", "sph.h_over_dx=2.0"),
    ("domain.dim=1", "domain.box=[[0,2]]", "particles.n=[200]", 'problem.exact="sin(x)"',
     'problem.source="-sin(x)"'),
    ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[10,10,10]",
     'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"', 'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"'),
], ids=["uniform2d", "perturbed2d-mea", "chaotic2d", "uniform1d", "uniform3d"])
def test_same_solution_on_any_number_of_ranks(comm, overrides):
    s = _local_vs_serial(comm, *overrides)
    assert s["ksp"]["converged"]


@pytest.mark.mpi
@pytest.mark.parametrize("form, extra", [("mcg", ()), ("fatehi_manzari", ('particles.distribution="perturbed"',
                                                                         "particles.eta=0.4999"))])
def test_rtol_holds_for_the_true_residual(comm, form, extra):
    # CG and GMRES + BoomerAMG stop on the unpreconditioned residual: rtol is what the case asked
    # (left-preconditioned GMRES stopped at a true residual near 1e-6 for rtol 1e-8 on this set).
    _, s = solve(comm, "particles.n=[48,48]", f'sph.laplacian="{form}"', *extra)
    ksp = s["ksp"]
    assert ksp["converged"] and ksp["norm_type"] == "UNPRECONDITIONED", ksp
    assert ksp["true_residual_relative"] <= ksp["rtol"], ksp
