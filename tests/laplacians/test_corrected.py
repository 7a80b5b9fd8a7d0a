"""Corrected Laplacians: exactness theory guarantees, and second-order Poisson solutions
on disordered and random particles where MCG and MEA stall.

Theory (docs/guide/theory.md §5.1, §7.2): the Fatehi-Manzari operator
is exact for every quadratic on any particle set, boundary particles included, so its truncation
error is O(h) pointwise and the Poisson solution converges at second order; the renormalised MCG
is exact for |x - x_i|^2 only, which fixes the lattice floor but not the 1/h inconsistency under
disorder.
"""

import os

import numpy as np
import pytest
from mpi4py import MPI

from conftest import ROOT
from sph_helpers import collective_assert, gather_by_id, operator_errors, solve
from sphpoisson.case import load_case
from sphpoisson.pipeline import evaluate_operators
from sphpoisson.timing import StageTimer

CASES = os.path.join(ROOT, "cases")
SIN = ('problem.exact="sin(pi*x)*sin(pi*y)"', 'problem.source="-2*pi^2*sin(pi*x)*sin(pi*y)"')
MIXED = ('problem.exact="sin(pi*x)*cos(pi*y)"', 'problem.source="-2*pi^2*sin(pi*x)*cos(pi*y)"',
         'boundary.conditions.ymin={type="neumann"}', 'boundary.conditions.ymax={type="neumann"}')
SIN3 = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", 'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
        'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"')
MIXED3 = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", 'problem.exact="sin(pi*x)*cos(pi*y)*sin(pi*z)"',
          'problem.source="-3*pi^2*sin(pi*x)*cos(pi*y)*sin(pi*z)"',
          'boundary.conditions.ymin={type="neumann"}', 'boundary.conditions.ymax={type="neumann"}')
PERIODIC3 = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", 'boundary.periodic=["x","y","z"]',
             'problem.exact="sin(2*pi*x)*sin(2*pi*y)*sin(2*pi*z)"',
             'problem.source="-12*pi^2*sin(2*pi*x)*sin(2*pi*y)*sin(2*pi*z)"')      # singular: constants
ETA = ("particles.distribution=perturbed", "particles.eta=0.4999")
CHAOTIC = ("particles.distribution=chaotic", "sph.h_over_dx=2.0")


ops = operator_errors


@pytest.mark.parametrize("wall", ["none", "dummy"])
@pytest.mark.parametrize("particle_set", [(), ETA, CHAOTIC], ids=["uniform", "eta0.4999", "chaotic"])
def test_fatehi_manzari_exact_for_quadratics_on_any_set(particle_set, wall):
    e = ops("particles.n=[24,24]", f"boundary.method={wall}", *particle_set,
            'operators.apply=["laplacian_fatehi_manzari", "laplacian_mcg"]')
    assert e["laplacian_fatehi_manzari"]["linf"] < 1e-8, e
    if particle_set or wall == "none":
        assert e["laplacian_mcg"]["l2"] > 1e-2           # the uncorrected form is not


@pytest.mark.parametrize("dim", [1, 3])
def test_fatehi_manzari_exact_for_quadratics_in_1d_and_3d(dim):
    box = [[0.0, 1.0]] * dim
    n = [30] if dim == 1 else [8, 8, 8]
    field = "3*x*x - x + 2" if dim == 1 else "x*x - 2*y*y + 3*z*z + x*y - y*z + z"
    e = ops(f"domain.dim={dim}", f"domain.box={box}", f"particles.n={n}", f'operators.field="{field}"', *ETA,
            "boundary.method=none", 'operators.apply=["laplacian_fatehi_manzari"]')
    assert e["laplacian_fatehi_manzari"]["linf"] < 1e-8, e


def test_renormalized_is_exact_for_quadratics_on_a_lattice_only():
    lattice = ops("particles.n=[24,24]", 'operators.field="x*x + y*y"', 'operators.apply=["laplacian_renormalized"]')
    assert lattice["laplacian_renormalized"]["linf"] < 1e-10
    disorder = ops("particles.n=[24,24]", 'operators.field="x*x + y*y"', *ETA,
                   'operators.apply=["laplacian_renormalized"]')
    assert disorder["laplacian_renormalized"]["l2"] > 1e-2


def errors(ns, form, *overrides, dim=2):
    out = []
    for n in ns:
        _, s = solve(MPI.COMM_SELF, f"particles.n={[n] * dim}", f"sph.laplacian={form}", "solver.rtol=1e-12",
                     *overrides)
        assert s["ksp"]["converged"], s["ksp"]
        assert s["laplacian"]["fallback_rows"] == 0
        out.append(s["error"]["l2"])
    return np.array(out)


