"""The pair-once assembly against a slow row-by-row reference (scipy.sparse from pair_chunks).

The fast path (:func:`sphpoisson.assembly.assemble_rows`) visits every unordered pair once,
shares the pair weight between both rows and writes sorted CSR rows chunk by chunk; the
reference visits every ordered pair (row, neighbour) and lets scipy sum and sort.  Both must
give the same rows to round-off on any particle set, any chunk size and any rank count.
"""

import os

import numpy as np
import pytest
import scipy.sparse as sp
from mpi4py import MPI

import sph_helpers  # noqa: F401  (initialises petsc4py)
from conftest import ROOT
from sph_helpers import case_with
from sphpoisson import assembly, laplacians, solver
from sphpoisson.laplacians import fatehi_manzari, renormalized
from sphpoisson.neighbours import CoincidentParticles, pair_chunks
from sphpoisson.particles import INTERIOR, Particles
from sphpoisson.pipeline import discretise_sph
from sphpoisson.timing import StageTimer


def reference_rows(held, unknown, boundary_value, rows, row0, n_global, kernel, h, sph, source):
    """CSR (scipy, canonical), rhs and neighbour counts, one ordered pair at a time."""
    form = sph["laplacian"]
    m = len(rows)
    vol_i = held.volume[rows]
    if laplacians.kind(form) == "renormalized":      # the source divided by s_i (row by row here)
        source = source / renormalized.renormalisation(held, rows, kernel, h, sph)[0]
    rhs = -vol_i * source
    neighbours = np.zeros(m, dtype=np.int64)
    ri, cj, vals = [], [], []
    # Row-dependent forms: tensors from every row's full neighbourhood (the operators path).
    tensors = moment = None
    if form == "fatehi_manzari":
        tensors = fatehi_manzari.fm_tensors(held, rows, kernel, h)
    elif laplacians.kind(form) == "corrected":
        moment = laplacians.row_form(form)(kernel, h, sph)
        g, bad = moment.row_coefficients(held, rows)
    for start, i, j, r in pair_chunks(held.x[rows], held.x, kernel.support * h, 64):
        other = j != rows[start + i]
        i, j, r = i[other], j[other], r[other]
        w = laplacians.weights(form, kernel, r, h, held.volume[j], sph)    # fallback of corrected forms
        if tensors is not None:
            e = [(held.x[rows[start + i], k] - held.x[j, k]) / r for k in range(held.x.shape[1])]
            fm = tensors.weights(start + i, r, e, kernel.dW(r, h), held.volume[j])
            w = np.where(tensors.fallback[start + i], w, fm)
        elif moment is not None:
            xi = [held.x[j, k] - held.x[rows[start + i], k] for k in range(held.x.shape[1])]
            mw = moment.pair_weights([g[start + i, c] for c in range(g.shape[1])], r, xi, held.volume[j])
            w = np.where(bad[start + i], w, mw)
        a = w * vol_i[start + i]
        row = start + i
        neighbours += np.bincount(row, minlength=m)
        inner = unknown[j] >= 0
        ri += [row[inner], row]
        cj += [unknown[j][inner], row0 + row]
        vals += [-a[inner], a]                          # coupling, and its share of the diagonal
        np.add.at(rhs, row[~inner], a[~inner] * boundary_value[j[~inner]])
    # Every row has its diagonal entry, even a lone particle's (zero).
    ri.append(np.arange(m))
    cj.append(row0 + np.arange(m))
    vals.append(np.zeros(m))
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(ri), np.concatenate(cj))), shape=(m, n_global))
    A.sum_duplicates()
    A.sort_indices()
    return A, rhs, neighbours


def _assembled(comm, *overrides, chunks=(None,), engine="numpy"):
    """Run the SPH discretisation, keeping the arguments the pipeline gives assemble_rows; then
    assemble again from them with ``engine`` at each chunk size."""
    seen = {}
    original = assembly.assemble_rows

    def spy(*args, **kwargs):
        seen["args"], seen["form"] = args, kwargs.get("form")
        return original(*args, **kwargs)

    assembly.assemble_rows = spy
    try:
        discretise_sph(comm, case_with(*overrides), StageTimer())
    finally:
        assembly.assemble_rows = original
    args, form = seen["args"], seen["form"]
    # A row-dependent form keeps state from its first pass: a fresh one per assembly.
    fresh = (lambda: None) if form is None else (lambda: type(form)(*args[6:9]))
    return args, [original(*args, chunk=c, form=fresh(), engine=engine) for c in chunks]


