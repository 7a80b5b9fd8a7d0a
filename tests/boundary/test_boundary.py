"""Boundary treatments and conditions against manufactured solutions.

Theory (docs/guide/theory.md §6, §7): with the support covered by boundary particles
that carry exact data (dummy) or an exact mirror (ghost2 on planar walls), the MEA solution
converges at second order to its lattice floor, as in the interior; with the support truncated
at the wall (none, ghost1) the rows next to the wall lose consistency and the solution converges
at first order only.  Observed orders are asserted, not just "error small".
"""

import numpy as np
import pytest
from mpi4py import MPI

from sph_helpers import same_solution_on_any_ranks, solve
from sphpoisson import kernels, laplacians

SIN = ('problem.exact="sin(pi*x)*sin(pi*y)"', 'problem.source="-2*pi^2*sin(pi*x)*sin(pi*y)"')
MIXED = ('problem.exact="sin(pi*x)*cos(pi*y)"', 'problem.source="-2*pi^2*sin(pi*x)*cos(pi*y)"')
NEUMANN = ('problem.exact="cos(pi*x)*cos(pi*y)"', 'problem.source="-2*pi^2*cos(pi*x)*cos(pi*y)"')
SIN3 = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", 'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
        'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"')


def mea_floor(dim=2):
    """|1/kappa - 1| of MEA on the lattice (cubic spline, h = 1.3 dx): what no treatment can beat."""
    k = kernels.get("cubic_spline", dim)
    a = np.arange(-4, 5)
    grids = np.meshgrid(*([a] * dim), indexing="ij")
    off = np.stack([g.ravel() for g in grids], axis=1).astype(float)
    off = off[np.any(off != 0, axis=1)]
    r = np.linalg.norm(off, axis=1)
    w = laplacians.weights("mea", k, r, 1.3, 1.0, {"regularization": 0.01})
    return abs(1.0 / (np.sum(w * r**2) / (2 * dim)) - 1.0)


def errors(ns, *overrides, dim=2, comm=MPI.COMM_SELF):
    out = []
    for n in ns:
        _, s = solve(comm, f"particles.n={[n] * dim}", "sph.laplacian=mea", "solver.rtol=1e-12", *overrides)
        assert s["ksp"]["converged"], s["ksp"]
        out.append(s["error"]["l2"])
    return np.array(out)


def orders(e):
    return np.log2(e[:-1] / e[1:])


@pytest.mark.parametrize("shape", ["box", "lshape", "disk"])
def test_dummy_dirichlet_converges_at_second_order_to_the_lattice_floor(shape):
    e = errors([16, 32, 64], f"domain.shape={shape}", "boundary.method=dummy", *SIN)
    p = orders(e - mea_floor())
    assert np.all(p > 1.8), f"{shape}: orders {p}, errors {e}"


@pytest.mark.parametrize("method", ["none", "ghost1"])
@pytest.mark.parametrize("shape", ["box", "lshape", "disk"])
def test_truncated_support_converges_at_first_order_only(shape, method):
    ns = [16, 32, 64, 128]
    e = errors(ns, f"domain.shape={shape}", f"boundary.method={method}", *SIN)
    # A fitted slope: on the disk the truncated rows change irregularly with n (orders 0.4-1.0
    # from one refinement to the next were measured), on the box and L-shape it is steady.
    p = -np.polyfit(np.log(ns), np.log(e), 1)[0]
    assert 0.5 < p < 1.3, f"{shape}/{method}: fitted order {p:.2f}, errors {e}"
    # ... and it is measurably worse than covering the support.
    assert e[-1] > 5 * errors([64], f"domain.shape={shape}", "boundary.method=dummy", *SIN)[0]


def test_dummy_dirichlet_in_3d():
    e = errors([8, 16, 32], "boundary.method=dummy", *SIN3, dim=3)
    p = orders(e - mea_floor(3))
    assert np.all(p > 1.8), f"orders {p}, errors {e}"


