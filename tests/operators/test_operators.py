"""SPH operators and consistency residuals against theory (docs/guide/theory.md §3, §4).

Exactness is asserted where theory guarantees it (G- on constants, the renormalised gradient on
linear fields, on every particle set and with truncated supports at the walls), identities
between the operators and the residuals are checked per particle, and the failures theory
predicts are measured: G0 and G+ errors growing like 1/h under disorder at fixed h/dx, the MCG
lattice floor.
"""

import os

import numpy as np
import pytest
from mpi4py import MPI

import sph_helpers  # noqa: F401  (initialises petsc4py)
from conftest import ROOT
from sph_helpers import collective_assert, gather_by_id
from sphpoisson import kernels, laplacians
from sphpoisson.case import load_case
from sphpoisson.pipeline import evaluate_operators
from sphpoisson.timing import StageTimer

CASES = os.path.join(ROOT, "cases")

SETS = [("uniform", 0.0), ("perturbed", 0.3215), ("perturbed", 0.4999), ("chaotic", 0.0)]
SET_IDS = ["uniform", "eta0.3215", "eta0.4999", "chaotic"]


def run_ops(comm, field="linear", *overrides):
    case = load_case(os.path.join(CASES, f"operators_{field}.toml"), list(overrides))
    return evaluate_operators(comm, case, StageTimer())


def set_overrides(distribution, eta):
    out = [f"particles.distribution={distribution}"]
    if distribution == "perturbed":
        out.append(f"particles.eta={eta}")
    return out


def interior(fields):
    return fields["arrays"]["kind"] == 0


@pytest.mark.mpi
@pytest.mark.parametrize("distribution,eta", SETS, ids=SET_IDS)
@pytest.mark.parametrize("wall", ["none", "dummy"])
def test_gminus_exact_on_constants_and_renormalised_gradient_exact_on_linears(comm, distribution, eta, wall):
    common = [*set_overrides(distribution, eta), f"boundary.method={wall}", "particles.n=[24,24]",
              "sph.h_over_dx=2.0" if distribution == "chaotic" else "sph.h_over_dx=1.3"]
    _, const = run_ops(comm, "constant", *common)
    assert const["operators"]["gminus"]["l2"] == 0.0 and const["operators"]["gminus"]["linf"] == 0.0
    fields, lin = run_ops(comm, "linear", 'operators.field="1.5 - 2*x + 3*y"', *common)
    gr = lin["operators"]["grad_renormalized"]
    assert gr["singular_fallback"] == 0
    assert gr["linf"] < 1e-10, gr
    # ... and the uncorrected forms are not exact there (theory: their error is C10, C11 times the data).
    if distribution != "uniform" or wall == "none":
        assert lin["operators"]["gminus"]["l2"] > 1e-3
        assert lin["operators"]["g0"]["l2"] > 1e-3


