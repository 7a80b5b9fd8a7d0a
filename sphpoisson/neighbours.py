"""Neighbour search: pairs of particles within the support radius, in chunks.

Two searches over k-d trees (scipy's ``cKDTree``):

* :func:`pair_chunks` - ordered pairs (row particle, neighbour), every row with its full
  neighbourhood, self pairs included: rows are queried in chunks against one tree over all
  neighbours, so the pair arrays (24 bytes per pair from scipy) never hold more than ``chunk``
  rows at once.  For row-wise sums (operators, diagnostics).
* :func:`unique_pair_chunks` - every unordered pair ``a < b`` once, grouped by chunks of the
  smaller index ``a``: half the pairs of :func:`pair_chunks`, for sums that are symmetric in the
  pair (the SPD assembly: ``V_i w_ij = V_j w_ji``).  The points are cut into contiguous index
  blocks with one small tree each; pairs inside a block come from ``query_pairs`` and pairs
  between two blocks from ``sparse_distance_matrix`` of the two trees (only for blocks whose
  bounding boxes lie within the radius).  With points ordered along a space-filling curve the
  blocks are compact and few block pairs are visited.  Indices are int32 (int64 past 2**31
  points); distances are recomputed in float64 from the coordinates.

The recruitment method (``sph.neighbour_search``) is one of :data:`SEARCHES`:

* ``"kdtree"`` - scipy's ``cKDTree`` (the default, and the only one with the blocked
  pair-once path above);
* ``"cells"`` - a cell list as SPH codes build it: a background grid of cells one search radius
  wide, points sorted by cell, each row's candidates the points of its 3^d surrounding cells;
* ``"brute"`` - every row against every point (quadratic: for small sets and as the reference).

Every method returns the same pairs: each asks for a slight superset and keeps the pairs whose
float64 distance, computed by :func:`distances` from the coordinates, is ``<= radius``, so the
predicate that decides a pair is one and the same (pairs at exactly the radius, frequent on a
lattice, are in or out alike everywhere).  The method is a run-wide choice: the pipeline sets it
for the duration of a solve with :func:`searching`, and every pair search of the run
(assembly, operators, corrections, diagnostics) picks it up, instead of passing the key through
every operator's signature.  Geometric queries on walls (nearest points, mirror images) stay on
k-d trees.
"""

import contextlib
import contextvars
import itertools

import numpy as np
from scipy.spatial import cKDTree

from .particles import bounding_box
from .registry import Registry

#: The recruitment method of the current run (see :func:`searching`).
_SEARCH = contextvars.ContextVar("neighbour_search", default="kdtree")
#: Relative slack of the candidate searches (their pairs are then filtered exactly).
_SLACK = 1e-9

DEFAULT_CHUNK = 1 << 15   # rows per chunk: about 16 MB of pair arrays in 2D at h = 1.3 dx


class CoincidentParticles(Exception):
    """Two distinct particles sit at the same position (their pair has no direction)."""


@contextlib.contextmanager
def searching(method):
    """Make ``method`` (a name of :data:`SEARCHES`) the pair search inside the ``with`` block."""
    SEARCHES.get(method)            # an unknown name fails here, before the block runs
    token = _SEARCH.set(method)
    try:
        yield
    finally:
        _SEARCH.reset(token)


def current_search():
    """The name of the pair search in effect (``"kdtree"`` outside :func:`searching`)."""
    return _SEARCH.get()


def concatenated_ranges(starts, counts):
    """The concatenated index ranges ``[starts[k], starts[k] + counts[k])``."""
    counts = np.asarray(counts, dtype=np.int64)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    first = np.cumsum(counts) - counts                     # position of each range's start
    return np.repeat(np.asarray(starts, dtype=np.int64) - first, counts) + np.arange(total, dtype=np.int64)


class KDTreeSearch:
    """Candidates from scipy's ``cKDTree`` over the points."""

    def __init__(self, points, radius):
        self.tree = cKDTree(points)
        self.reach = radius * (1.0 + _SLACK)

    def candidates(self, rows):
        """``(i, j)``: row number, point index of every pair within a slight superset of the radius."""
        pairs = cKDTree(rows).sparse_distance_matrix(self.tree, self.reach, output_type="ndarray")
        return pairs["i"].astype(np.int64), pairs["j"].astype(np.int64)