MIXED_CONDITIONS = ('boundary.conditions.ymin={type="neumann"}', 'boundary.conditions.ymax={type="neumann", value="0"}')
PURE_NEUMANN = tuple(f'boundary.conditions.{p}={{type="neumann"}}' for p in ("xmin", "xmax", "ymin", "ymax"))
PERIODIC_X = ('problem.exact="sin(2*pi*x)*sin(pi*y)"', 'problem.source="-5*pi^2*sin(2*pi*x)*sin(pi*y)"',
              'boundary.periodic=["x"]')


@pytest.mark.parametrize("shape", ["box", "lshape"])
def test_mirror_images_on_planar_walls_converge_at_second_order(shape):
    e = errors([16, 32, 64], f"domain.shape={shape}", "boundary.method=ghost2", *SIN)
    p = orders(e - mea_floor())
    assert np.all(p > 1.9), f"{shape}: orders {p}, errors {e}"


def test_mirror_images_on_a_curved_wall_lose_order():
    # Images mirrored along the normal of a circle do not have the interior's density: the
    # measured order drops below 2 (1.69 then 1.38), and the tool shows it.
    e = errors([16, 32, 64], "domain.shape=disk", "boundary.method=ghost2", *SIN)
    p = orders(e - mea_floor())
    assert np.all((p > 1.0) & (p < 1.9)), f"orders {p}, errors {e}"


@pytest.mark.parametrize("method,lo,hi", [("ghost2", 1.9, 2.2), ("dummy", 1.9, 2.2),
                                          ("none", 0.8, 1.3), ("ghost1", 0.8, 1.3)])
def test_mixed_dirichlet_neumann(method, lo, hi):
    e = errors([16, 32, 64], f"boundary.method={method}", *MIXED, *MIXED_CONDITIONS)
    p = orders(e - (mea_floor() if lo > 1.5 else 0.0))
    assert np.all((p > lo) & (p < hi)), f"{method}: orders {p}, errors {e}"


@pytest.mark.parametrize("conditions", [(), MIXED_CONDITIONS], ids=["dirichlet", "mixed"])
def test_wall_and_mirror_particles_combined_overfill_the_wall_and_converge_at_first_order(conditions):
    # Wall particles plus images of the interior: the layer on the wall is extra volume that the
    # mirror images already account for, so the rows next to the wall lose consistency (measured
    # orders 0.77-0.95 at N = 16, 32, 64), and the combination is worse than the images alone.
    e = errors([16, 32, 64], "boundary.method=ghost12", *MIXED, *conditions)
    p = orders(e)
    assert np.all((p > 0.6) & (p < 1.3)), f"orders {p}, errors {e}"
    assert e[-1] > 5 * errors([64], "boundary.method=ghost2", *MIXED, *conditions)[0]


def test_pure_neumann_with_mirror_images():
    e, reports = [], []
    for n in (16, 32, 64):
        _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", "sph.laplacian=mea", "solver.rtol=1e-12",
                     "boundary.method=ghost2", *NEUMANN, *PURE_NEUMANN)
        assert s["ksp"]["converged"] and s["ksp"]["ksp_type"] == "cg"
        assert s["boundary"]["pure_neumann"] and s["boundary"]["symmetric"]
        e.append(s["error"]["l2"])
        reports.append(s["boundary"]["compatibility"])
    p = orders(np.array(e) - mea_floor())
    assert np.all(p > 1.9), f"orders {p}, errors {e}"
    assert all(c["compatible"] and c["mismatch_relative"] < 1e-10 for c in reports), reports


def test_incompatible_pure_neumann_data_is_reported_not_diverged():
    _, s = solve(MPI.COMM_SELF, "particles.n=[24,24]", "sph.laplacian=mea", "boundary.method=ghost2",
                 *NEUMANN, 'problem.source="1"', *PURE_NEUMANN)
    c = s["boundary"]["compatibility"]
    assert s["ksp"]["converged"]                   # least squares: the data were projected on the range
    assert not c["compatible"] and c["mismatch_relative"] > 0.9
    assert abs(c["source_integral"] - 1.0) < 1e-12 and abs(c["boundary_flux"]) < 1e-12