def _is_canonical(rows, n_global):
    """Sorted, duplicate-free columns in every row (what PETSc's arrays constructor wants)."""
    ip, ix = np.asarray(rows.indptr), np.asarray(rows.indices)
    step = np.diff(ix)
    within = np.ones(len(step), dtype=bool)
    starts = ip[1:-1]
    within[starts[(starts > 0) & (starts <= len(step))] - 1] = False
    return bool(np.all(step[within] > 0)) and (len(ix) == 0 or (ix.min() >= 0 and ix.max() < n_global))


def _compare(args, fast):
    A, rhs, neighbours = reference_rows(*args)
    n_global = args[5]
    B = sp.csr_matrix((fast.data, fast.indices, fast.indptr), shape=A.shape)
    scale = max(abs(A).max(), 1e-300) if A.nnz else 1.0
    # Corrected forms solve a small system per row, summed in another order here: round-off
    # amplified by its conditioning (up to batched.SINGULAR_CONDITION; 2e-12 measured on the
    # chaotic h = 0.8 dx set).
    rtol = 1e-10 if laplacians.kind(args[8]["laplacian"]) == "corrected" else 1e-12
    return (_is_canonical(fast, n_global)
            and np.array_equal(A.indptr, B.indptr) and np.array_equal(A.indices, B.indices)
            and np.max(np.abs(A.data - B.data), initial=0.0) <= rtol * scale
            and np.max(np.abs(rhs - fast.rhs), initial=0.0) <= rtol * max(np.abs(rhs).max(initial=0.0), 1e-300)
            and np.array_equal(neighbours, fast.neighbours)
            and fast.indices.dtype == np.int32 and len(fast.rhs) == len(args[3]))


CASES = {
    "perturbed-mcg": ("particles.n=[23,19]", "particles.distribution=perturbed", "particles.eta=0.4999"),
    "chaotic-mea": ("particles.n=[23,19]", "particles.distribution=chaotic", "sph.laplacian=mea"),
    "chaotic-mcg-h2": ("particles.n=[21,21]", "particles.distribution=chaotic", "sph.h_over_dx=2.0"),
    "uniform-mcg": ("particles.n=[30,30]",),
    # A form that is not SPD: both pair weights are evaluated, not shared.
    "perturbed-second-derivative": ("particles.n=[20,20]", "particles.distribution=perturbed",
                                    "particles.eta=0.3", "sph.laplacian=second_derivative"),
    "disk-ghost2": ("particles.n=[24,24]", "domain.shape=disk", "boundary.method=ghost2",
                    "particles.distribution=perturbed", "particles.eta=0.3215"),
    # Fatehi-Manzari: weights from both rows' tensors, moments summed over pairs seen once.
    "perturbed-fatehi-manzari": ("particles.n=[23,19]", "particles.distribution=perturbed", "particles.eta=0.4999",
                                 "sph.laplacian=fatehi_manzari"),
    "chaotic-fatehi-manzari-h2": ("particles.n=[21,21]", "particles.distribution=chaotic", "sph.h_over_dx=2.0",
                                  "sph.laplacian=fatehi_manzari"),
    # h = 0.8 dx on a chaotic set: some rows' systems are singular and take MCG's weights.
    "chaotic-fatehi-manzari-fallback": ("particles.n=[20,20]", "particles.distribution=chaotic", "sph.h_over_dx=0.8",
                                        "sph.laplacian=fatehi_manzari"),
    "disk-ghost2-fatehi-manzari": ("particles.n=[24,24]", "domain.shape=disk", "boundary.method=ghost2",
                                   "particles.distribution=perturbed", "particles.eta=0.4999",
                                   "sph.laplacian=fatehi_manzari"),
    "3d-fatehi-manzari": ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[8,7,9]",
                          "particles.distribution=perturbed", "particles.eta=0.4999", 'problem.exact="x*y*z"',
                          'problem.source="0"', "sph.laplacian=fatehi_manzari"),
    # 1D: the compiled moments' general loop (2D and 3D have theirs unrolled).
    "1d-fatehi-manzari": ("domain.dim=1", "domain.box=[[0,1]]", "particles.n=[41]",
                          "particles.distribution=perturbed", "particles.eta=0.4999", 'problem.exact="x"',
                          'problem.source="0"', "sph.laplacian=fatehi_manzari"),
    "perturbed-renormalized": ("particles.n=[23,19]", "particles.distribution=perturbed", "particles.eta=0.4999",
                               "sph.laplacian=renormalized"),
    # The moment-system forms (sphpoisson/laplacians/moment_systems.py), 2D and 3D.
    "perturbed-fpm": ("particles.n=[17,15]", "particles.distribution=perturbed", "particles.eta=0.4999",
                      "sph.laplacian=fpm"),
    "chaotic-cspm": ("particles.n=[17,15]", "particles.distribution=chaotic", "sph.h_over_dx=2.0", "sph.laplacian=cspm"),
    "perturbed-inverse-kernel": ("particles.n=[17,15]", "particles.distribution=perturbed", "particles.eta=0.4999",
                                 "sph.laplacian=inverse_kernel"),
    "3d-fpm": ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[6,7,6]",
               "particles.distribution=perturbed", "particles.eta=0.4999", 'problem.exact="x*y*z"',
               'problem.source="0"', "sph.laplacian=fpm"),
    "3d-chaotic": ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[8,7,9]",
                   "particles.distribution=chaotic", 'problem.exact="x*y*z"', 'problem.source="0"'),
}


