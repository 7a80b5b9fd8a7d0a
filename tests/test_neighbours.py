"""Neighbour search: every unordered pair exactly once, chunked by the smaller index."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from sphpoisson.errors import CaseError
from sphpoisson.neighbours import (SEARCHES, CoincidentParticles, distances, index_type, pair_chunks,
                                   searching, unique_pair_chunks)
from sphpoisson.particles import uniform01
from sphpoisson.partition import morton_keys


def _points(kind, n=1500, dim=2, seed=3, eta=0.4):
    if kind == "chaotic":
        x = uniform01(seed, np.arange(n, dtype=np.int64), dim)
    else:                       # a lattice with every site moved by up to eta of its spacing
        side = int(round(n ** (1.0 / dim)))
        x = (np.indices((side,) * dim).reshape(dim, -1).T + 0.5) / side
        if kind == "perturbed":
            x = x + eta / side * (2.0 * uniform01(seed, np.arange(len(x), dtype=np.int64), dim) - 1.0)
    # Along the Morton curve, as the assembly orders them (the blocks are then compact).
    return x[np.argsort(morton_keys(x, x.min(axis=0), x.max(axis=0)), kind="stable")]


def _brute(x, radius):
    p = cKDTree(x).query_pairs(radius, output_type="ndarray")
    return {(int(a), int(b)) for a, b in p}


@pytest.mark.parametrize("kind,dim", [("perturbed", 2), ("chaotic", 2), ("chaotic", 3), ("perturbed", 1)])
@pytest.mark.parametrize("chunk", [1, 7, 100, 1 << 14])
def test_unique_pairs_once_each_grouped_by_the_smaller_index(kind, dim, chunk):
    x = _points(kind, dim=dim)
    radius = 2.6 / len(x) ** (1.0 / dim)
    seen = []
    starts = []
    for start, a, b, r, n_in in unique_pair_chunks(x, radius, chunk):
        starts.append(start)
        assert a.dtype == index_type(len(x)) and b.dtype == a.dtype
        assert np.all(a < b)
        assert np.all((a >= start) & (a < start + chunk))
        # The pairs inside the chunk come first, then those that leave it.
        assert np.all(b[:n_in] < start + chunk) and np.all(b[n_in:] >= start + chunk)
        # Distances in float64 from the coordinates.
        np.testing.assert_allclose(r, np.linalg.norm(x[a] - x[b], axis=1), rtol=1e-15, atol=0)
        seen.extend(zip(a.tolist(), b.tolist()))
    assert starts == list(range(0, len(x), chunk))
    assert len(seen) == len(set(seen)), "a pair was found twice"
    assert set(seen) == _brute(x, radius)


def test_stop_limits_the_chunks_not_the_partners():
    x = _points("chaotic")
    radius = 3.0 / np.sqrt(len(x))
    stop = 700
    got = set()
    for start, a, b, r, _ in unique_pair_chunks(x, radius, 128, stop=stop):
        assert start < stop
        got.update(zip(a.tolist(), b.tolist()))
    want = {p for p in _brute(x, radius) if p[0] < (stop + 127) // 128 * 128}
    assert got == want


def test_coincident_points_are_returned_with_zero_distance():
    x = np.array([[0.0, 0.0], [0.5, 0.5], [0.0, 0.0], [1.0, 0.0]])
    pairs = [(int(a_), int(b_), float(r_)) for _, a, b, r, _ in unique_pair_chunks(x, 0.1, 2)
             for a_, b_, r_ in zip(a, b, r)]
    assert pairs == [(0, 2, 0.0)]


def test_empty_and_single_point_sets():
    assert list(unique_pair_chunks(np.empty((0, 2)), 1.0)) == []
    (start, a, b, r, n_in), = list(unique_pair_chunks(np.zeros((1, 3)), 1.0))
    assert start == 0 and len(a) == len(b) == len(r) == n_in == 0


def test_distances_accepts_columns_or_array():
    x = np.random.default_rng(0).random((50, 3))
    a = np.arange(49)
    b = np.arange(1, 50)
    d1 = distances(x, a, b)
    d2 = distances([np.ascontiguousarray(x[:, k]) for k in range(3)], a, b)
    assert np.array_equal(d1, d2)
    np.testing.assert_allclose(d1, np.linalg.norm(x[a] - x[b], axis=1), rtol=1e-15)


def test_pair_chunks_keeps_its_contract():
    # Ordered pairs with the self pair of every row, in chunks of rows; coincident points raise.
    x = _points("perturbed", n=400)
    radius = 2.6 / 20
    rows = np.arange(0, 400, 3)
    tree = cKDTree(x)
    want = sum(len(tree.query_ball_point(p, radius)) for p in x[rows])
    got = 0
    for start, i, j, r in pair_chunks(x[rows], x, radius, 50):
        assert np.all(i < 50) and start % 50 == 0
        assert np.count_nonzero(r == 0) == min(50, len(rows) - start)
        got += len(i)
    assert got == want
    with pytest.raises(CoincidentParticles):
        list(pair_chunks(x[:3], np.concatenate([x, x[:1]]), radius))


def _reference_pairs(x, radius):
    """Every pair a < b with float64 distance <= radius, from the full distance table."""
    d = np.sqrt(((x[:, None, :] - x[None, :, :]) ** 2).sum(axis=2))
    a, b = np.nonzero(np.triu(d <= radius, k=1))
    return set(zip(a.tolist(), b.tolist()))


# The lattice with radii that land exactly on lattice distances (3 dx, 5 dx = |(3, 4)| dx): the
# pairs at the radius must be in or out alike for every search.
SETS = [("uniform", 2, 0.0, 3.0), ("uniform", 2, 0.0, 5.0), ("perturbed", 2, 0.4999, 2.6),
        ("chaotic", 2, 0.0, 2.6), ("uniform", 3, 0.0, 2.0), ("chaotic", 3, 0.0, 2.6)]


@pytest.mark.parametrize("kind, dim, eta, reach", SETS)
@pytest.mark.parametrize("search", sorted(SEARCHES))
def test_every_search_finds_the_same_pairs(kind, dim, eta, reach, search):
    x = _points(kind, n=900 if dim == 2 else 729, dim=dim, eta=eta)
    radius = reach / round(len(x) ** (1.0 / dim))
    want = _reference_pairs(x, radius)
    for chunk in (64, 1 << 14):
        got = []
        for start, a, b, r, n_in in unique_pair_chunks(x, radius, chunk, search=search):
            assert a.dtype == index_type(len(x)) and np.all(a < b)
            assert np.all((a >= start) & (a < start + chunk))
            assert np.all(b[:n_in] < start + chunk) and np.all(b[n_in:] >= start + chunk)
            got.extend(zip(a.tolist(), b.tolist()))
        assert len(got) == len(set(got)) and set(got) == want, (search, chunk)
    # Ordered pairs of a subset of rows against all points, self pairs included.
    rows = np.arange(0, len(x), 5)
    ordered = set()
    for start, i, j, r in pair_chunks(x[rows], x, radius, 37, search=search):
        ordered.update(zip((rows[start + i]).tolist(), j.tolist()))
    want_rows = {(a, b) for a, b in want if a % 5 == 0} | {(b, a) for a, b in want if b % 5 == 0}
    assert ordered == want_rows | {(a, a) for a in rows.tolist()}


def test_the_run_search_is_scoped():
    x = _points("chaotic", n=200)
    with searching("brute"):
        with searching("cells"):
            from sphpoisson.neighbours import current_search
            assert current_search() == "cells"
        assert current_search() == "brute"
    assert current_search() == "kdtree"
    with pytest.raises(CaseError, match="sph.neighbour_search: unknown neighbour search 'octree'; "
                                        "choose one of kdtree, cells, brute"):
        with searching("octree"):
            pass
    assert len(list(unique_pair_chunks(x, 0.1))) == 1


PIPELINE_SETS = {"uniform": ["particles.n=[16,16]"],
                 "eta_0.4999": ["particles.n=[16,16]", "particles.distribution=perturbed", "particles.eta=0.4999"],
                 "chaotic": ["particles.n=[16,16]", "particles.distribution=chaotic", "sph.h_over_dx=2.0"],
                 "3d": ["domain.dim=3", "particles.n=[7,7,7]", "domain.box=[[0,1],[0,1],[0,1]]",
                        'problem.exact="sin(pi*x)*sin(pi*y)*sin(pi*z)"',
                        'problem.source="-3*pi^2*sin(pi*x)*sin(pi*y)*sin(pi*z)"']}


@pytest.mark.mpi
@pytest.mark.parametrize("name", sorted(PIPELINE_SETS))
def test_searches_give_the_same_system_on_any_ranks(comm, name):
    """The assembled rows (the pairs decide their pattern) are the same for every search on this
    communicator, and the cell-list solve agrees with the k-d tree solve on one rank."""
    from sph_helpers import collective_assert, discretise, same_solution_on_any_ranks
    systems = {}
    for search in sorted(SEARCHES):
        s = discretise(comm, *PIPELINE_SETS[name], f"sph.neighbour_search={search}").system
        systems[search] = (s.indptr, s.indices, s.data)
    ref = systems["kdtree"]
    ok = all(np.array_equal(p, ref[0]) and np.array_equal(c, ref[1])
             and np.allclose(v, ref[2], rtol=1e-12, atol=1e-12 * np.abs(ref[2]).max())
             for p, c, v in systems.values())
    collective_assert(comm, comm.allreduce(ok, op=__import__("mpi4py").MPI.LAND), f"{name}: systems differ")
    same_solution_on_any_ranks(comm, *PIPELINE_SETS[name], "sph.neighbour_search=cells")


@pytest.mark.parametrize("kind, dim, eta, reach", SETS + [("uniform", 1, 0.0, 3.0), ("perturbed", 1, 0.4999, 2.6)])
def test_the_compiled_cell_search_finds_the_same_pairs(kind, dim, eta, reach):
    """``compiled.CellPairs`` (the compiled engine's search: without a branch on the outcome in
    1D and 2D, with a squared-distance test before the root in 3D) against the full distance
    table: the pairs that touch the rows ``[g_lo, g_hi)``, those ending inside their chunk first,
    with numpy's float64 distances, at any chunk size; and again from room for 1024 pairs, which
    the search must double until its chunk fits."""
    from types import SimpleNamespace

    from sphpoisson.compiled import CellPairs
    x = _points(kind, n=900 if dim < 3 else 729, dim=dim, eta=eta)
    radius = reach / round(len(x) ** (1.0 / dim))
    g_lo, g_hi = len(x) // 5, 4 * len(x) // 5
    want = {(a, b) for a, b in _reference_pairs(x, radius) if g_lo <= a < g_hi or g_lo <= b < g_hi}
    num = SimpleNamespace(x=x, g_lo=g_lo, g_hi=g_hi, n_int=len(x))
    for chunk, capacity in ((57, None), (1 << 14, None), (1 << 14, 1)):
        cells = CellPairs(num, radius)
        retries = []
        if capacity is not None:
            cells._capacity = capacity

            def visit_noting_retries(*args, visit=cells._visit):
                found = visit(*args)
                retries.append(found[0] < 0)           # (-1, -1): the room was too small
                return found
            cells._visit = visit_noting_retries
        got = []
        for start, a, b, r, n_in in cells.chunks(chunk):
            assert np.all(a < b) and np.all((a >= start) & (a < start + chunk))
            assert np.all(b[:n_in] < start + chunk) and np.all(b[n_in:] >= start + chunk)
            assert np.array_equal(r, distances(x, a, b))
            got.extend(zip(a.tolist(), b.tolist()))
        assert len(got) == len(set(got)) and set(got) == want, chunk
        if capacity is not None:          # one chunk of more than 1024 pairs: the room was doubled
            assert len(want) > 1024 and any(retries)