def slope(ns, e):
    return -np.polyfit(np.log(ns), np.log(e), 1)[0]


@pytest.mark.parametrize("problem", [("boundary.method=dummy", *SIN), ("boundary.method=ghost2", *MIXED),
                                     ("boundary.method=dummy", *MIXED)],
                         ids=["dirichlet", "mixed-neumann", "mixed-neumann-dummy"])
@pytest.mark.parametrize("particle_set", [ETA, CHAOTIC], ids=["eta0.4999-h1.3", "chaotic-h2"])
def test_fatehi_manzari_solution_converges_at_second_order_where_mcg_and_mea_stall(particle_set, problem):
    ns = [16, 32, 64]
    fm = errors(ns, "fatehi_manzari", *particle_set, *problem)
    assert slope(ns, fm) >= 1.8, f"Fatehi-Manzari order {slope(ns, fm):.2f}: {fm}"
    for form in ("mcg", "mea"):
        e = errors(ns, form, *particle_set, *problem)
        # Stalling, or on chaotic sets still falling slowly from O(1) errors (0.51, 0.29, 0.18
        # measured for MCG): far from second order and far above the corrected form.
        assert slope(ns, e) < 1.0 and e[-1] > 10 * fm[-1], f"{form} should stall: {e}"


@pytest.mark.parametrize("problem", [SIN3, ("boundary.method=ghost2", *MIXED3), ("boundary.method=dummy", *MIXED3)],
                         ids=["dirichlet", "mixed-neumann", "mixed-neumann-dummy"])
def test_fatehi_manzari_in_3d(problem):
    ns = [8, 16, 24]
    fm = errors(ns, "fatehi_manzari", *ETA, *problem, dim=3)
    assert slope(ns, fm) >= 1.8, f"order {slope(ns, fm):.2f}: {fm}"


def test_renormalized_removes_the_lattice_floor_but_not_the_disorder_error():
    ns = [16, 32, 64]
    lattice = errors(ns, "renormalized", *SIN)
    assert slope(ns, lattice) > 1.9, lattice        # MCG stalls at 1 % here (test_poisson)
    disorder = errors(ns, "renormalized", *ETA, *SIN)
    assert slope(ns, disorder) < 0.5 and disorder[-1] > 0.03, disorder


def test_near_singular_rows_fall_back_and_are_counted():
    # A chaotic set at h = dx leaves some particles with too few neighbours for the tensors.
    _, s = solve(MPI.COMM_SELF, "particles.n=[24,24]", "sph.laplacian=fatehi_manzari", *CHAOTIC[:1],
                 "sph.h_over_dx=0.8", "solver.max_it=2000")
    assert s["laplacian"]["fallback_rows"] > 0
    assert np.isfinite(s["error"]["l2"])


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("overrides", [
    ("sph.laplacian=fatehi_manzari", *ETA, *MIXED, "boundary.method=ghost2"),
    ("sph.laplacian=fatehi_manzari", *CHAOTIC, *SIN),
    ("sph.laplacian=renormalized", *ETA, *SIN),
], ids=["fm-eta-mixed", "fm-chaotic", "renormalized"])
def test_corrected_solutions_do_not_depend_on_the_rank_count(comm, overrides):
    fields, s = solve(comm, "particles.n=[28,24]", "solver.rtol=1e-12", *overrides)
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        f1, _ = solve(MPI.COMM_SELF, "particles.n=[28,24]", "solver.rtol=1e-12", *overrides)
        ref = gather_by_id(MPI.COMM_SELF, f1["arrays"]["global_id"], f1["arrays"]["u"])
        ok = np.array_equal(world[0], ref[0]) and np.max(np.abs(world[1] - ref[1])) <= 1e-8 * np.max(np.abs(ref[1]))
    collective_assert(comm, ok and s["ksp"]["converged"])


@pytest.mark.mpi
@pytest.mark.parametrize("overrides", [(*ETA, *SIN), (*ETA, *MIXED, "boundary.method=ghost2"), (*CHAOTIC, *SIN)],
                         ids=["eta-dirichlet", "eta-mixed", "chaotic"])
