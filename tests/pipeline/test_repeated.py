"""Repeated solves (sphpoisson/pipeline/repeated.py, ``sphpoisson.Solver``): a solve of new data
on a kept matrix and preconditioner is the fresh solve's to rounding; a solve after particles
moved is the fresh solve's to the solver tolerance; what was kept is said; bad calls raise the
same CaseError on every rank.  Run as a user's script runs them: each rank passes its slice."""

import numpy as np
import pytest
from mpi4py import MPI

import sphpoisson
from sph_helpers import collective_assert
from sphpoisson.errors import CaseError
from sphpoisson.pipeline import repeated

pytestmark = pytest.mark.mpi

TIGHT = {"solver.rtol": 1e-12}


def _box(comm, n, neumann=False, seed=None):
    """This rank's slice of a box scene: lattice unknowns in the unit square (perturbed by
    ``seed``), three Dirichlet layers outside three walls and, with ``neumann``, Neumann wall
    particles on x = 1 (else Dirichlet layers there too).  Returns ``(points, volume, kind,
    normal)``."""
    dx = 1.0 / n
    c = (np.arange(-3, n + 3) + 0.5) * dx
    x = np.stack(np.meshgrid(c, c, indexing="ij"), axis=-1).reshape(-1, 2)
    outside = (x < 0).any(axis=1) | (x > 1).any(axis=1)
    if neumann:
        keep = ~(x[:, 0] > 1)
        x, outside = x[keep], outside[keep]
    kind = np.where(outside, 1, 0)
    if seed is not None:
        x = x + np.where(outside[:, None], 0.0, 0.3 * dx * np.random.default_rng(seed).uniform(-1, 1, x.shape))
    volume = np.full(len(x), dx * dx)
    normal = np.zeros_like(x)
    if neumann:
        wall = np.stack([np.ones(n), (np.arange(n) + 0.5) * dx], axis=1)
        x = np.concatenate([x, wall])
        kind = np.concatenate([kind, np.full(n, 2)])
        volume = np.concatenate([volume, np.full(n, 0.5 * dx * dx)])
        normal = np.concatenate([normal, np.tile([1.0, 0.0], (n, 1))])
    lo, hi = len(x) * comm.rank // comm.size, len(x) * (comm.rank + 1) // comm.size
    return x[lo:hi], volume[lo:hi], kind[lo:hi], normal[lo:hi]


def _data(x, k):
    """A manufactured solution of mode ``k``: ``(source, exact, flux through x = 1)``."""
    u = np.sin(k * np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]) + x[:, 0] * x[:, 1]
    f = -(k * k + 1) * np.pi ** 2 * (u - x[:, 0] * x[:, 1])
    dudx = k * np.pi * np.cos(k * np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]) + x[:, 1]
    return f, u, dudx


def _by_id(comm, result):
    """The solution of every particle in the order of their global ids, on every rank.  Collective."""
    ids = np.concatenate(comm.allgather(result["global_id"]))
    u = np.concatenate(comm.allgather(result["u"]))
    return u[np.argsort(ids, kind="stable")]


@pytest.mark.parametrize("laplacian, neumann", [("mcg", False), ("fatehi_manzari", True), ("gmls", True)])
def test_a_solve_of_new_data_is_the_fresh_solve_to_rounding(comm, laplacian, neumann):
    x, volume, kind, normal = _box(comm, 24, neumann=neumann, seed=3)
    options = {"sph.laplacian": laplacian, **TIGHT}
    with sphpoisson.Solver(x, volume, kind=kind, normal=normal if neumann else None, options=options,
                           comm=comm) as s:
        for k, expected in ((1, "built"), (3, "kept"), (2, "kept")):
            f, u, dudx = _data(x, k)
            flux = dudx if neumann else None
            r = s.solve(f, value=u, flux=flux, exact=u)
            fresh = sphpoisson.solve(x, volume, f, kind=kind, value=u, flux=flux, exact=u,
                                     normal=normal if neumann else None, options=options, comm=comm)
            diff = np.max(np.abs(_by_id(comm, r) - _by_id(comm, fresh)))
            scale = np.max(np.abs(_by_id(comm, fresh)))
            collective_assert(comm, diff <= 1e-10 * scale, f"k = {k}: |u - u_fresh| = {diff:.2e}")
            collective_assert(comm, r.summary["error"]["l2"] == pytest.approx(fresh.summary["error"]["l2"], rel=1e-8))
            collective_assert(comm, r.summary["ksp"]["iterations"] == fresh.summary["ksp"]["iterations"])
            collective_assert(comm, r.summary["repeated"]["preconditioner"] == expected, r.summary["repeated"])
            collective_assert(comm, r.summary["repeated"]["solve"] == {1: 1, 3: 2, 2: 3}[k])
        if laplacian == "gmls":
            collective_assert(comm, r.summary["error"]["l2"] < 1e-3, r.summary["error"])


