"""The GMLS Laplacian (``sph.laplacian = "gmls"``) against its theory.

* every row reproduces the Laplacian of every polynomial of degree ``order + 1`` exactly, the
  rows fitted under a Neumann flux too (with the flux of the polynomial), and the C fits equal
  the numpy reference entry by entry;
* the assembled rows of both engines agree entry by entry on any rank count, and a polynomial
  of that degree is solved to round-off (every boundary treatment of the form is exact on it);
* the matrix has no eigenvalue of the wrong sign (2D and 3D, eta = 0.3 and 0.4999, Dirichlet
  and Neumann walls);
* the Poisson solution converges at the order asked for (Dirichlet box, disk, cube; order 6;
  mixed and pure Neumann walls; a scene with one layer of boundary particles), in a bounded
  number of GMRES + BoomerAMG iterations, the same on any rank count.
"""

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

import sph_helpers  # noqa: F401  (initialises petsc4py)
from sph_helpers import collective_assert, gather_by_id
from sphpoisson import compiled
from sphpoisson.case import CaseError, resolve
from sphpoisson.laplacians import gmls
from sphpoisson.pipeline import discretise_sph, solve_sph
from sphpoisson.timing import StageTimer

SIN = {"exact": "sin(pi*x)*sin(pi*y)", "source": "-2*pi^2*sin(pi*x)*sin(pi*y)"}
SIN3 = {"exact": "sin(pi*x)*sin(pi*y)*sin(pi*z)", "source": "-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"}
# A solution with flux through every wall (no symmetry for a mirror to exploit).
WAVY = {"exact": "sin(2*x+0.5)*cos(1.5*y+0.3)", "source": "-6.25*sin(2*x+0.5)*cos(1.5*y+0.3)"}
# Degree 5 in x and y: order 4 reproduces its Laplacian exactly.
QUINTIC = {"exact": "x^5 - 2*x^3*y^2 + x*y^4 + 3*y^5 + x^2*y - y^3 + 0.5",
           "source": "20*x^3 - 12*x*y^2 - 4*x^3 + 12*x*y^2 + 60*y^3 + 2*y - 6*y"}
MIXED = {"ymin": {"type": "neumann"}, "xmax": {"type": "neumann"}}
PURE = {p: {"type": "neumann"} for p in ("xmin", "xmax", "ymin", "ymax")}


def case(n, problem=SIN, dim=2, eta=0.3, shape="box", conditions=None, **sph):
    """A resolved gmls case: ``n`` cells per axis, perturbed by ``eta``, rtol 1e-12."""
    raw = {"domain": {"dim": dim, "shape": shape},
           "particles": {"n": [n] * dim, "distribution": "perturbed", "eta": eta, "seed": 3},
           "sph": {"laplacian": "gmls", **sph}, "problem": dict(problem),
           "solver": {"rtol": 1e-12}, "diagnostics": {"consistency": False}}
    if conditions:
        raw["boundary"] = {"conditions": conditions}
    return resolve(raw)


def l2_and_iterations(comm, c):
    _, summary = solve_sph(comm, c, StageTimer())
    return summary["error"]["l2"], summary["ksp"]["iterations"], summary


def observed_order(ns, errors):
    """The least-squares slope of log(error) against log(1/n)."""
    return -np.polyfit(np.log(ns), np.log(errors), 1)[0]


# --- the row fits ------------------------------------------------------------------------------