@pytest.mark.mpi
@pytest.mark.parametrize("engine", assembly.ENGINES)
@pytest.mark.parametrize("name", list(CASES))
def test_fast_assembly_matches_the_pairwise_reference(comm, name, engine):
    # Small chunks exercise the couplings carried between chunks and blocks that straddle the
    # halo copies and boundary particles.
    args, results = _assembled(comm, *CASES[name], chunks=(None, 37, 200), engine=engine)
    ok = all(_compare(args, r) for r in results)
    assert comm.allreduce(ok, op=MPI.LAND), f"{name}: fast assembly differs from the reference"


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["perturbed-fatehi-manzari", "disk-ghost2-fatehi-manzari", "3d-fatehi-manzari",
                                  "perturbed-renormalized", "perturbed-fpm"])
def test_rows_counted_from_kept_pairs_are_those_of_the_counting_search(comm, name):
    """A form that keeps its pairs (``keeps_pairs``) has its rows' lengths counted from them
    (``compiled.count_pairs``), not by a counting pass of the search: the same rows, bit for bit,
    as with the counting pass, at the default chunk and a small one."""
    args, _ = _assembled(comm, *CASES[name], engine="compiled")
    ok = True
    for chunk in (None, 37):
        replayed = laplacians.assembly_form(args[8]["laplacian"], *args[6:9])
        counted = laplacians.assembly_form(args[8]["laplacian"], *args[6:9])
        assert replayed.keeps_pairs
        counted.keeps_pairs = False
        a = assembly.assemble_rows(*args, chunk=chunk, form=replayed, engine="compiled")
        b = assembly.assemble_rows(*args, chunk=chunk, form=counted, engine="compiled")
        ok &= all(np.array_equal(getattr(a, k), getattr(b, k))
                  for k in ("indptr", "indices", "data", "rhs", "neighbours"))
    assert comm.allreduce(ok, op=MPI.LAND), f"{name}: the replayed count changes the rows"