def test_without_exact_solution_the_dirichlet_values_are_given_and_no_error_is_reported(comm):
    x, volume, kind, _ = _box(comm, 16)
    f, u, _ = _data(x, 1)
    with sphpoisson.Solver(x, volume, kind=kind, comm=comm) as s:
        r = s.solve(f, value=u)
        fresh = sphpoisson.solve(x, volume, f, kind=kind, value=u, comm=comm)
    collective_assert(comm, r.summary["error"] is None and not r.summary["exact_solution"])
    diff = np.max(np.abs(_by_id(comm, r) - _by_id(comm, fresh)))
    collective_assert(comm, diff <= 1e-12 * np.max(np.abs(_by_id(comm, fresh))), diff)


@pytest.mark.parametrize("case, overrides", [
    ("boundary_mixed.toml", ["particles.n=[20,20]"]),
    ("boundary_neumann.toml", ["particles.n=[20,20]"]),
    ("gmls.toml", ["particles.n=[20,20]", 'boundary.conditions.xmax={type="neumann"}']),
])
def test_a_case_solver_takes_new_expressions_as_a_run_of_the_case_would(comm, case, overrides):
    import os
    from conftest import ROOT
    path = os.path.join(ROOT, "cases", case)
    exact = "cos(2*pi*x)*cos(pi*y) + x*y"
    source = "-5*pi^2*cos(2*pi*x)*cos(pi*y)"
    s = sphpoisson.Solver.from_case(path, comm=comm, overrides=overrides + ["solver.rtol=1e-12"])
    try:
        first = s.solve()
        again = s.solve(source=source, exact=exact)
    finally:
        s.close()
    fresh = sphpoisson.run(path, comm=comm, overrides=overrides + ["solver.rtol=1e-12", f'problem.exact="{exact}"',
                                                                   f'problem.source="{source}"'])
    own = sphpoisson.run(path, comm=comm, overrides=overrides + ["solver.rtol=1e-12"])
    for a, b in ((first, own), (again, fresh)):
        collective_assert(comm, a.summary["error"]["l2"] == pytest.approx(b.summary["error"]["l2"], rel=1e-8),
                          (a.summary["error"], b.summary["error"]))
        diff = np.max(np.abs(_by_id(comm, a) - _by_id(comm, b)))
        collective_assert(comm, diff <= 1e-9 * np.max(np.abs(_by_id(comm, b))), diff)
        collective_assert(comm, a.summary["boundary"].get("compatibility") == pytest.approx(
            b.summary["boundary"].get("compatibility")) if "compatibility" in b.summary["boundary"] else True)
    collective_assert(comm, again.summary["case"]["problem"] == {"exact": exact, "source": source})


def test_after_particles_moved_the_solve_is_the_fresh_solve_to_the_tolerance(comm, monkeypatch):
    monkeypatch.setattr(repeated, "MAX_REUSE", 2)
    n = 24
    x, volume, kind, _ = _box(comm, n)
    inner = kind == 0

    def moved(p):
        v = np.stack([np.sin(np.pi * p[:, 0]) ** 2 * np.sin(2 * np.pi * p[:, 1]),
                      -np.sin(2 * np.pi * p[:, 0]) * np.sin(np.pi * p[:, 1]) ** 2], axis=1)
        return p + 0.02 / n * v * inner[:, None]

    rtol = 1e-10
    options = {"solver.rtol": rtol}
    kept = []
    with sphpoisson.Solver(x, volume, kind=kind, options=options, comm=comm) as s:
        f, u, _ = _data(x, 1)
        s.solve(f, value=u, exact=u)
        for step in range(4):
            x = moved(x)
            s.update(x)
            f, u, _ = _data(x, 1)
            r = s.solve(f, value=u, exact=u)
            fresh = sphpoisson.solve(x, volume, f, kind=kind, value=u, exact=u, options=options, comm=comm)
            kept.append(r.summary["repeated"]["preconditioner"])
            a, b = _by_id(comm, r), _by_id(comm, fresh)
            collective_assert(comm, np.max(np.abs(a - b)) <= 1e3 * rtol * np.max(np.abs(b)), np.max(np.abs(a - b)))
            collective_assert(comm, abs(r.summary["error"]["l2"] - fresh.summary["error"]["l2"]) <= 1e-8)
            collective_assert(comm, r.summary["ksp"]["converged"] and r.summary["repeated"]["partition"] == "kept")
            collective_assert(comm, r.summary["repeated"]["update"] == step + 1)
    # Reused for MAX_REUSE updates, then built again.
    collective_assert(comm, kept == ["reused", "reused", "built", "reused"], kept)


