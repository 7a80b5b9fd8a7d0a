"""Results that cannot be trusted say so, and the automatic solver choice converges where
BoomerAMG cannot (sphpoisson/pipeline/trust.py, sphpoisson/solver/options.py choose_pc).

The sets are those where the moment-system forms lose the sign of the operator: FPM on a 16^2
lattice perturbed by eta = 0.4999 (seed 7; L2 error 2.2 with a direct solve) and CSPM on a chaotic
32^2 set (L2 4.2), against MCG and Fatehi-Manzari on the same particles.
"""

import numpy as np
import pytest
from mpi4py import MPI

import sphpoisson
from sphpoisson.errors import CaseError
from sphpoisson.solver.grid import _process_grid_exists
from sph_helpers import collective_assert

SIN = "sin(pi*x)*sin(pi*y)"
WALLS = ("xmin", "xmax", "ymin", "ymax")
FPM_SET = {"n": [16, 16], "distribution": "perturbed", "eta": 0.4999, "seed": 7}
CSPM_SET = {"n": [32, 32], "distribution": "chaotic", "seed": 1}


def _case(form, particles, exact=True, solver=None, boundary=None, **extra):
    problem = {"source": f"-2*pi^2*{SIN}"}
    if exact:
        problem["exact"] = SIN
    bc = boundary or {"conditions": {w: {"type": "dirichlet", "value": SIN} for w in WALLS}}
    return {"domain": {"dim": 2, "box": [[0, 1], [0, 1]]}, "particles": particles, "sph": {"laplacian": form},
            "boundary": bc, "problem": problem, "solver": solver or {}, "diagnostics": {"consistency": False}, **extra}


def _unstable(summary):
    return [w for w in summary["warnings"] if "non-positive or tiny diagonal" in w]


@pytest.mark.mpi
@pytest.mark.parametrize("form,particles", [("fpm", FPM_SET), ("cspm", CSPM_SET)], ids=["fpm", "cspm"])
def test_an_unstable_matrix_warns_without_an_exact_solution(comm, form, particles):
    s = sphpoisson.run(_case(form, particles, exact=False, solver={"pc_type": "lu"}), comm=comm).summary
    st = s["stability"]
    collective_assert(comm, s["ksp"]["converged"] and s["error"] is None and len(_unstable(s)) == 1
                      and st["diagonal"]["nonpositive"] > 0.05 * st["rows"], f"{st} {s['warnings']}")


@pytest.mark.mpi
@pytest.mark.parametrize("form", ["mcg", "fatehi_manzari"])
@pytest.mark.parametrize("particles", [FPM_SET, CSPM_SET], ids=["fpm-set", "cspm-set"])
def test_stable_forms_on_the_same_sets_do_not_warn(comm, form, particles):
    s = sphpoisson.run(_case(form, particles, exact=False), comm=comm).summary
    collective_assert(comm, s["ksp"]["converged"] and s["warnings"] == [], s["warnings"])


@pytest.mark.mpi
def test_a_relative_error_above_one_half_warns(comm):
    """With the exact solution, FPM's result on its unstable set is far off (2.2) and says so."""
    s = sphpoisson.run(_case("fpm", FPM_SET, solver={"pc_type": "lu"}), comm=comm).summary
    errors = [w for w in s["warnings"] if "relative L2 error" in w]
    collective_assert(comm, s["error"]["l2"] > 0.5 and len(errors) == 1, s["warnings"])


@pytest.mark.mpi
@pytest.mark.parametrize("seed", [1, 7])
def test_the_default_solver_converges_on_fpm(comm, seed):
    """GMRES(30) + BoomerAMG ran 10,000 iterations without converging on these sets; the
    automatic choice sees the rows whose diagonal is weak and solves directly."""
    s = sphpoisson.run(_case("fpm", {"n": [16, 16], "distribution": "perturbed", "eta": 0.3, "seed": seed}),
                       comm=comm).summary
    k = s["ksp"]
    collective_assert(comm, k["converged"] and k["iterations"] <= 500 and k["pc_type"] == "lu"
                      and "direct solve" in k["choice"] and s["stability"]["dominance"]["worst"] < 0.1, k)


@pytest.mark.mpi
@pytest.mark.parametrize("form,given", [("mcg", {}), ("fatehi_manzari", {}), ("fpm", {"pc_type": "hypre", "max_it": 20})])
def test_boomeramg_stays_where_the_rows_allow_it_or_the_case_asks(comm, form, given):
    s = sphpoisson.run(_case(form, {"n": [16, 16], "distribution": "perturbed", "eta": 0.3, "seed": 7}, solver=given),
                       comm=comm).summary
    collective_assert(comm, s["ksp"]["pc_type"] == "hypre" and s["ksp"]["choice"] is None, s["ksp"])


