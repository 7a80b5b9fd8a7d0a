"""The moment-system Laplacians (FPM / MSPH, CSPM, inverse kernel) inside the Poisson matrix.

Theory (sphpoisson/laplacians/moment_systems.py; docs/guide/theory.md §5.2, §5.3, §5.4): the
second-order FPM row is exact for every quadratic on any set; the CSPM second derivative keeps
only the diagonal moments, so it is exact for linear fields on a lattice only (zeroth-order
consistent); the inverse-kernel Laplacian is exact for span{1, x, |x|^2}.  Consistency is not
stability: measured here, FPM's solution converges on the lattice but its matrix is unstable
under disorder, and BoomerAMG breaks down on it - which the true-residual check must report.
"""

import numpy as np
import pytest
from mpi4py import MPI

from sph_helpers import collective_assert, gather_by_id, operator_errors, solve

SIN = ('problem.exact="sin(pi*x)*sin(pi*y)"', 'problem.source="-2*pi^2*sin(pi*x)*sin(pi*y)"')
ETA = ("particles.distribution=perturbed", "particles.eta=0.4999")
CHAOTIC = ("particles.distribution=chaotic", "sph.h_over_dx=2.0")
ops = operator_errors


@pytest.mark.parametrize("wall", ["none", "dummy"])
@pytest.mark.parametrize("particle_set", [(), ETA, CHAOTIC], ids=["uniform", "eta0.4999", "chaotic"])
def test_fpm_laplacian_is_exact_for_quadratics_on_any_set(particle_set, wall):
    e = ops("particles.n=[24,24]", f"boundary.method={wall}", *particle_set, 'operators.field="x*x - 3*x*y + 2*y*y + x"',
            'operators.apply=["laplacian_fpm"]')
    assert e["laplacian_fpm"]["linf"] < 1e-9, e


def test_fpm_laplacian_is_exact_for_quadratics_in_3d():
    e = ops("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[8,8,8]", *ETA, "boundary.method=none",
            'operators.field="x*x - 2*y*y + 3*z*z + x*y - y*z + z"', 'operators.apply=["laplacian_fpm"]')
    assert e["laplacian_fpm"]["linf"] < 1e-9, e


@pytest.mark.parametrize("particle_set", [ETA, CHAOTIC], ids=["eta0.4999", "chaotic"])
def test_inverse_kernel_laplacian_agrees_with_the_correction_operator(particle_set):
    """Two implementations of the same reconstruction (laplacians/moment_systems.py and operators/corrections.py), and its
    exactness: radial quadratics exactly, anisotropic ones not under disorder."""
    radial = ops("particles.n=[20,20]", *particle_set, 'operators.field="x*x + y*y - x"',
                 'operators.apply=["laplacian_inverse_kernel", "inverse_kernel_laplacian"]')
    assert radial["laplacian_inverse_kernel"]["linf"] < 1e-9, radial
    assert radial["inverse_kernel_laplacian"]["linf"] < 1e-9, radial
    aniso = ops("particles.n=[20,20]", *particle_set, 'operators.field="x*x - y*y + 3"',
                'operators.apply=["laplacian_inverse_kernel", "inverse_kernel_laplacian"]')
    a, b = aniso["laplacian_inverse_kernel"], aniso["inverse_kernel_laplacian"]
    assert a["l2"] > 1e-2 and abs(a["l2"] - b["l2"]) <= 1e-9 * a["l2"], aniso


def test_cspm_laplacian_is_exact_for_linear_fields_on_a_lattice_only():
    lattice = ops("particles.n=[20,20]", 'operators.field="2*x - y + 1"',
                  'operators.apply=["laplacian_cspm"]')
    assert lattice["laplacian_cspm"]["linf"] < 1e-9, lattice
    disorder = ops("particles.n=[20,20]", *ETA, 'operators.field="2*x - y + 1"',
                   'operators.apply=["laplacian_cspm"]')
    assert disorder["laplacian_cspm"]["l2"] > 1e-2, disorder


def errors(form, *overrides, ns=(16, 32, 64)):
    out = []
    for n in ns:
        _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", f"sph.laplacian={form}", "solver.rtol=1e-12", *SIN,
                     *overrides)
        assert s["ksp"]["converged"], s["ksp"]
        out.append(s["error"]["l2"])
    return np.array(out)