def test_a_preconditioner_from_the_filtered_matrix_solves_the_same_system(comm, overrides):
    """``solver.pc_drop``: BoomerAMG built from the Fatehi-Manzari matrix without its small
    entries (the default, "auto") solves the very system that the matrix's own BoomerAMG solves,
    on any rank count; the summary says what the preconditioner was built from."""
    base = ("particles.n=[40,36]", "sph.laplacian=fatehi_manzari", "solver.rtol=1e-12", *overrides)
    fields, s = solve(comm, *base)
    assert s["ksp"]["converged"] and s["ksp"]["pc_drop"] == 0.02
    assert 0 < s["ksp"]["pc_nnz"] < 0.8 * s["nnz"], (s["ksp"]["pc_nnz"], s["nnz"])
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        f0, s0 = solve(MPI.COMM_SELF, *base, "solver.pc_drop=0")
        ref = gather_by_id(MPI.COMM_SELF, f0["arrays"]["global_id"], f0["arrays"]["u"])
        ok = (s0["ksp"]["converged"] and s0["ksp"]["pc_drop"] == 0.0 and s0["ksp"]["pc_nnz"] == s0["nnz"]
              and np.array_equal(world[0], ref[0])
              and np.max(np.abs(world[1] - ref[1])) <= 1e-9 * np.max(np.abs(ref[1])))
    collective_assert(comm, ok, "the filtered preconditioner changed the solution")


@pytest.mark.mpi
@pytest.mark.parametrize("overrides", [SIN3, PERIODIC3, (*SIN3, *ETA), (*SIN3, "boundary.method=ghost2")],
                         ids=["dirichlet", "periodic", "eta", "ghost2-images"])
def test_3d_cg_with_a_filtered_preconditioner_and_the_upper_triangle_solves_the_same_system(comm, overrides):
    """3D MCG ("auto"): CG on the matrix kept as its upper triangle (U + U^T - D), BoomerAMG on the
    copy filtered by the symmetric test, gives the solution of the whole matrix with its own
    BoomerAMG, on any rank count (mirror images too, whose couplings the boundary rows add to both
    triangles); the summary says what the preconditioner was built from."""
    base = ("particles.n=[14,13,12]", "solver.rtol=1e-12", *overrides)
    fields, s = solve(comm, *base)
    assert s["boundary"]["symmetric"] and s["ksp"]["ksp_type"] == "cg" and s["ksp"]["converged"]
    assert s["ksp"]["pc_drop"] == 0.02 and 0 < s["ksp"]["pc_nnz"] < 0.5 * s["nnz"], (s["ksp"], s["nnz"])
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        f0, s0 = solve(MPI.COMM_SELF, *base, "solver.pc_drop=0")
        ref = gather_by_id(MPI.COMM_SELF, f0["arrays"]["global_id"], f0["arrays"]["u"])
        ok = (s0["ksp"]["converged"] and s0["ksp"]["pc_nnz"] == s0["nnz"] == s["nnz"]
              and np.array_equal(world[0], ref[0])
              and np.max(np.abs(world[1] - ref[1])) <= 1e-9 * np.max(np.abs(ref[1])))
    collective_assert(comm, ok, "the filtered preconditioner changed the solution")


def test_a_drop_tolerance_given_for_a_symmetric_2d_matrix_is_used():
    """A positive ``solver.pc_drop`` with CG in 2D (where "auto" keeps the matrix) builds BoomerAMG
    from the symmetric filtered copy and solves the same system."""
    base = ("particles.n=[24,20]", "solver.rtol=1e-12", *SIN)
    f0, s0 = solve(MPI.COMM_SELF, *base)
    f1, s1 = solve(MPI.COMM_SELF, *base, "solver.pc_drop=0.05")
    assert s0["ksp"]["pc_drop"] == 0.0 and s1["ksp"]["pc_drop"] == 0.05 and s1["ksp"]["ksp_type"] == "cg"
    assert s1["ksp"]["converged"] and s1["ksp"]["pc_nnz"] < s1["nnz"]
    u0, u1 = f0["arrays"]["u"], f1["arrays"]["u"]
    assert np.max(np.abs(u1 - u0)) <= 1e-9 * np.max(np.abs(u0))


def test_the_drop_tolerance_is_only_automatic_for_the_corrected_gmres_solves():
    _, s = solve(MPI.COMM_SELF, "particles.n=[20,20]", *ETA, *SIN)                     # MCG: symmetric
    assert s["ksp"]["pc_drop"] == 0.0 and s["ksp"]["pc_nnz"] == s["nnz"]
    _, s = solve(MPI.COMM_SELF, "particles.n=[20,20]", "sph.laplacian=fatehi_manzari", *ETA, *SIN,
                 "solver.pc_type=jacobi")                                               # not BoomerAMG
    assert s["ksp"]["pc_drop"] == 0.0 and s["ksp"]["converged"]
    _, s = solve(MPI.COMM_SELF, "particles.n=[20,20]", "sph.laplacian=fatehi_manzari", *ETA, *SIN,
                 "solver.pc_drop=0.1")                                                  # given: used
    assert s["ksp"]["pc_drop"] == 0.1 and s["ksp"]["pc_nnz"] < s["nnz"] and s["ksp"]["converged"]