def test_a_halo_that_outgrew_its_partition_has_the_particles_partitioned_again(comm, monkeypatch):
    monkeypatch.setattr(repeated, "HALO_GROWTH", 0.5)           # any halo has outgrown half of itself
    x, volume, kind, _ = _box(comm, 16)
    f, u, _ = _data(x, 1)
    with sphpoisson.Solver(x, volume, kind=kind, options=TIGHT, comm=comm) as s:
        s.solve(f, value=u, exact=u)
        s.update(x)
        r = s.solve(f, value=u, exact=u)
    fresh = sphpoisson.solve(x, volume, f, kind=kind, value=u, exact=u, options=TIGHT, comm=comm)
    grown = comm.Get_size() > 1        # one rank holds no halo: nothing to outgrow
    collective_assert(comm, r.summary["repeated"]["partition"] == ("new" if grown else "kept"), r.summary["repeated"])
    diff = np.max(np.abs(_by_id(comm, r) - _by_id(comm, fresh)))
    collective_assert(comm, diff <= 1e-9 * np.max(np.abs(_by_id(comm, fresh))), diff)


def test_bad_calls_raise_the_same_case_error_on_every_rank(comm):
    x, volume, kind, _ = _box(comm, 12)
    s = sphpoisson.Solver(x, volume, kind=kind, comm=comm)
    messages = []
    short = x[:-1] if comm.rank == comm.size - 1 else x      # one rank's call is bad
    for call in (lambda: s.update(short), lambda: s.solve(np.zeros(len(short)), value=np.zeros(len(x))),
                 lambda: s.update(x + np.where(comm.rank == 0, np.nan, 0.0))):
        with pytest.raises(CaseError) as err:
            call()
        messages.append(str(err.value))
    s.close()
    with pytest.raises(CaseError, match="closed"):
        s.solve(np.zeros(len(x)))
    collective_assert(comm, all(comm.allgather(m) == [m] * comm.size for m in messages), messages)
    collective_assert(comm, "points: update takes the new positions" in messages[0], messages)
    collective_assert(comm, messages[1].startswith("source: expected one value for each"), messages)
    collective_assert(comm, "not a finite position" in messages[2], messages)
    lattice = sphpoisson.Solver.from_case({"particles": {"n": [8, 8]}, "problem": {"exact": "x", "source": "0"}},
                                          comm=comm)
    with pytest.raises(CaseError, match="a case's lattice is regenerated"):
        lattice.update(np.zeros((1, 2)))
    with pytest.raises(CaseError, match="takes an expression"):
        lattice.solve(source=np.zeros(3))
    lattice.close()


def test_krylov_reuse_keeps_the_preconditioner_and_solves_the_new_operator(comm):
    """solver.Krylov: ``reuse=True`` sets up nothing and the solve is the new matrix's."""
    from sphpoisson import solver
    n_local = 50
    n = comm.allreduce(n_local)
    row0 = comm.exscan(n_local) or 0

    def laplacian_1d(shift):
        rows = np.arange(row0, row0 + n_local)
        cols = np.stack([rows - 1, rows, rows + 1], axis=1)
        vals = np.tile([-1.0, 2.0 + shift, -1.0], (n_local, 1))
        ok = (cols >= 0) & (cols < n)
        indptr = np.concatenate([[0], np.cumsum(ok.sum(axis=1))]).astype(np.int64)
        return solver.create_matrix(comm, n_local, n, indptr, cols[ok].astype(np.int32), vals[ok])

    case = {"pc_type": "hypre", "rtol": 1e-12, "atol": 0.0, "max_it": 200}
    b = solver.vector(comm, np.ones(n_local), n)
    with solver.Krylov(comm, case, symmetric=True, prefix="krylov_test_") as k:
        k.set_operator(laplacian_1d(0.0), own_matrix=True)
        u0, i0 = k.solve(b)
        k.set_operator(laplacian_1d(0.5), reuse=True, own_matrix=True)
        u1, i1 = k.solve(b)
        k.rebuild()
        u2, i2 = k.solve(b)
    b.destroy()
    collective_assert(comm, i0["converged"] and i1["converged"] and i2["converged"], (i0, i1, i2))
    gap = comm.allreduce(float(np.max(np.abs(u1 - u2))), op=MPI.MAX)
    moved = comm.allreduce(float(np.max(np.abs(u1 - u0))), op=MPI.MAX)
    collective_assert(comm, gap < 1e-9 * np.max(np.abs(u2)) and moved > 1e-3, (gap, moved))
    collective_assert(comm, i1["true_residual_relative"] <= 1e-12 and i2["iterations"] <= i1["iterations"], (i1, i2))