@pytest.mark.mpi
@pytest.mark.parametrize("distribution,eta", SETS[:3], ids=SET_IDS[:3])
def test_operator_errors_are_the_consistency_residuals(comm, distribution, eta):
    """Per particle: interp(c) - c = c C00, G0(c) = c C10, G+(c) = 2 c C10 (docs/guide/theory.md §3.1)."""
    c = 2.5
    fields, s = run_ops(comm, "constant", *set_overrides(distribution, eta), "boundary.method=none",
                        "particles.n=[20,20]")
    a = fields["arrays"]
    m = interior(fields)
    h = s["h"]
    np.testing.assert_allclose(a["interpolation_error"][m], c * a["C_0^0"][m], atol=1e-12)
    g0 = np.linalg.norm(a["g0"][m], axis=1)
    np.testing.assert_allclose(g0 * h, c * a["C_0^1"][m], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(a["gplus"][m], 2.0 * a["g0"][m], rtol=1e-10, atol=1e-9)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_c11_from_the_distinct_components_of_m_is_that_of_the_whole_matrix(dim):
    """The assembly hands over M as its distinct components (it is symmetric): C_1^1 from them
    is the Frobenius norm of M^T - I that the whole matrix gives, residual by residual."""
    from sphpoisson.consistency import residuals
    rng = np.random.default_rng(dim)
    n = 1000
    a = rng.normal(size=(n, dim, dim))
    M = np.eye(dim) + 0.1 * (a + np.swapaxes(a, 1, 2))
    M[:5] = np.eye(dim)                       # exact rows: C_1^1 = 0
    pairs = [(k, l) for k in range(dim) for l in range(k, dim)]
    base = {"m0": 1.0 + rng.normal(size=n), "m1": rng.normal(size=(n, dim)), "g0": rng.normal(size=(n, dim))}
    whole = residuals({**base, "M": M}, 0.1, block=64)
    upper = residuals({**base, "M_upper": np.stack([M[:, k, l] for k, l in pairs], axis=1)}, 0.1)
    assert set(whole) == set(upper)
    for name in whole:
        np.testing.assert_allclose(upper[name], whole[name], rtol=1e-13, atol=1e-15)
    assert np.all(upper["C_1^1"][:5] == 0.0) and np.all(upper["C_1^1"][5:] > 0.0)


@pytest.mark.mpi
def test_gminus_error_on_a_linear_field_is_c11_times_the_gradient(comm):
    """G- of a linear field g.x is M_i g = (C11 + I)^T g, so its error is bounded by ||C11||_F |g|."""
    fields, s = run_ops(comm, "linear", 'operators.field="3*x - y"', "particles.distribution=perturbed",
                        "particles.eta=0.4999", "particles.n=[20,20]", "boundary.method=none")
    a, m = fields["arrays"], interior(fields)
    err = np.linalg.norm(a["gminus_error"][m][:, :2], axis=1)
    bound = a["C_1^1"][m] * np.hypot(3.0, 1.0)
    assert np.all(err <= bound * (1 + 1e-10) + 1e-12)
    collective_assert(comm, True)


def slope(ns, errors):
    """Observed order p in error ~ dx^p (dx ~ 1/n)."""
    return np.polyfit(np.log(1.0 / np.asarray(ns, float)), np.log(errors), 1)[0]


@pytest.mark.mpi
@pytest.mark.parametrize("op", ["g0", "gplus"])
def test_g0_and_gplus_diverge_like_one_over_h_under_disorder(comm, op):
    ns = [16, 32, 64]
    e = [run_ops(comm, "linear", f"particles.n=[{n},{n}]", "particles.distribution=perturbed",
                 "particles.eta=0.3215", f"operators.apply=[\"{op}\"]")[1]["operators"][op]["l2"] for n in ns]
    p = slope(ns, e)
    assert -1.2 < p < -0.8, f"{op}: observed order {p:.2f} (theory -1), errors {e}"


@pytest.mark.mpi
@pytest.mark.parametrize("distribution,eta,gr_order", [("uniform", 0.0, (1.9, 2.1)), ("perturbed", 0.3215, (0.9, 1.4))])
def test_gminus_saturates_and_renormalised_gradient_converges_on_sin6x(comm, distribution, eta, gr_order):
    """Exact on linears, the renormalised gradient is first-order consistent: its error is the
    quadratic Taylor term, O(h) on a disordered set and O(h^2) on a lattice (symmetry cancels the
    odd moments).  G- keeps its O(1) floor under disorder."""
    ns = [32, 64, 128]
    runs = [run_ops(comm, "sin6x", f"particles.n=[{n},{n}]", *set_overrides(distribution, eta),
                    'operators.apply=["gminus", "grad_renormalized"]')[1]["operators"] for n in ns]
    gm = [r["gminus"]["l2"] for r in runs]
    gr = [r["grad_renormalized"]["l2"] for r in runs]
    lo, hi = gr_order
    assert lo < slope(ns, gr) < hi, f"renormalised gradient order {slope(ns, gr):.2f}: {gr}"
    if distribution == "perturbed":
        assert abs(slope(ns, gm)) < 0.2 and min(gm) > 0.05, f"G- should stall at a floor: {gm}"


def lattice_kappa(form, h_over_dx=1.3):
    k = kernels.get("cubic_spline", 2)
    a = np.arange(-4, 5)
    off = np.array([(p, q) for p in a for q in a if (p, q) != (0, 0)], dtype=float)
    r = np.hypot(off[:, 0], off[:, 1])
    w = laplacians.weights(form, k, r, h_over_dx, 1.0, {"regularization": 0.01})
    return float(np.sum(w * r**2) / 4.0)


@pytest.mark.mpi
@pytest.mark.parametrize("form", ["mcg", "mea"])
def test_laplacian_of_a_quadratic_on_a_lattice_is_the_lattice_constant(comm, form):
    """On a full lattice (dummy particles) a pair Laplacian returns kappa lap(f) for a quadratic."""
    fields, s = run_ops(comm, "quadratic", f'operators.apply=["laplacian_{form}"]', "particles.n=[16,16]")
    assert abs(s["operators"][f"laplacian_{form}"]["l2"] - abs(lattice_kappa(form) - 1.0)) < 1e-10


@pytest.mark.mpi
@pytest.mark.parametrize("form", ["mcg", "mea"])
def test_pair_laplacians_diverge_under_disorder(comm, form):
    ns = [16, 32, 64]
    e = [run_ops(comm, "quadratic", f"particles.n=[{n},{n}]", "particles.distribution=perturbed",
                 "particles.eta=0.3215", f'operators.apply=["laplacian_{form}"]')[1]["operators"][f"laplacian_{form}"]["l2"]
         for n in ns]
    assert -1.2 < slope(ns, e) < -0.8, e


@pytest.mark.mpi
def test_divergence_of_a_linear_vector_field_is_exact_on_a_lattice(comm):
    # v = grad f is linear for a quadratic f, so D-(v) = tr(H (C11 + I)) with H the Hessian.
    fields, s = run_ops(comm, "quadratic", 'operators.apply=["divergence", "laplacian_mcg"]', "particles.n=[16,16]")
    a, m = fields["arrays"], interior(fields)
    # Uniform lattice: C11 = c I (isotropic), so the divergence error is exactly c * lap f.
    c11 = a["C_1^1"][m] / np.sqrt(2.0)
    np.testing.assert_allclose(np.abs(a["divergence_error"][m]), c11 * 2.0, rtol=1e-8)


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_disorder_measures(comm):
    _, uni = run_ops(comm, "constant", "particles.n=[30,30]")
    assert uni["disorder"]["nn_cv"] < 1e-12 and uni["disorder"]["displacement_mean"] == 0.0
    _, per = run_ops(comm, "constant", "particles.n=[60,60]", "particles.distribution=perturbed",
                     "particles.eta=0.4")
    # Mean length of a vector uniform in [-eta, eta]^2: 0.7652 eta.
    assert abs(per["disorder"]["displacement_mean"] / (0.7652 * 0.4) - 1.0) < 0.03
    _, cha = run_ops(comm, "constant", "particles.n=[60,60]", "particles.distribution=chaotic",
                     "boundary.method=none")
    # Poisson process in 2D: nearest-neighbour distances are Rayleigh, CV = sqrt(4/pi - 1) = 0.523.
    assert abs(cha["disorder"]["nn_cv"] - 0.5227) < 0.05
    assert cha["disorder"]["displacement_mean"] is None
    assert uni["disorder"]["C_0^1_rms"] < per["disorder"]["C_0^1_rms"] < cha["disorder"]["C_0^1_rms"]


@pytest.mark.mpi
@pytest.mark.parametrize("dim", [1, 3])
def test_renormalised_gradient_exact_in_1d_and_3d(comm, dim):
    box = [[0.0, 1.0]] * dim
    n = [40] if dim == 1 else [8, 8, 8]
    field = "2 - x" if dim == 1 else "2 - x + 0.5*y + 3*z"
    _, s = run_ops(comm, "linear", f"domain.dim={dim}", f"domain.box={box}", f"particles.n={n}",
                   f'operators.field="{field}"', "particles.distribution=perturbed", "particles.eta=0.4999",
                   "boundary.method=none", 'operators.apply=["gminus", "grad_renormalized"]')
    assert s["operators"]["grad_renormalized"]["linf"] < 1e-10
    assert s["operators"]["gminus"]["l2"] > 1e-3


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("distribution,eta", [("perturbed", 0.4999), ("chaotic", 0.0)])
def test_operators_do_not_depend_on_the_rank_count(comm, distribution, eta):
    args = ["sin6x", *set_overrides(distribution, eta), "particles.n=[24,24]"]
    many = run_ops(comm, *args)
    one = run_ops(MPI.COMM_SELF, *args) if comm.Get_rank() == 0 else None
    names = [k for k in many[0]["arrays"] if k not in ("rank",)]
    differ = []                                   # on rank 0: what differs from the one-rank run
    for name in names:
        got = gather_by_id(comm, many[0]["arrays"]["global_id"], many[0]["arrays"][name])
        if comm.Get_rank() == 0:
            ref = gather_by_id(MPI.COMM_SELF, one[0]["arrays"]["global_id"], one[0]["arrays"][name])
            if not (np.array_equal(got[0], ref[0]) and np.allclose(got[1], ref[1], rtol=1e-11, atol=1e-11)):
                differ.append(name)
    if comm.Get_rank() == 0:
        differ += [f"{name} l2" for name, e in many[1]["operators"].items()
                   if not abs(e["l2"] - one[1]["operators"][name]["l2"]) <= 1e-12 * max(1.0, e["l2"])]
    collective_assert(comm, not differ, f"{comm.Get_size()} ranks and 1 rank differ in {differ}")


@pytest.mark.mpi
def test_consistency_names_are_the_studys_and_a_list_selects(comm):
    from sph_helpers import solve
    fields, summary = solve(comm, "particles.n=[12,12]", "particles.distribution=perturbed", "particles.eta=0.3")
    assert set(summary["consistency"]) == {"C_0^0", "C_1^0", "C_0^1", "C_1^1"}
    assert {"C_0^0", "C_1^0", "C_0^1", "C_1^1"} <= set(fields["arrays"])
    some, part = solve(comm, "particles.n=[12,12]", "particles.distribution=perturbed", "particles.eta=0.3",
                       'diagnostics.consistency=["C_0^1"]')
    assert set(part["consistency"]) == {"C_0^1"} and "C_1^1" not in some["arrays"]
    # The gradient of a constant (C_0^1) and the first moment (C_1^0) differ under disorder.
    np.testing.assert_array_equal(some["arrays"]["C_0^1"], fields["arrays"]["C_0^1"])
    assert part["consistency"]["C_0^1"] == summary["consistency"]["C_0^1"]
    assert summary["consistency"]["C_0^1"]["rms"] != summary["consistency"]["C_1^0"]["rms"]