LU_CASE = ("fpm", {"n": [64, 64], "distribution": "perturbed", "eta": 0.3, "seed": 7})


def test_a_direct_solve_meets_a_tight_tolerance_on_one_rank():
    """PETSc's own LU (no pivoting) left a true residual of 4.3e-12 against rtol 1e-12 here, where
    MUMPS on 2 and 3 ranks met it: the solve is refined from its result until it does."""
    s = sphpoisson.run(_case(*LU_CASE, solver={"pc_type": "lu", "rtol": 1e-12}), comm=MPI.COMM_SELF).summary
    k = s["ksp"]
    assert k["converged"] and k["true_residual_relative"] <= 1e-12 + k["true_residual_rounding"], k


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("solver", [{"pc_type": "lu", "rtol": 1e-12}, {"rtol": 1e-12}], ids=["lu", "auto"])
def test_a_direct_solve_ends_alike_on_any_rank_count(comm, solver):
    s = sphpoisson.run(_case(*LU_CASE, solver=solver), comm=comm).summary
    ok, serial = None, None
    if comm.Get_rank() == 0:
        serial = sphpoisson.run(_case(*LU_CASE, solver=solver), comm=MPI.COMM_SELF).summary
        ok = serial["ksp"]["converged"] == s["ksp"]["converged"] is True and \
            np.isclose(serial["error"]["l2"], s["error"]["l2"], rtol=1e-8)
    collective_assert(comm, ok, f"{s['ksp']} against one rank's {serial and serial['ksp']}")


@pytest.mark.mpi
@pytest.mark.parametrize("n,warns", [([2, 2], True), ([8, 8], False)])
def test_a_finite_difference_grid_too_small_warns(comm, n, warns):
    if not _process_grid_exists(comm.Get_size(), n):
        with pytest.raises(CaseError, match="cannot be split over"):
            sphpoisson.run({"method": "fd", "domain": {"dim": 2, "box": [[0, 1], [0, 1]]}, "particles": {"n": n},
                            "problem": {"exact": SIN, "source": f"-2*pi^2*{SIN}"}}, comm=comm)
        return
    s = sphpoisson.run({"method": "fd", "domain": {"dim": 2, "box": [[0, 1], [0, 1]]}, "particles": {"n": n},
                        "problem": {"exact": SIN, "source": f"-2*pi^2*{SIN}"}}, comm=comm).summary
    small = [w for w in s["warnings"] if "too small" in w]
    collective_assert(comm, (len(small) == 1) == warns and len(s["warnings"]) == len(small), s["warnings"])


@pytest.mark.mpi
@pytest.mark.parametrize("method,form,warns", [("ghost12", "mea", True), ("ghost1", "mcg", True),
                                               ("ghost12", "fatehi_manzari", False), ("ghost2", "mea", False)])
def test_a_wall_layer_with_a_pair_form_on_neumann_walls_warns(comm, method, form, warns):
    """Measured: ghost1/ghost12 with MEA or MCG on Neumann walls of non-zero flux stay at 0.3-0.45
    relative L2 from 16^2 to 128^2; the corrected forms and the mirror images converge."""
    case = _case(form, {"n": [16, 16]}, boundary={"method": method,
                                                  "conditions": {w: {"type": "neumann"} for w in ("xmin", "ymax")}})
    s = sphpoisson.run(case, comm=comm).summary
    layer = [w for w in s["warnings"] if "does not converge on Neumann walls" in w]
    collective_assert(comm, (len(layer) == 1) == warns, s["warnings"])


def test_a_process_grid_is_found_where_one_exists():
    assert _process_grid_exists(4, [2, 2]) and _process_grid_exists(6, [2, 3]) and _process_grid_exists(1, [1])
    assert not _process_grid_exists(3, [2, 2]) and not _process_grid_exists(5, [4, 4])
    assert _process_grid_exists(8, [2, 2, 2]) and not _process_grid_exists(9, [2, 2, 2])


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("key,expression", [("exact", "log(x)"), ("source", "log(x - 0.5)")])
def test_non_finite_data_is_counted_alike_on_any_rank_count(comm, key, expression):
    """Halo copies and dummies near two ranks' rows are one particle each: the message, its count
    and its example do not depend on the ranks."""
    case = _case("mcg", {"n": [16, 16]}, boundary={"method": "dummy"})
    case["problem"][key] = expression

    def message(c):
        with pytest.raises(CaseError) as caught:
            sphpoisson.run(case, comm=c)
        return str(caught.value)

    mine = message(comm)
    serial = message(MPI.COMM_SELF) if comm.Get_rank() == 0 else None
    collective_assert(comm, serial == mine and "not a finite number at" in mine, f"{mine} against one rank's {serial}")