class CellSearch:
    """A cell list: cells one radius wide, points sorted by cell, rows look in 3^d cells."""

    def __init__(self, points, radius):
        points = np.asarray(points, dtype=np.float64)
        self.dim = points.shape[1]
        self.size = max(radius * (1.0 + _SLACK), 1e-300)
        self.lo = bounding_box(points)[0] if len(points) else np.zeros(self.dim)
        cells = self._cells(points)
        self.shape = (bounding_box(cells)[1] + 1) if len(points) else np.ones(self.dim, dtype=np.int64)
        self.stride = np.concatenate(([1], np.cumprod(self.shape)[:-1])).astype(np.int64)
        keys = cells @ self.stride
        self.order = np.argsort(keys, kind="stable")
        self.keys = keys[self.order]
        self.offsets = np.array(list(itertools.product((-1, 0, 1), repeat=self.dim)), dtype=np.int64)

    def _cells(self, x):
        return np.floor((x - self.lo) / self.size).astype(np.int64)

    def candidates(self, rows):
        """``(i, j)``: every row with every point of its own and the adjacent cells."""
        cells = self._cells(np.asarray(rows, dtype=np.float64))
        out_i, out_j = [], []
        for off in self.offsets:                             # 3^d offsets, not per particle
            c = cells + off
            valid = np.flatnonzero(np.all((c >= 0) & (c < self.shape), axis=1))
            key = c[valid] @ self.stride
            first = np.searchsorted(self.keys, key, side="left")
            count = np.searchsorted(self.keys, key, side="right") - first
            out_i.append(np.repeat(valid, count))
            out_j.append(self.order[concatenated_ranges(first, count)])
        return np.concatenate(out_i), np.concatenate(out_j)