@pytest.mark.mpi
def test_compiled_rows_agree_at_any_chunk_size_in_3d(comm):
    """The compiled engine's default chunk follows the pairs per particle (about 6,700 particles in
    3D at h = 1.3 dx, for memory, where 2D keeps 16,384): the rows have the same entries at any
    chunk size, and the same values but for the order of the diagonal's sums."""
    cube = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[22,21,20]",
            'problem.exact="x*y*z"', 'problem.source="0"', "particles.distribution=perturbed", "particles.eta=0.3")
    _, results = _assembled(comm, *cube, chunks=(None, 16384, 57), engine="compiled")
    first = results[0]
    for other in results[1:]:
        assert np.array_equal(first.indptr, other.indptr) and np.array_equal(first.indices, other.indices)
        np.testing.assert_allclose(other.data, first.data, rtol=0, atol=1e-13 * np.max(np.abs(first.data)))
        np.testing.assert_allclose(other.rhs, first.rhs, rtol=0, atol=1e-13 * np.max(np.abs(first.rhs)))


@pytest.mark.mpi
@pytest.mark.parametrize("name", ["cube", "uniform-mcg", "perturbed-mcg", "chaotic-mcg-h2"])
def test_upper_rows_are_the_upper_triangle_of_the_whole_rows(comm, name):
    """``upper=True``: the compiled engine writes only the entries at or above each row's diagonal,
    exactly those of its whole rows (same pairs, same order: the same bits), right-hand side and
    diagonal included; the numpy engine's cut of its own rows agrees to round-off; ``nnz``, summed
    over the ranks, counts the whole matrix."""
    cube = ("domain.dim=3", "domain.box=[[0,1],[0,1],[0,1]]", "particles.n=[13,12,11]",
            'problem.exact="x*y*z"', 'problem.source="0"', "particles.distribution=perturbed", "particles.eta=0.3")
    args, (whole,) = _assembled(comm, *(cube if name == "cube" else CASES[name]), engine="compiled")
    form = laplacians.PairForm(*args[6:9])
    upper = assembly.assemble_rows(*args, form=form, engine="compiled", upper=True)
    row0 = args[4]
    ip, ix, dv = assembly.upper_triangle(whole.indptr, whole.indices.astype(np.int64), whole.data, row0)    # a copy
    assert upper.upper and np.array_equal(upper.indptr, ip) and np.array_equal(upper.indices, ix)
    assert np.array_equal(upper.data, dv) and np.array_equal(upper.rhs, whole.rhs)
    assert comm.allreduce(upper.nnz) == comm.allreduce(whole.nnz)          # the whole matrix's, summed
    assert np.array_equal(upper.neighbours, whole.neighbours)
    reference = assembly.assemble_rows(*args, form=laplacians.PairForm(*args[6:9]), engine="numpy", upper=True)
    assert np.array_equal(reference.indptr, upper.indptr) and np.array_equal(reference.indices, upper.indices)
    np.testing.assert_allclose(reference.data, upper.data, rtol=0, atol=1e-12 * np.max(np.abs(upper.data)))


@pytest.mark.mpi
def test_search_time_is_reported_and_rows_are_sorted_for_petsc(comm):
    args, (rows,) = _assembled(comm, "particles.n=[16,16]")
    assert rows.search_seconds > 0.0
    assert _is_canonical(rows, args[5])


def _tiny(x):
    n = len(x)
    p = Particles(np.asarray(x, dtype=float), np.full(n, 0.01), np.full(n, INTERIOR, np.int8),
                  np.arange(n, dtype=np.int64))
    return p, np.arange(n, dtype=np.int64)


@pytest.mark.parametrize("engine", assembly.ENGINES)
def test_coincident_particles_raise(engine):
    from sphpoisson import kernels
    held, unknown = _tiny([[0.0, 0.0], [0.05, 0.0], [0.05, 0.0], [0.1, 0.1]])
    k = kernels.get("cubic_spline", 2)
    with pytest.raises(CoincidentParticles):
        assembly.assemble_rows(held, unknown, np.zeros(4), np.arange(4), 0, 4, k, 0.1,
                               {"laplacian": "mcg", "regularization": 0.01}, np.zeros(4), engine=engine,
                               form=laplacians.PairForm(k, 0.1, {"laplacian": "mcg", "regularization": 0.01}))


def test_rows_must_be_the_owned_unknowns_in_order():
    from sphpoisson import kernels
    held, unknown = _tiny([[0.0, 0.0], [0.05, 0.0], [0.1, 0.1]])
    k = kernels.get("cubic_spline", 2)
    sph = {"laplacian": "mcg", "regularization": 0.01}
    with pytest.raises(ValueError):
        assembly.assemble_rows(held, unknown, np.zeros(3), np.array([1, 0, 2]), 0, 3, k, 0.1, sph, np.zeros(3),
                               form=laplacians.PairForm(k, 0.1, sph))