@pytest.mark.parametrize("method", ["dummy", "ghost2"])
def test_periodic_axis(method):
    e = errors([16, 32, 64], f"boundary.method={method}", *PERIODIC_X)
    p = orders(e - mea_floor())
    assert np.all(p > 1.9), f"{method}: orders {p}, errors {e}"


def test_fully_periodic_is_singular_and_solved():
    e = errors([16, 32, 64], 'problem.exact="sin(2*pi*x)*cos(2*pi*y)"', 'problem.source="-8*pi^2*sin(2*pi*x)*cos(2*pi*y)"',
               'boundary.periodic=["x", "y"]')
    p = orders(e - mea_floor())
    assert np.all(p > 1.9), f"orders {p}, errors {e}"


@pytest.mark.parametrize("method", ["none", "ghost1", "ghost2", "dummy"])
def test_3d_box_with_mixed_conditions(method):
    mixed3 = ('problem.exact="sin(pi*x)*cos(pi*y)*sin(pi*z)"', 'problem.source="-3*pi^2*sin(pi*x)*cos(pi*y)*sin(pi*z)"',
              *MIXED_CONDITIONS)
    e = errors([8, 16, 32], "domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", f"boundary.method={method}", *mixed3,
               dim=3)
    if method in ("ghost2", "dummy"):
        p = orders(e - mea_floor(3))
        assert np.all(p > 1.8), f"{method}: orders {p}, errors {e}"
    else:                       # truncated support: first order (1.1-1.4 measured at these sizes)
        p = orders(e)
        assert np.all((p > 0.8) & (p < 1.6)), f"{method}: orders {p}, errors {e}"


@pytest.mark.parametrize("method", ["ghost2", "ghost1"])
def test_ball_mirror_and_wall_particles(method):
    ball = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "domain.shape=ball", *SIN3[2:])
    e = errors([8, 16, 32], f"boundary.method={method}", *ball, dim=3)
    p = np.log2((e[0] - e[1]) / (e[1] - e[2]))
    assert p > (1.7 if method == "ghost2" else 1.2), f"{method}: order {p:.2f}, errors {e}"


def test_ball_dummy_dirichlet():
    # On the ball u is not an eigenfunction, so the lattice floor is not |1/kappa - 1|: the order
    # is observed from three successive differences instead, p = log2((e1 - e2) / (e2 - e3)).
    ball = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "domain.shape=ball", *SIN3[2:])
    e = errors([8, 16, 32], "boundary.method=dummy", *ball, dim=3)
    p = np.log2((e[0] - e[1]) / (e[1] - e[2]))
    assert 1.7 < p < 2.5, f"order {p:.2f}, errors {e}"


# --------------------------------------------------------------------------------------------
# Matrix properties the solver choice relies on, and rank independence
# --------------------------------------------------------------------------------------------


def _matrix(comm, *overrides):
    from sph_helpers import discretise
    from sphpoisson import solver
    d = discretise(comm, "particles.n=[20,20]", "sph.laplacian=mea", *overrides)
    s, part = d.system, d.particles.part
    return solver.create_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data), s


@pytest.mark.mpi
@pytest.mark.parametrize("overrides,symmetric", [
    (("boundary.method=ghost2", "particles.distribution=perturbed", "particles.eta=0.4999", *MIXED_CONDITIONS), True),
    (("boundary.method=ghost2", *PURE_NEUMANN), True),
    (("boundary.method=dummy", *PERIODIC_X[2:]), True),
    (("boundary.method=none",), True),
    (("boundary.method=dummy", *MIXED_CONDITIONS), False),
    (("boundary.method=ghost2", "domain.shape=disk"), False),
    (("boundary.method=ghost12", "particles.distribution=perturbed", "particles.eta=0.3"), True),
    (("boundary.method=ghost12", *MIXED_CONDITIONS), False),
], ids=["ghost2-mixed-perturbed", "ghost2-pure-neumann", "periodic", "none", "dummy-neumann", "ghost2-disk",
        "ghost12-dirichlet", "ghost12-mixed"])
