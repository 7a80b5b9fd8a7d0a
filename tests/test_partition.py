"""Partition and halo: ownership, rank-count-independent numbering, complete neighbourhoods."""

import numpy as np
import pytest
from mpi4py import MPI
from scipy.spatial import cKDTree

from sph_helpers import collective_assert, discretise, gather_by_id
from sphpoisson.particles import INTERIOR, bounding_box, uniform01
from sphpoisson.partition import morton_keys

CASE = ("particles.n=[37,23]", "particles.distribution=perturbed", "particles.eta=0.4999")


@pytest.mark.mpi
def test_ownership_and_numbering_match_one_rank(comm):
    d = discretise(comm, *CASE)
    p, part = d.particles.part.particles, d.particles.part
    rows = p.kind == INTERIOR
    # contiguous block of unknowns starting at the prefix sum
    starts = comm.allgather(part.row0)
    counts = comm.allgather(part.n_local)
    assert starts == list(np.concatenate([[0], np.cumsum(counts)[:-1]]))
    assert np.array_equal(part.unknown[rows], part.row0 + np.arange(part.n_local))
    world = gather_by_id(comm, p.gid, part.unknown)
    ok = True
    if comm.Get_rank() == 0:
        s = discretise(MPI.COMM_SELF, *CASE).particles.part
        order = np.argsort(s.particles.gid)
        # every particle owned exactly once, and the same unknown number as on one rank
        ok = (np.array_equal(world[0], s.particles.gid[order])
              and np.array_equal(world[1], s.unknown[order]))
    collective_assert(comm, ok, "numbering depends on the rank count")


@pytest.mark.mpi
def test_halo_gives_every_row_its_full_neighbourhood(comm):
    d = discretise(comm, *CASE)
    p, part = d.particles.part.particles, d.particles.part
    radius = d.particles.kernel.support * d.particles.h
    allx = np.concatenate(comm.allgather(p.x))
    tree = cKDTree(allx)
    rows_x = p.x[d.rows]
    brute = np.array([len(n) - 1 for n in tree.query_ball_point(rows_x, radius * (1 - 1e-12))])
    ok = np.array_equal(d.system.neighbours, brute)
    assert comm.allreduce(ok, op=MPI.LAND)


def test_morton_keys_order_quadrants():
    x = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9], [0.9, 0.9]])
    k = morton_keys(x, np.zeros(2), np.ones(2))
    assert list(np.argsort(k)) == [0, 1, 2, 3]


def test_random_numbers_depend_only_on_seed_and_id():
    ids = np.arange(1000, dtype=np.int64)
    a = uniform01(7, ids, 2)
    b = uniform01(7, ids[500:], 2)
    assert np.array_equal(a[500:], b)
    assert not np.array_equal(a, uniform01(8, ids, 2))
    assert 0.0 <= a.min() and a.max() < 1.0
    assert abs(a.mean() - 0.5) < 0.02


def test_curve_order_is_the_lexsort_by_key_then_id():
    # One sort by key and the ids only inside runs of equal keys (coincident particles) must
    # give exactly the two-key order.
    from sphpoisson.partition import _curve_order
    rng = np.random.default_rng(3)
    for ties in (0, 5, 300):
        key = rng.integers(0, 2**62, 1000, dtype=np.int64).astype(np.uint64)
        if ties:
            key[rng.integers(0, 1000, ties)] = key[rng.integers(0, 1000, ties)]
        gid = rng.permutation(1000).astype(np.int64)
        np.testing.assert_array_equal(_curve_order(key, gid), np.lexsort((gid, key)))


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_packing_in_destination_order_is_the_stacked_rows_reordered(dim):
    # The rows are gathered block by block straight into destination order; they must be the
    # whole stack of the columns reordered by a stable sort of the destinations, bit for bit
    # (ids and keys travel as float64 views), over several blocks and a partial last one.
    from sphpoisson.partition import _PACK_ROWS, _pack, _unpack, destination_order
    from sphpoisson.particles import Particles
    rng = np.random.default_rng(dim)
    n = 2 * _PACK_ROWS + 77
    p = Particles(rng.random((n, dim)), rng.random(n), rng.integers(0, 3, n).astype(np.int8),
                  rng.permutation(n).astype(np.int64) + 2**53 + 1)          # ids a float64 cannot hold
    key = rng.integers(0, 2**63 - 1, n, dtype=np.int64)
    dest = rng.integers(0, 5, n)
    order = destination_order(dest, 5)
    np.testing.assert_array_equal(order, np.argsort(dest, kind="stable"))
    packed = _pack(p, extra=(key,), order=order)
    stacked = np.hstack([p.x, p.volume[:, None], p.kind.astype(np.float64)[:, None],
                         p.gid.view(np.float64)[:, None], key.view(np.float64)[:, None]])[order]
    np.testing.assert_array_equal(packed.view(np.int64), stacked.view(np.int64))
    back, (back_key,) = _unpack(packed, dim, n_extra=1)
    np.testing.assert_array_equal(back.gid, p.gid[order])
    np.testing.assert_array_equal(back.kind, p.kind[order])
    np.testing.assert_array_equal(back_key.view(np.int64), key[order])
    assert _pack(p.take(np.arange(0)), extra=(key[:0],)).shape == (0, dim + 4)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_bounding_box_is_numpys_column_extremes(dim):
    """``particles.bounding_box`` (column by column) gives numpy's ``min/max(axis=0)`` exactly,
    on a C-ordered array, a strided view and a single point."""
    x = np.random.default_rng(dim).normal(size=(1001, dim)) * [10.0 ** k for k in range(dim)]
    for pts in (x, x[::3], x[:1], np.asfortranarray(x)):
        lo, hi = bounding_box(pts)
        assert np.array_equal(lo, pts.min(axis=0)) and np.array_equal(hi, pts.max(axis=0))
        assert lo.shape == hi.shape == (dim,)


@pytest.mark.parametrize("dim", [1, 2, 3])
def test_the_cut_is_the_smallest_key_whose_load_reaches_each_target(dim):
    # The histogram and the k-ary search must find, for every target r * total / size, the
    # smallest key whose load below reaches it: checked against the sorted loads themselves,
    # with keys spread over the whole range and keys crowded into a few bins (ties).
    from sphpoisson.partition import curve_cuts, cut_targets, key_end
    rng = np.random.default_rng(dim)
    for size in (2, 7, 1000):
        for crowded in (False, True):
            key = (rng.integers(0, 300, 5000).astype(np.uint64) << np.uint64(20)) if crowded else \
                rng.integers(0, key_end(dim), 5000, dtype=np.uint64)
            weight = rng.integers(1, 9, len(key)).astype(np.int64)
            cuts, _, _ = curve_cuts(key, weight, dim, size)
            order = np.argsort(key)
            sk, below = key[order], np.concatenate([[0], np.cumsum(weight[order])])
            cand = np.unique(np.concatenate([np.zeros(1, np.uint64), sk, sk + np.uint64(1)]))
            load = below[np.searchsorted(sk, cand, side="left")]
            expected = cand[np.searchsorted(load, cut_targets(weight.sum(), size), side="left")]
            np.testing.assert_array_equal(cuts, expected)