def _cloud(d, n_rows, k, seed):
    """Rows at the first ``n_rows`` points, each with ``k`` random neighbours in its unit ball."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-1.0, 1.0, (n_rows * (k + 1), d))
    ptr = np.arange(0, n_rows * k + 1, k, dtype=np.int64)
    nbr = (n_rows + np.arange(n_rows * k)).astype(np.int32)
    rows = np.repeat(np.arange(n_rows), k)
    dist = np.linalg.norm(x[nbr] - x[rows], axis=1)
    return x, ptr, nbr, rows, dist


@pytest.mark.parametrize("d, order", [(2, 2), (2, 4), (2, 6), (3, 4)])
def test_fits_reproduce_every_polynomial_and_match_the_reference(d, order):
    expo = gmls.row_exponents(d, order)
    k = 2 * gmls.monomial_count(d, order) + 6
    x, ptr, nbr, rows, dist = _cloud(d, 40, k, seed=d + order)
    reach = 2.5
    coef = np.zeros((len(x), len(expo)))
    radius = np.zeros(len(x))
    cond, bad, _ = compiled.gmls_rows(ptr, nbr, dist, x, 0, gmls.nearest_count(d, order), reach, gmls.SHAPE,
                                      expo, gmls.laplacian_at_origin(expo), gmls.CONDITION_LIMIT, coef, radius)
    assert not bad.any()
    rho = gmls.fit_radius(ptr, dist, gmls.nearest_count(d, order), reach)
    ref, ref_cond, ref_bad, _ = gmls.row_fits(ptr, x[nbr] - x[rows], dist, rho, expo)
    np.testing.assert_allclose(radius[:40], rho, rtol=0, atol=0)
    np.testing.assert_allclose(coef[:40], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
    np.testing.assert_allclose(cond, ref_cond, rtol=1e-9)
    # sum_j w_ij (p(x_j) - p(x_i)) = lap p(x_i) for every monomial of degree <= order + 1.
    w = gmls.row_weights(x[rows], x[nbr], dist, rho[rows], coef[rows], expo)
    full = gmls.exponents(d, gmls.degree(order))
    for e in full:
        p = np.prod(x ** e, axis=1)
        lap = np.zeros(len(x))
        for a in range(d):
            if e[a] >= 2:
                lowered = e.copy()
                lowered[a] -= 2
                lap += e[a] * (e[a] - 1) * np.prod(x ** lowered, axis=1)
        got = np.bincount(rows, weights=w * (p[nbr] - p[rows]), minlength=40)
        # Exact up to round-off: the unit round-off times the row's condition and term sizes.
        size = np.bincount(rows, weights=np.abs(w * (p[nbr] - p[rows])), minlength=40) + np.abs(lap[:40])
        assert np.all(np.abs(got - lap[:40]) <= 1e-14 * cond * size), (e, np.abs(got - lap[:40]).max())


def test_flux_constrained_fits_are_exact_with_the_flux_of_the_polynomial():
    d, order = 2, 4
    expo = gmls.row_exponents(d, order)
    k = gmls.monomial_count(d, order) + 8       # one-sided and short: the constraint matters
    x, ptr, nbr, rows, dist = _cloud(d, 30, k, seed=11)
    x[nbr, 1] = np.abs(x[nbr, 1]) + x[rows, 1]   # every neighbour above its row: a wall below
    dist = np.linalg.norm(x[nbr] - x[rows], axis=1)
    rng = np.random.default_rng(5)
    foot = np.column_stack([rng.uniform(-0.3, 0.3, 30), -rng.uniform(0.05, 0.5, 30)])
    normal = np.tile([0.0, -1.0], (30, 1))
    coef = np.zeros((len(x), len(expo)))
    radius = np.zeros(len(x))
    reach = float(dist.max()) * 1.01
    nearest = k
    cond, bad, flux_weight = compiled.gmls_rows(ptr, nbr, dist, x, 0, nearest, reach, gmls.SHAPE, expo,
                                                gmls.laplacian_at_origin(expo), gmls.CONDITION_LIMIT, coef, radius,
                                                foot, normal)
    assert not bad.any() and np.all(flux_weight != 0)
    rho = gmls.fit_radius(ptr, dist, nearest, reach)
    ref, _, _, ref_flux = gmls.row_fits(ptr, x[nbr] - x[rows], dist, rho, expo, foot=foot, normal=normal)
    np.testing.assert_allclose(coef[:30], ref, rtol=1e-8, atol=1e-8 * np.abs(ref).max())
    np.testing.assert_allclose(flux_weight, ref_flux, rtol=1e-8)
    w = gmls.row_weights(x[rows], x[nbr], dist, rho[rows], coef[rows], expo)
    for e in gmls.exponents(d, gmls.degree(order)):
        e = np.asarray(e)
        p = np.prod(x ** e, axis=1)
        lap = sum(e[a] * (e[a] - 1) * np.prod(x ** np.maximum(e - 2 * (np.arange(d) == a), 0), axis=1)
                  * (e[a] >= 2) for a in range(d))
        at = x[:30] + foot
        dn = -(e[1] * np.prod(at ** np.maximum(e - (np.arange(d) == 1), 0), axis=1) if e[1] else 0.0)
        got = np.bincount(rows, weights=w * (p[nbr] - p[rows]), minlength=30) + flux_weight * dn
        size = np.bincount(rows, weights=np.abs(w * (p[nbr] - p[rows])), minlength=30) + np.abs(flux_weight * dn)
        assert np.all(np.abs(got - lap[:30]) <= 1e-14 * cond * (size + np.abs(lap[:30]))), e


# --- the assembled system ---------------------------------------------------------------------

def _gathered_rows(comm, c):
    """The assembled rows and right-hand side of case ``c`` by global id, on rank 0."""
    d = discretise_sph(comm, c, StageTimer())
    s, part = d.system, d.particles.part
    A = sp.csr_matrix((s.data, s.indices.astype(np.int64), s.indptr), shape=(len(d.rows), part.n_global))
    gid = part.particles.gid[d.rows]
    # Columns by global id: every rank's unknown number -> id map.
    num = comm.allgather((part.row0 + np.arange(len(d.rows)), gid))
    to_id = np.empty(part.n_global, dtype=np.int64)
    for k, g in num:
        to_id[k] = g
    A = A.tocoo()
    entries = gather_by_id(comm, gid[A.row] * (1 << 32) + to_id[A.col], A.data)
    rhs = gather_by_id(comm, gid, s.rhs)
    return entries, rhs


@pytest.mark.mpi
@pytest.mark.parametrize("conditions", [None, MIXED])
def test_compiled_rows_equal_the_numpy_reference(comm, conditions):
    c = case(14, problem=WAVY, conditions=conditions)
    fast = _gathered_rows(comm, c)
    c["sph"]["engine"] = "numpy"
    slow = _gathered_rows(comm, c)
    ok = True
    if comm.Get_rank() == 0:
        (fk, fv), (sk, sv) = fast[0], slow[0]
        keep_f, keep_s = fv != 0, sv != 0              # a pair beyond one row's fit is a zero there
        ok = np.array_equal(fk[keep_f], sk[keep_s]) and \
            np.allclose(fv[keep_f], sv[keep_s], rtol=1e-9, atol=1e-11 * np.abs(sv).max()) and \
            np.allclose(fast[1][1], slow[1][1], rtol=1e-9, atol=1e-12 * np.abs(slow[1][1]).max())
    collective_assert(comm, ok, "the compiled GMLS rows differ from the numpy reference")


@pytest.mark.mpi
@pytest.mark.parametrize("conditions, method", [(None, "dummy"), (MIXED, "dummy"), (MIXED, "ghost1")])
def test_a_quintic_is_solved_to_round_off(comm, conditions, method):
    c = case(12, problem=QUINTIC, conditions=conditions, eta=0.4999)
    c["boundary"]["method"] = method
    err, _, summary = l2_and_iterations(comm, c)
    collective_assert(comm, err < 1e-9, f"order 4 on a quintic: L2 {err:.2e} ({method}, {conditions})")


@pytest.mark.parametrize("dim, n, eta, conditions", [
    (2, 14, 0.3, None), (2, 14, 0.4999, None), (2, 14, 0.3, MIXED), (2, 14, 0.4999, PURE),
    (3, 7, 0.3, None), (3, 7, 0.4999, None)])
def test_no_eigenvalue_of_the_wrong_sign(dim, n, eta, conditions):
    problem = SIN3 if dim == 3 else (WAVY if conditions else SIN)
    d = discretise_sph(MPI.COMM_SELF, case(n, problem, dim=dim, eta=eta, conditions=conditions), StageTimer())
    s = d.system
    A = sp.csr_matrix((s.data, s.indices, s.indptr)).toarray()
    assert (A - np.diag(np.diag(A)) > 0).any()            # not an M-matrix: positive off-diagonals
    ev = np.linalg.eigvals(A)
    # -V L: every eigenvalue in the right half plane (pure Neumann: one at zero, the constants).
    floor = -1e-9 * np.abs(ev).max()
    assert np.sum(ev.real < floor) == 0, np.sort(ev.real)[:3]


# --- convergence ------------------------------------------------------------------------------

@pytest.mark.mpi
@pytest.mark.parametrize("shape, order, eta, ns, least", [
    ("box", 4, 0.3, (16, 24, 32), 3.8),
    ("box", 4, 0.4999, (16, 24, 32), 3.8),
    ("disk", 4, 0.3, (16, 24, 32), 3.8),
    ("lshape", 4, 0.3, (16, 24, 32), 3.8),
    ("box", 6, 0.3, (12, 16, 24), 5.5),
])
def test_dirichlet_convergence_order(comm, shape, order, eta, ns, least):
    runs = [l2_and_iterations(comm, case(n, eta=eta, shape=shape, order=order)) for n in ns]
    errors, its = [r[0] for r in runs], [r[1] for r in runs]
    p = observed_order(ns, errors)
    collective_assert(comm, p >= least, f"{shape} order {order}: observed {p:.2f} ({errors})")
    collective_assert(comm, max(its) <= 25, f"{shape} order {order}: GMRES iterations {its}")


@pytest.mark.mpi
@pytest.mark.parametrize("conditions, least", [(MIXED, 3.5), (PURE, 3.5)])
def test_neumann_convergence_order(comm, conditions, least):
    ns = (16, 24, 32)
    runs = [l2_and_iterations(comm, case(n, problem=WAVY, conditions=conditions)) for n in ns]
    errors = [r[0] for r in runs]
    p = observed_order(ns, errors)
    collective_assert(comm, p >= least, f"Neumann walls {sorted(conditions)}: observed {p:.2f} ({errors})")
    if conditions is PURE:
        collective_assert(comm, runs[-1][2]["boundary"]["pure_neumann"], "a pure-Neumann box not flagged")


@pytest.mark.mpi
@pytest.mark.mpi_only
def test_cube_convergence_order(comm):
    ns = (8, 12, 16)
    errors = [l2_and_iterations(comm, case(n, problem=SIN3, dim=3))[0] for n in ns]
    p = observed_order(ns, errors)
    collective_assert(comm, p >= 3.8, f"cube order 4: observed {p:.2f} ({errors})")


def _one_layer_disk(n, comm):
    """A perturbed disk with one ring of Dirichlet particles on its circle, as API arrays (this
    rank's slice)."""
    dx = 1.0 / n
    g = (np.arange(n) + 0.5) * dx
    x = np.array(np.meshgrid(g, g, indexing="ij")).reshape(2, -1).T
    x += np.random.default_rng(7).uniform(-0.3, 0.3, x.shape) * dx
    radius = 0.5 - 0.5 * dx
    x = x[np.linalg.norm(x - 0.5, axis=1) < radius - 0.25 * dx]
    m = int(np.ceil(2 * np.pi * radius / dx))
    th = (np.arange(m) + 0.5) * 2 * np.pi / m
    wall = 0.5 + radius * np.column_stack([np.cos(th), np.sin(th)])
    points = np.vstack([x, wall])
    kind = np.r_[np.zeros(len(x), int), np.ones(m, int)]
    volume = np.r_[np.full(len(x), dx * dx), np.full(m, 0.5 * dx * dx)]
    rank, size = comm.Get_rank(), comm.Get_size()
    mine = slice(rank * len(points) // size, (rank + 1) * len(points) // size)
    return points[mine], volume[mine], kind[mine]


@pytest.mark.mpi
def test_a_scene_with_one_layer_of_boundary_particles_converges(comm):
    import sphpoisson
    ns, errors = (24, 32, 48), []
    for n in ns:
        points, volume, kind = _one_layer_disk(n, comm)
        result = sphpoisson.solve(points, volume, WAVY["source"], kind=kind, exact=WAVY["exact"], comm=comm,
                                  options={"sph.laplacian": "gmls", "solver.rtol": 1e-12})
        errors.append(result.summary["error"]["l2"])
    p = observed_order(ns, errors)
    collective_assert(comm, p >= 3.5, f"one-layer scene: observed {p:.2f} ({errors})")


@pytest.mark.mpi
@pytest.mark.parallel
def test_the_solution_is_the_same_on_any_rank_count(comm):
    c = case(20, problem=WAVY, conditions=MIXED)
    fields, summary = solve_sph(comm, c, StageTimer())
    world = gather_by_id(comm, fields["arrays"]["global_id"], fields["arrays"]["u"])
    ok = True
    if comm.Get_rank() == 0:
        serial, _ = solve_sph(MPI.COMM_SELF, c, StageTimer())
        ok = np.abs(world[1] - serial["arrays"]["u"][np.argsort(serial["arrays"]["global_id"])]).max() <= 1e-9
    collective_assert(comm, ok, f"the solution on {comm.Get_size()} ranks differs from 1 rank")
    collective_assert(comm, summary["laplacian"]["order"] == 4 and summary["laplacian"]["condition"]["max"] > 1,
                      f"summary.laplacian: {summary['laplacian']}")


@pytest.mark.mpi
def test_rows_that_all_fall_back_report_no_condition_and_a_warning(comm):
    # On the lattice, h = 1.3 dx holds 20 neighbours, fewer than the 42 of an order-4 fit: every
    # row is MCG's.
    c = case(12, eta=0.0, h_over_dx=1.3)
    _, summary = solve_sph(comm, c, StageTimer())
    lap = summary["laplacian"]
    collective_assert(comm, lap["fallback_rows"] == 144 and lap["condition"] is None, f"summary.laplacian: {lap}")
    collective_assert(comm, any("fell back to MCG on 144 of 144 rows" in w for w in summary["warnings"]),
                      f"warnings: {summary['warnings']}")


@pytest.mark.mpi
def test_a_companion_preconditioner_gives_the_same_solution(comm):
    c = case(20, problem=WAVY, conditions=MIXED)
    own_fields, own = solve_sph(comm, c, StageTimer())
    c["solver"]["pc_matrix"] = "mcg"
    comp_fields, comp = solve_sph(comm, c, StageTimer())
    diff = comm.allreduce(float(np.max(np.abs(own_fields["arrays"]["u"] - comp_fields["arrays"]["u"]))), op=MPI.MAX)
    collective_assert(comm, own["ksp"]["pc_matrix"] == "matrix" and comp["ksp"]["pc_matrix"] == "mcg",
                      f"summary ksp.pc_matrix: {own['ksp']['pc_matrix']}, {comp['ksp']['pc_matrix']}")
    collective_assert(comm, comp["ksp"]["converged"] and diff < 1e-9, f"companion solve differs by {diff:.2e}")
    # The companion is MCG on the same neighbours: about as many entries, none of them the matrix's.
    collective_assert(comm, 0.5 * own["nnz"] < comp["ksp"]["pc_nnz"] < 1.5 * own["nnz"], str(comp["ksp"]))


# --- the case keys ----------------------------------------------------------------------------

def test_defaults_follow_the_neighbour_count_rule():
    c = case(8)
    assert c["sph"]["order"] == 4 and c["sph"]["h_over_dx"] == 2.59 and c["boundary"]["neumann"] == "gmls"
    assert case(8, order=6)["sph"]["h_over_dx"] == 3.39
    assert case(8, dim=3, problem=SIN3)["sph"]["h_over_dx"] == 1.89
    # The search radius's half ball holds twice the monomials: 42 cells in 2D at order 4.
    assert gmls.neighbour_target(2, 4) == 42 and gmls.neighbour_target(3, 4) == 112
    other = resolve({"problem": dict(SIN)})
    assert other["sph"]["h_over_dx"] == 1.3 and other["boundary"]["neumann"] == "mls"


def test_order_without_gmls_is_refused():
    with pytest.raises(CaseError, match=r'^sph.order: is the order of sph.laplacian = "gmls" \(the laplacian is '
                                        r"'mcg'\)$"):
        resolve({"problem": dict(SIN), "sph": {"order": 6}})
    with pytest.raises(CaseError, match=r"^sph.order: must be one of 2, 4, 6 \(got 3\)$"):
        resolve({"problem": dict(SIN), "sph": {"laplacian": "gmls", "order": 3}})


def test_a_companion_with_a_filtered_copy_or_fd_is_refused():
    with pytest.raises(CaseError, match=r'^solver.pc_drop: filters the solve\'s own matrix for the preconditioner; '
                                        r'with solver.pc_matrix = "mcg" the preconditioner is built from the '
                                        r'companion: leave one of them out$'):
        resolve({"problem": dict(SIN), "sph": {"laplacian": "gmls"}, "solver": {"pc_matrix": "mcg", "pc_drop": 0.02}})
    with pytest.raises(CaseError, match=r'^solver.pc_matrix: "mcg" is a companion SPH matrix: it needs '
                                        r'method = "sph", task = "solve"$'):
        resolve({"problem": dict(SIN), "method": "fd", "solver": {"pc_matrix": "mcg"}})


# --- the command line ------------------------------------------------------------------------

def test_the_shipped_case_from_the_command_line_on_one_and_two_ranks(tmp_path):
    """``mpirun -n R sphpoisson run cases/gmls.toml`` with a Neumann wall: exit 0, order 4 named in
    the summary, the error of a fourth-order solve, and the same field on 1 and 2 ranks."""
    import json
    import os
    import shutil
    import subprocess
    import sys
    from conftest import ROOT, subprocess_env
    from sphpoisson.output import read_pvtu
    sph = shutil.which("sphpoisson") or os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    fields = {}
    for ranks in (1, 2):
        out = tmp_path / f"r{ranks}"
        case = os.path.join(ROOT, "cases", "gmls.toml")
        proc = subprocess.run([shutil.which("mpirun"), "-n", str(ranks), sph, "run", case, "--out", str(out),
                               "--set", "particles.n=[24,24]", "--set", 'boundary.conditions.ymin={type="neumann"}'],
                              capture_output=True, text=True, timeout=120, env=subprocess_env())
        assert proc.returncode == 0, proc.stderr
        with open(out / "summary.json") as fh:
            summary = json.load(fh)
        assert summary["laplacian"]["form"] == "gmls" and summary["laplacian"]["order"] == 4
        assert summary["case"]["sph"]["h_over_dx"] == 2.59 and summary["case"]["boundary"]["neumann"] == "gmls"
        assert summary["ksp"]["converged"] and summary["ksp"]["iterations"] <= 25
        assert summary["error"]["l2"] < 1e-4, summary["error"]            # MCG, h = 1.3 dx, on this set: 6e-2
        _, arrays = read_pvtu(str(out / "solution.pvtu"))
        order = np.argsort(arrays["global_id"])
        fields[ranks] = arrays["global_id"][order], arrays["u"][order]
    assert np.array_equal(fields[1][0], fields[2][0])
    assert np.max(np.abs(fields[1][1] - fields[2][1])) <= 1e-9 * np.max(np.abs(fields[1][1]))


@pytest.mark.mpi
@pytest.mark.parallel
def test_the_gmls_neumann_fits_are_the_same_from_a_part_of_the_layer(comm):
    """A rank holds the near-wall layer within reach of its rows only; the fits take the nearest
    points with ties by global id, so they are those of the whole layer on one rank."""
    import sphpoisson
    exact = "sin(pi*x)*cos(pi*y)"
    case = {"particles": {"n": [96, 96]},
            "sph": {"laplacian": "gmls"},
            "boundary": {"neumann": "gmls", "conditions": {w: {"type": "neumann"} for w in ("xmin", "xmax", "ymin")}},
            "problem": {"exact": exact, "source": f"-2*pi^2*{exact}"}, "solver": {"rtol": 1e-12},
            "diagnostics": {"consistency": False}}
    many = sphpoisson.run(case, comm=comm)
    world = gather_by_id(comm, many.arrays["global_id"], many.arrays["u"])
    ok, why = True, ""
    if comm.Get_rank() == 0:
        one = sphpoisson.run(case, comm=MPI.COMM_SELF)
        serial = gather_by_id(MPI.COMM_SELF, one.arrays["global_id"], one.arrays["u"])
        layer, whole = many.summary["partition"]["layer_per_rank"], one.summary["partition"]["layer_per_rank"][0]
        gap = np.max(np.abs(world[1] - serial[1])) / np.max(np.abs(serial[1]))
        ok, why = max(layer) < whole and gap < 1e-9, f"layer {layer} of {whole}, solutions differ by {gap:.2e}"
    collective_assert(comm, ok, why)