def test_symmetry_claim_matches_the_matrix(comm, overrides, symmetric):
    A, s = _matrix(comm, *overrides)
    assert s.symmetric == symmetric
    assert A.isSymmetric(1e-12) == symmetric
    A.destroy()


_same_on_any_ranks = same_solution_on_any_ranks



@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("overrides", [
    ("boundary.method=ghost2", "particles.distribution=perturbed", "particles.eta=0.4999", *MIXED, *MIXED_CONDITIONS),
    ("boundary.method=dummy", "particles.distribution=perturbed", "particles.eta=0.3215", *MIXED, *MIXED_CONDITIONS),
    ("boundary.method=ghost1", *MIXED, *MIXED_CONDITIONS),
    ("boundary.method=none", "particles.distribution=chaotic", "sph.h_over_dx=2.0"),
    ("boundary.method=ghost2", *NEUMANN, *PURE_NEUMANN),
    ("boundary.method=dummy", *PERIODIC_X),
    ("boundary.method=ghost2", 'boundary.periodic=["x", "y"]', 'problem.exact="sin(2*pi*x)*cos(2*pi*y)"',
     'problem.source="-8*pi^2*sin(2*pi*x)*cos(2*pi*y)"'),
    ("domain.shape=lshape", "boundary.method=ghost2", "particles.distribution=perturbed", "particles.eta=0.3215"),
    ("domain.shape=disk", "boundary.method=ghost2"),
    ("domain.shape=disk", "boundary.method=dummy", "particles.distribution=chaotic", "sph.h_over_dx=2.0"),
    ("domain.shape=lshape", "boundary.method=dummy", *NEUMANN, 'boundary.conditions={}',
     'boundary.conditions.wall={type="neumann"}'),
], ids=["ghost2-mixed", "dummy-mixed", "ghost1-mixed", "none-chaotic", "pure-neumann", "periodic-x",
        "fully-periodic", "lshape-ghost2", "disk-ghost2", "disk-chaotic",
        "lshape-pure-neumann-pinned"])
def test_boundary_treatments_give_the_same_solution_on_any_number_of_ranks(comm, overrides):
    s = _same_on_any_ranks(comm, "particles.n=[28,24]", "sph.laplacian=mea", *overrides)
    assert s["ksp"]["converged"]


WALL_NEUMANN = ('boundary.conditions={}', 'boundary.conditions.wall={type="neumann"}')


@pytest.mark.parametrize("shape,method,lo", [("lshape", "dummy", 1.6), ("lshape", "ghost2", 1.5),
                                             ("disk", "ghost2", 0.8), ("box", "dummy", 1.9)])
def test_pure_neumann_on_any_domain(shape, method, lo):
    """Non-symmetric singular systems: the equation of unknown 0 is dropped and that unknown
    pinned; the solution (zero mean) still converges."""
    conditions = PURE_NEUMANN if shape == "box" else WALL_NEUMANN
    ns = [16, 32, 64]
    e = []
    for n in ns:
        _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", "sph.laplacian=mea", "solver.rtol=1e-12",
                     f"domain.shape={shape}", f"boundary.method={method}", *NEUMANN, *conditions)
        assert s["ksp"]["converged"] and s["boundary"]["pure_neumann"]
        symmetric = s["boundary"]["symmetric"]
        assert ("dropped_equation_residual_relative" in s["boundary"]["compatibility"]) == (not symmetric)
        e.append(s["error"]["l2"])
    p = -np.polyfit(np.log(ns), np.log(np.array(e) - (mea_floor() if shape == "box" else 0.0)), 1)[0]
    assert p > lo, f"{shape}/{method}: fitted order {p:.2f}, errors {e}"


def test_dummy_neumann_on_a_curved_wall_converges():
    """A dummy's value is the quadratic MLS value at its mirror point plus ``2 delta q``: no
    tangential offset survives, so a curved wall converges like the box (1.90 and 1.84
    measured; with the old nearest-particle rule the errors grew: 0.068, 0.065, 0.110)."""
    e = []
    for n in (16, 32, 64):
        _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", "sph.laplacian=mea", "domain.shape=disk",
                     "boundary.method=dummy", *NEUMANN, *WALL_NEUMANN)
        e.append(s["error"]["l2"])
    assert np.all(orders(np.array(e)) > 1.6), e