@pytest.mark.parametrize("particle_set", [ETA, CHAOTIC], ids=["eta0.4999", "chaotic"])
def test_fpm_and_inverse_kernel_through_the_operators_task(particle_set):
    """FPM value and gradient reproduce linear fields on any set, walls (truncated) included, when
    run as ``task = "operators"`` (tests/operators/test_corrections.py checks the module itself)."""
    case = load_case(os.path.join(CASES, "operators_linear.toml"),
                     ["particles.n=[24,24]", "boundary.method=none", 'operators.field="2 - x + 3*y"', *particle_set,
                      'operators.apply=["fpm", "fpm_gradient", "inverse_kernel", "inverse_kernel_gradient", "cspm"]'])
    fields, s = evaluate_operators(MPI.COMM_SELF, case, StageTimer())
    e = s["operators"]
    for name in ("fpm", "fpm_gradient", "inverse_kernel", "inverse_kernel_gradient"):
        assert e[name]["linf"] < 1e-10, (name, e[name])
    assert e["cspm"]["l2"] > 1e-4          # Shepard is exact on constants only
    assert np.all(np.isfinite(fields["arrays"]["fpm_gradient"]))


def test_a_particle_with_two_neighbours_falls_back():
    """In 2D the quadratic-exactness system of a particle with two neighbours is singular, and
    its entries cancel to round-off (~1e-16): a scale-free condition test passes it, so the
    cancellation test must catch it (its tensors would otherwise be ~1e16)."""
    from sphpoisson.laplacians import fatehi_manzari
    from sphpoisson import kernels
    from sphpoisson.particles import INTERIOR, Particles
    h = 0.1
    x = np.array([[0.0, 0.0], [0.7 * h, 0.1 * h], [-0.2 * h, 0.9 * h]])
    held = Particles(x, np.full(3, 0.01), np.full(3, INTERIOR, np.int8), np.arange(3, dtype=np.int64))
    t = fatehi_manzari.fm_tensors(held, np.arange(3), kernels.get("cubic_spline", 2), h)
    assert t.fallback.all()
    assert all(np.all(q == 0.0) for q in t.q + t.c)


@pytest.mark.parametrize("d", [1, 2, 3])
def test_the_compiled_row_tensors_are_the_numpy_ones(d):
    """``compiled.fm_rows`` (the compiled engine's small solves) against ``row_tensors`` on the
    moments of random neighbourhoods of 1 to 40 neighbours: the same fallback rows (too few
    neighbours, cancelled systems) and the same coefficients to round-off."""
    from sphpoisson import compiled
    from sphpoisson.batched import SINGULAR_CONDITION
    from sphpoisson.laplacians import fatehi_manzari as fm
    rng = np.random.default_rng(d)
    m = 400
    counts = rng.integers(1, 41, size=m)
    rows = np.repeat(np.arange(m), counts)
    e = rng.standard_normal((len(rows), d))
    e /= np.linalg.norm(e, axis=1, keepdims=True)
    r = rng.uniform(0.1, 1.0, size=len(rows))
    kv = -rng.uniform(0.5, 2.0, size=len(rows))          # V_j dW (dW <= 0)
    moments = fm.Moments(m, d)
    moments.add(0, m, rows, kv, r, list(e.T))
    reference = fm.row_tensors(moments)
    total = np.ascontiguousarray(np.concatenate([moments.S, moments.U, moments.R]).T)
    n_quad = len(fm._monomials(d, 2))
    coef = np.full((m, n_quad + d), np.nan)
    bad = compiled.fm_rows(total, d, fm._monomials(d, 3), fm._monomials(d, 4), SINGULAR_CONDITION,
                           fm.CANCELLED, coef)
    assert np.array_equal(bad, reference.fallback)
    assert 0 < bad.sum() < m                              # both kinds of row are there
    want = np.column_stack(reference.q + reference.c)
    scale = np.abs(want).max(axis=1, keepdims=True) + 1e-300
    assert np.all(np.abs(coef - want) <= 1e-9 * scale)