class BruteSearch:
    """Every row against every point, in blocks of rows that keep the distance table small."""

    BLOCK_ENTRIES = 1 << 22

    def __init__(self, points, radius):
        self.cols = [np.ascontiguousarray(points[:, a]) for a in range(points.shape[1])]
        self.reach2 = (radius * (1.0 + _SLACK)) ** 2

    def candidates(self, rows):
        """``(i, j)``: the pairs whose squared distance is within a slight superset of the radius."""
        n = len(self.cols[0]) if self.cols else 0
        step = max(1, self.BLOCK_ENTRIES // max(n, 1))
        out_i, out_j = [], []
        for s in range(0, len(rows), step):
            block = rows[s:s + step]
            d2 = np.zeros((len(block), n))
            for a, col in enumerate(self.cols):
                d2 += (block[:, a, None] - col[None, :]) ** 2
            i, j = np.nonzero(d2 <= self.reach2)
            out_i.append(i + s)
            out_j.append(j)
        if not out_i:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.concatenate(out_i).astype(np.int64), np.concatenate(out_j).astype(np.int64)


#: ``sph.neighbour_search`` names and their searches.
SEARCHES = Registry("neighbour search", key="sph.neighbour_search")
SEARCHES.register("kdtree", KDTreeSearch)
SEARCHES.register("cells", CellSearch)
SEARCHES.register("brute", BruteSearch)


def names():
    """The neighbour search methods, for ``sph.neighbour_search``."""
    return SEARCHES.names()


def _pair_distances(row_x, all_x, i, j):
    d2 = np.zeros(len(i))
    for a in range(row_x.shape[1]):
        diff = row_x[i, a] - all_x[j, a]
        d2 += diff * diff
    return np.sqrt(d2, out=d2)


def pair_chunks(row_x, all_x, radius, chunk=DEFAULT_CHUNK, search=None):
    """Yield ``(start, i, j, r)`` per chunk of rows, self pairs included (``r == 0``).

    ``i`` is the row number within the chunk, ``j`` the index into ``all_x``, ``r`` the distance
    (float64, from the coordinates), pairs ``r <= radius``; ``search`` names the method (default:
    the run's, :func:`current_search`).  Every row is also one of the points of ``all_x``, so
    each row has exactly one pair at distance 0 (itself); more zero-distance pairs mean
    coincident particles, which raise :class:`CoincidentParticles` (the caller makes that
    collective).  Not collective.
    """
    row_x = np.asarray(row_x, dtype=np.float64)
    all_x = np.asarray(all_x, dtype=np.float64)
    finder = SEARCHES.get(search or current_search())(all_x, radius)
    for start in range(0, len(row_x), chunk):
        stop = min(start + chunk, len(row_x))
        rows = row_x[start:stop]
        i, j = finder.candidates(rows)
        r = _pair_distances(rows, all_x, i, j)
        keep = r <= radius
        i, j, r = i[keep], j[keep], r[keep]
        n_zero = len(r) - int(np.count_nonzero(r))
        if n_zero != stop - start:
            raise CoincidentParticles(f"{n_zero - (stop - start)} pairs of coincident particles")
        yield start, i, j, r
        del i, j, r


def index_type(n):
    """The compact integer type that numbers ``n`` items (int32 unless that overflows)."""
    return np.int32 if n < 2**31 - 1 else np.int64


def distances(x, a, b):
    """``|x[a] - x[b]|`` in float64, computed from the coordinates.

    ``x`` is an (n, d) array, or a list of its d coordinate columns (contiguous: faster).
    """
    cols = [x[:, axis] for axis in range(x.shape[1])] if isinstance(x, np.ndarray) else x
    d2 = np.zeros(len(a))
    for col in cols:
        diff = col[a]
        diff -= col[b]
        diff *= diff
        d2 += diff
    return np.sqrt(d2, out=d2)


def unique_pair_chunks(x, radius, chunk=DEFAULT_CHUNK, stop=None, search=None):
    """Yield ``(start, a, b, r, n_inside)``: every pair of points ``a < b`` within ``radius``, once.

    Chunk ``k`` holds the pairs whose smaller index ``a`` lies in ``[start, start + chunk)``, so
    the chunks come in increasing ``a`` and every pair with ``|x_a - x_b| <= radius`` appears
    exactly once over all chunks.  The first ``n_inside`` pairs of a chunk have ``b`` inside the
    chunk too; the others have ``b >= start + chunk``.  Only chunks with ``start < stop`` are
    produced (default: all).  ``a`` and ``b`` are global indices into ``x`` (int32 unless there
    are 2**31 points), in no particular order otherwise; ``r`` is the float64 distance.  Zero
    distances (coincident points) are returned, not raised: the caller decides which pairs
    matter.  ``search`` names the method (default: the run's, :func:`current_search`); the
    k-d tree has its own blocked path, the others query each chunk's rows against all points.
    Not collective.
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    stop = n if stop is None else min(int(stop), n)
    itype = index_type(n)
    starts = list(range(0, n, chunk))
    if not starts or stop <= 0:
        return
    method = search or current_search()
    if method != "kdtree":
        yield from _unique_pairs_by_rows(SEARCHES.get(method)(x, radius), x, radius, starts, chunk, stop, itype)
        return
    # Small trees, built fast (the blocks are already spatially compact).
    trees = [cKDTree(x[s:s + chunk], balanced_tree=False, compact_nodes=False) for s in starts]
    lo = np.array([x[s:s + chunk].min(axis=0) for s in starts])
    hi = np.array([x[s:s + chunk].max(axis=0) for s in starts])
    reach = radius * (1.0 + _SLACK) + 1e-300
    cols = [np.ascontiguousarray(x[:, axis]) for axis in range(x.shape[1])]
    for k, start in enumerate(starts):
        if start >= stop:
            break
        inside = trees[k].query_pairs(reach, output_type="ndarray")
        # Blocks above this one whose bounding box is within reach of this block's box.
        gap = np.maximum(0.0, np.maximum(lo[k + 1:] - hi[k], lo[k] - hi[k + 1:]))
        crossing = []
        for l in np.flatnonzero(np.einsum("ij,ij->i", gap, gap) <= reach * reach) + k + 1:
            cross = trees[k].sparse_distance_matrix(trees[l], reach, output_type="ndarray")
            if len(cross):
                crossing.append((starts[l], cross))
        n_inside = len(inside)
        total = n_inside + sum(len(c) for _, c in crossing)
        a = np.empty(total, dtype=itype)
        b = np.empty(total, dtype=itype)
        # Local tree indices to global ones, cast to the compact type in the same pass.
        np.add(inside[:, 0], start, out=a[:n_inside], casting="unsafe")
        np.add(inside[:, 1], start, out=b[:n_inside], casting="unsafe")
        del inside
        pos = n_inside
        for offset, cross in crossing:
            end = pos + len(cross)
            np.add(cross["i"], start, out=a[pos:end], casting="unsafe")
            np.add(cross["j"], offset, out=b[pos:end], casting="unsafe")
            pos = end
        del crossing
        r = distances(cols, a, b)
        # The candidates of the slightly larger reach, filtered by the one predicate r <= radius.
        keep = r <= radius
        if not keep.all():
            n_inside = int(np.count_nonzero(keep[:n_inside]))
            a, b, r = a[keep], b[keep], r[keep]
        yield start, a, b, r, n_inside


def _unique_pairs_by_rows(finder, x, radius, starts, chunk, stop, itype):
    """:func:`unique_pair_chunks` from a row search: each chunk's rows against all points."""
    for start in starts:
        if start >= stop:
            break
        end = min(start + chunk, len(x))
        i, j = finder.candidates(x[start:end])
        a = i + start
        upper = j > a
        a, b = a[upper], j[upper]
        r = _pair_distances(x, x, a, b)
        keep = r <= radius
        a, b, r = a[keep], b[keep], r[keep]
        inside = b < end
        order = np.argsort(~inside, kind="stable")            # partners inside the chunk first
        yield (start, a[order].astype(itype), b[order].astype(itype), r[order],
               int(np.count_nonzero(inside)))