@pytest.mark.parametrize("shape", ["lshape", "disk"])
@pytest.mark.parametrize("method", ["none", "ghost1"])
def test_truncated_support_does_not_impose_neumann_data(shape, method):
    """``none`` does not impose Neumann data at all and ``ghost1`` extrapolates from one interior
    particle onto the wall: with a non-zero flux on the wall the error stalls at O(0.1-1)
    (0.43-0.67 measured).  The tool reports it; it does not hide it."""
    e = []
    for n in (16, 32, 64):
        _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", "sph.laplacian=mea", f"domain.shape={shape}",
                     f"boundary.method={method}", *NEUMANN, *WALL_NEUMANN)
        assert s["ksp"]["converged"]
        e.append(s["error"]["l2"])
    assert min(e) > 0.1 and e[2] > 0.5 * e[1], e


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_mls_interpolation_is_exact_for_quadratics_next_to_a_wall(dim):
    """The Neumann links' interpolant: exact for every quadratic at targets whose neighbours all
    lie on one side (a mirror point half a spacing from the wall), on disordered points."""
    from sphpoisson.boundary import mls_coefficients
    rng = np.random.default_rng(dim)
    n = {1: 40, 2: 20, 3: 10}[dim]
    dx = 1.0 / n
    cells = np.stack(np.meshgrid(*[np.arange(n)] * dim, indexing="ij"), -1).reshape(-1, dim)
    xs = (cells + 0.5 + rng.uniform(-0.49, 0.49, cells.shape)) * dx      # perturbed, inside [0, 1]^d
    targets = rng.uniform(0.2, 0.8, (30, dim))
    targets[:, 0] = rng.uniform(0.0, 1.5, 30) * dx                     # within 1.5 dx of x = 0
    idx, c = mls_coefficients(xs, targets, dx)
    y = rng.normal(size=(dim, dim))
    quad = lambda x: 1.0 + x @ np.arange(1, dim + 1) + np.einsum("na,ab,nb->n", x, y, x)  # noqa: E731
    assert np.max(np.abs((c * quad(xs)[idx]).sum(axis=1) - quad(targets))) < 1e-10
    # A smooth field: interpolation error O(dx^3).
    f = lambda x: np.sin(2 * x[:, 0]) * np.cos(x[:, -1])  # noqa: E731
    assert np.max(np.abs((c * f(xs)[idx]).sum(axis=1) - f(targets))) < 5 * dx ** 3


def test_mls_falls_back_to_linear_then_nearest():
    from sphpoisson.boundary import mls_coefficients
    dx = 0.1
    # Two rows of points: y^2 is not determined (no quadratic), a plane is.
    rows = np.array([[i * dx, j * dx] for i in range(10) for j in (0, 1)])
    idx, c = mls_coefficients(rows, np.array([[0.33, 0.02]]), dx)
    plane = lambda x: 2.0 + 3.0 * x[:, 0] - x[:, 1]  # noqa: E731
    assert abs((c * plane(rows)[idx]).sum() - plane(np.array([[0.33, 0.02]]))[0]) < 1e-12
    assert abs((c * (rows[:, 0] ** 2)[idx]).sum() - 0.33 ** 2) > 1e-6       # linear only
    lone = np.array([[0.0, 0.0], [5.0, 5.0]])                           # nothing within reach
    idx, c = mls_coefficients(lone, np.array([[0.05, 0.0]]), dx)
    assert idx[0, 0] == 0 and c[0, 0] == 1.0 and np.all(c[0, 1:] == 0.0)