@pytest.mark.parametrize("engine", assembly.ENGINES)
def test_no_rows_gives_an_empty_matrix(engine):
    from sphpoisson import kernels
    held, _ = _tiny([[0.0, 0.0], [0.05, 0.0]])
    k = kernels.get("cubic_spline", 2)
    r = assembly.assemble_rows(held, np.array([-1, -1]), np.ones(2), np.empty(0, np.int64), 0, 0, k, 0.1,
                               {"laplacian": "mcg", "regularization": 0.01}, np.zeros(0), engine=engine,
                               form=laplacians.PairForm(k, 0.1, {"laplacian": "mcg", "regularization": 0.01}))
    assert r.nnz == 0 and len(r.indptr) == 1 and len(r.rhs) == 0


def test_an_unknown_engine_is_named():
    from sphpoisson import kernels
    held, unknown = _tiny([[0.0, 0.0], [0.05, 0.0]])
    with pytest.raises(ValueError, match="unknown engine 'fortran'; choose one of compiled, numpy"):
        assembly.assemble_rows(held, unknown, np.zeros(2), np.arange(2), 0, 2, kernels.get("cubic_spline", 2), 0.1,
                               {"laplacian": "mcg", "regularization": 0.01}, np.zeros(2), engine="fortran",
                               form=laplacians.PairForm(kernels.get("cubic_spline", 2), 0.1,
                                                        {"laplacian": "mcg", "regularization": 0.01}))


def _uneven_set(sph):
    """300 interior particles at random, uneven volumes, 60 boundary particles around a corner,
    kinds interleaved in held order: the arguments of assemble_rows."""
    from sphpoisson import kernels
    from sphpoisson.particles import DUMMY, uniform01
    n, nb = 300, 60
    x = uniform01(9, np.arange(n + nb, dtype=np.int64), 2)
    x[n:] = x[n:] * 0.1 - 0.05                       # boundary particles around one corner
    vol = 1.0 / n * (0.5 + uniform01(10, np.arange(n + nb, dtype=np.int64), 1)[:, 0])
    kind = np.r_[np.full(n, INTERIOR), np.full(nb, DUMMY)].astype(np.int8)
    order = np.random.default_rng(1).permutation(n + nb)          # interleave kinds in held order
    held = Particles(x[order], vol[order], kind[order], order.astype(np.int64))
    unknown = np.full(n + nb, -1, dtype=np.int64)
    inner = np.flatnonzero(held.kind == INTERIOR)
    unknown[inner] = np.arange(n)
    bvalue = np.where(unknown < 0, np.sin(7 * held.x[:, 0]), 0.0)
    k = kernels.get("cubic_spline", 2)
    h = 1.3 / np.sqrt(n)
    f = np.cos(held.x[inner, 1])
    return (held, unknown, bvalue, inner, 0, n, k, h, sph, f)


@pytest.mark.parametrize("engine", assembly.ENGINES)
@pytest.mark.parametrize("symmetric", [True, False])
@pytest.mark.parametrize("chunk", [None, 16, 90])
def test_uneven_volumes_and_a_form_that_is_not_pair_symmetric(symmetric, chunk, engine):
    """Rows get ``V_i w(r, V_j)``: with uneven volumes and ``w`` not linear in ``V_j`` the two
    rows of a pair differ, so a non-symmetric form must evaluate both (a symmetric one shares)."""

    def weird(kernel, r, h, vol_j, params):
        return -vol_j ** (1.0 if symmetric else 2.0) * kernel.dW(r, h) / r

    with laplacians.REGISTRY.temporary("test_form", laplacians.LaplacianSpec("test_form", weird, symmetric, "")):
        args = _uneven_set({"laplacian": "test_form", "regularization": 0.01})
        n = args[5]
        fast = assembly.assemble_rows(*args, chunk=chunk, form=laplacians.PairForm(*args[6:9]), engine=engine)
        assert fast.symmetric == symmetric
        assert _compare(args, fast)
        A = sp.csr_matrix((fast.data, fast.indices, fast.indptr), shape=(n, n))
        assert (abs(A - A.T).max() <= 1e-12 * abs(A).max()) == symmetric