def orders(e):
    return np.log2(e[:-1] / e[1:])


def test_lattice_solutions_fpm_and_inverse_kernel_converge_cspm_stalls():
    # Measured: FPM 2.57e-2, 5.88e-3, 1.40e-3 (LU); inverse kernel 1.96e-2, 4.52e-3, 1.09e-3
    # (GMRES + BoomerAMG); CSPM 1.27e-2, 2.90e-2, 3.18e-2 (LU).
    assert np.all(orders(errors("fpm", "solver.pc_type=lu")) > 1.8)
    assert np.all(orders(errors("inverse_kernel")) > 1.8)
    cspm = errors("cspm", "solver.pc_type=lu")
    assert cspm[-1] > 1e-2 and orders(cspm)[-1] < 0.5, cspm


def test_a_broken_preconditioner_is_reported_not_hidden():
    """BoomerAMG on FPM's disordered matrix: PETSc reports CONVERGED_RTOL (or runs out of
    iterations) on the preconditioned residual while the solution is garbage; the true residual
    check marks the solve as not converged (exit status 3 from the CLI)."""
    _, s = solve(MPI.COMM_SELF, "particles.n=[32,32]", "sph.laplacian=fpm", "solver.pc_type=hypre", "solver.max_it=300", *SIN,
                 *ETA)
    assert not s["ksp"]["converged"], s["ksp"]
    assert s["ksp"]["true_residual_relative"] > 1e-4
    if s["ksp"]["petsc_reason_name"] == "CONVERGED_RTOL":
        assert s["ksp"]["reason_name"] == "DIVERGED_TRUE_RESIDUAL" and "true relative residual" in s["ksp"]["failure"]


def test_the_true_residual_of_a_good_solve_is_reported_and_small():
    _, s = solve(MPI.COMM_SELF, "particles.n=[32,32]", "sph.laplacian=fatehi_manzari", *SIN, *ETA)
    k = s["ksp"]
    assert k["converged"] and k["reason_name"] == k["petsc_reason_name"] == "CONVERGED_RTOL"
    assert k["true_residual_relative"] < k["rtol"] ** 0.5


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("overrides", [
    ("sph.laplacian=inverse_kernel", *ETA),
    ("sph.laplacian=fpm", "solver.pc_type=lu"),
    ("sph.laplacian=cspm", "solver.pc_type=lu", *CHAOTIC),
], ids=["inverse-kernel", "fpm-lu", "cspm-chaotic-lu"])
def test_moment_system_solutions_do_not_depend_on_the_rank_count(comm, overrides):
    fields, s = solve(comm, "particles.n=[20,18]", "solver.rtol=1e-12", *SIN, *overrides)
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        f1, _ = solve(MPI.COMM_SELF, "particles.n=[20,18]", "solver.rtol=1e-12", *SIN, *overrides)
        ref = gather_by_id(MPI.COMM_SELF, f1["arrays"]["global_id"], f1["arrays"]["u"])
        ok = np.array_equal(world[0], ref[0]) and np.max(np.abs(world[1] - ref[1])) <= 1e-8 * np.max(np.abs(ref[1]))
    collective_assert(comm, ok and s["ksp"]["converged"])


@pytest.mark.parametrize("form", ["fpm", "cspm", "inverse_kernel"])
def test_near_singular_rows_fall_back_and_are_counted(form):
    # A chaotic set at h = 0.8 dx leaves some particles with too few neighbours for the system.
    fields, s = solve(MPI.COMM_SELF, "particles.n=[24,24]", f"sph.laplacian={form}", "particles.distribution=chaotic",
                      "sph.h_over_dx=0.8", "solver.pc_type=lu", *SIN)
    assert s["laplacian"]["fallback_rows"] > 0
    assert int(np.sum(fields["arrays"]["laplacian_fallback"])) == s["laplacian"]["fallback_rows"]
    # A particle with no neighbour at all leaves an empty row: the matrix is singular whatever
    # the form, and a direct solve must say so rather than return inf as converged.
    assert s["ksp"]["converged"] == bool(np.isfinite(s["error"]["l2"])), s["ksp"]