def test_links_take_replace_concat_agree_with_a_dense_reference():
    from sphpoisson.boundary import Links
    rng = np.random.default_rng(3)
    n, n_unknowns, K = 30, 12, 4
    link = rng.integers(-1, n_unknowns, (n, K))
    scale = rng.normal(size=(n, K))
    links = Links.padded(link, scale, rng.normal(size=n))
    u = rng.normal(size=n_unknowns)

    def dense(lk):                        # u_j = sum_e scale_e u[link_e] + offset_j
        return lk.offset + np.bincount(lk.term_particle(), weights=lk.scale * u[lk.link], minlength=len(lk))

    want = links.offset + np.where(link >= 0, scale * u[np.maximum(link, 0)], 0.0).sum(axis=1)
    assert np.allclose(dense(links), want)
    idx = rng.permutation(n)[:17]
    assert np.allclose(dense(links.take(idx)), want[idx])
    other = Links(rng.integers(-1, n_unknowns, 5), rng.normal(size=5), rng.normal(size=5))
    rows = np.array([3, 0, 29, 11, 7])
    replaced = links.replaced(rows, other)
    expect = want.copy()
    expect[rows] = dense(other)
    assert np.allclose(dense(replaced), expect)
    both = Links.concat([links, other])
    assert np.allclose(dense(both), np.r_[want, dense(other)])
    assert np.array_equal(Links.interior(np.array([4, -1, 2])).own, [4, -1, 2])


NEUMANN_EXP = ('problem.exact="exp(x)*cos(2*y) + x*y"', 'problem.source="-3*exp(x)*cos(2*y)"',
               'boundary.conditions.ymin={type="neumann"}', 'boundary.conditions.xmax={type="neumann"}')


@pytest.mark.parametrize("laplacian", ["fatehi_manzari", "mea"])
def test_compact6_neumann_closure_beats_the_mls_links_on_the_lattice(laplacian):
    # Dummy walls, Neumann on y = 0 and x = 1: on this box the sixth-order one-sided closure
    # along the lattice lines is more accurate than the quadratic MLS links at every N (same
    # order: the interior's second order dominates).  Its gain depends on the box and the form
    # (0.73-6.2x measured, docs/results/boundary.md).
    ns = [16, 32, 64]
    mls = errors(ns, "boundary.method=dummy", f"sph.laplacian={laplacian}", *NEUMANN_EXP)
    c6 = errors(ns, "boundary.method=dummy", f"sph.laplacian={laplacian}", "boundary.neumann=compact6", *NEUMANN_EXP)
    assert np.all(c6 < 0.85 * mls), (c6, mls)
    if laplacian == "fatehi_manzari":
        assert np.all(orders(c6) > 1.9), orders(c6)


def test_compact6_needs_a_lattice():
    from sphpoisson.case import resolve
    from sphpoisson.errors import CaseError
    raw = {"problem": {"exact": "x", "source": "0"}, "boundary": {"neumann": "compact6"},
           "particles": {"distribution": "perturbed", "eta": 0.2, "n": 32}}
    with pytest.raises(CaseError, match="boundary.neumann: \"compact6\" closes lattice-aligned walls"):
        resolve(raw)


def test_a_treatment_added_by_one_class_and_its_register_line():
    """docs/results/boundary.md's worked example: the class and its register() line are all a new
    boundary.method needs; the case validates, the pipeline asks the object, info lists it."""
    from sphpoisson import boundary
    from sphpoisson.boundary.treatments import Dummy, dummy_layers

    class OneDummyLayer(Dummy):
        name = "dummy1"
        doc = "one fixed lattice layer outside the walls: the support is truncated beyond it"

        def layers(self, case, lattice, support_radius):
            return tuple(min(n, 1) for n in dummy_layers(case, lattice, support_radius))

    boundary.register(OneDummyLayer())
    try:
        assert "dummy1" in boundary.names()
        with pytest.raises(ValueError, match="registered twice"):
            boundary.register(OneDummyLayer())
        e = []
        for n in (16, 32):
            _, s = solve(MPI.COMM_SELF, f"particles.n=[{n},{n}]", "boundary.method=dummy1")
            assert s["boundary_layers"] == [1, 1] and s["n_boundary_particles"] == 4 * n + 4
            assert s["ksp"]["converged"] and s["ksp"]["ksp_type"] == "cg"
            e.append(s["error"]["l2"])
        assert np.allclose(e, [3.54e-02, 1.16e-02], rtol=0.01), e
    finally:
        boundary.REGISTRY.remove("dummy1")