@pytest.mark.parametrize("engine", assembly.ENGINES)
@pytest.mark.parametrize("chunk", [None, 16, 90])
def test_fatehi_manzari_rows_with_uneven_volumes(chunk, engine):
    """The moments of both rows of a pair take the other particle's volume (no shared products)."""
    args = _uneven_set({"laplacian": "fatehi_manzari", "regularization": 0.01})
    fast = assembly.assemble_rows(*args, chunk=chunk, form=fatehi_manzari.FatehiManzariForm(*args[6:9]), engine=engine)
    assert not fast.symmetric
    assert _compare(args, fast)


@pytest.mark.mpi
@pytest.mark.parametrize("path, sets", [
    ("poisson2d.toml", ["particles.n=[30,30]"]),
    ("poisson2d.toml", ["particles.n=[30,30]", "particles.distribution=perturbed", "particles.eta=0.4999",
                        "sph.laplacian=fatehi_manzari"]),
    ("poisson2d.toml", ["particles.n=[30,30]", "particles.distribution=chaotic", "sph.h_over_dx=2.0",
                        "sph.laplacian=fpm", "boundary.method=ghost2"]),
    ("poisson2d.toml", ["particles.n=[30,30]", "boundary.periodic=['x']", "particles.distribution=perturbed",
                        "particles.eta=0.3", "sph.laplacian=mea"]),
    ("ball.toml", ["particles.n=[12,12,12]", "particles.distribution=perturbed", "particles.eta=0.4"]),
], ids=["lattice", "fm-eta0.4999", "fpm-chaotic-ghost2", "periodic-mea", "ball-3d"])
@pytest.mark.parametrize("engine", assembly.ENGINES)
def test_the_assembly_sums_the_consistency_moments_of_an_operator_pass(comm, path, sets, engine):
    # The consistency diagnostics take their kernel moments from the assembly's pair-once pass;
    # they must be those of the separate full-neighbourhood pass of sphpoisson.operators.
    from sphpoisson import operators, pipeline
    from sphpoisson.case import load_case
    from sphpoisson.timing import StageTimer
    case = load_case(os.path.join(ROOT, "cases", path), sets + [f"sph.engine={engine}"])
    d = pipeline.discretise_sph(comm, case, StageTimer())
    rows = np.flatnonzero(d.particles.part.unknown >= 0)
    _, ref, _ = operators.evaluate(d.particles.held.particles, rows, d.particles.kernel, d.particles.h, case["sph"],
                                   [], None, None)
    got = d.system.moments
    # M comes as its distinct components, (k, l) with k <= l; the full matrix is symmetric.
    dim = ref["m1"].shape[1]
    pairs = [(k, l) for k in range(dim) for l in range(k, dim)]
    ref_upper = np.stack([ref["M"][:, k, l] for k, l in pairs], axis=1)
    assert "M" not in got and got["M_upper"].shape == ref_upper.shape
    worst = max([float(np.abs(got[k] - ref[k]).max(initial=0.0)) for k in ref if k != "M"]
                + [float(np.abs(got["M_upper"] - ref_upper).max(initial=0.0)),
                   float(np.abs(ref["M"] - np.swapaxes(ref["M"], 1, 2)).max(initial=0.0))])
    assert comm.allreduce(worst, op=MPI.MAX) < 1e-12
    # The nearest neighbour, where one lies in the support, is the k-d tree's.
    from sphpoisson.consistency import nearest_distances
    nn = nearest_distances(d.particles.held.particles.x, d.particles.held.particles.x[rows])
    found = np.isfinite(got["nearest"])
    assert found.mean() > 0.99 and np.all(got["nearest"][~found] == np.inf)
    np.testing.assert_array_equal(got["nearest"][found], nn[found])
    case["diagnostics"]["consistency"] = False
    assert pipeline.discretise_sph(comm, case, StageTimer()).system.moments is None
