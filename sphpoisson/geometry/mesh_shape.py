"""The shape of ``domain.shape = "mesh"``: the region a closed surface mesh encloses.

:class:`MeshShape` is the :class:`~sphpoisson.geometry.domain.Domain` built on the
:class:`~sphpoisson.geometry.mesh_file.Surface` that
:func:`~sphpoisson.geometry.mesh_file.read_surface` reads and checks from ``domain.file``: a
closed triangle surface (3D) or closed polylines in the plane z = 0 (2D).  Its queries are
exact distances to the facets; this module holds them and the facet search they use.

Decisions written down here:

* **The lattice box.**  ``domain.box`` defaults to the mesh's bounding box, exactly (the shape
  touches its box, as the disk and the ball do): ``particles.n`` cells per axis over it, so a
  part whose sides differ needs ``n`` in proportion for square cells (sides 2 x 1: ``n = [64,
  32]``).  A ``domain.box`` given in the case is used as the lattice box and must contain the
  mesh.
* **Distances.**  The mesh is the geometry (it is not smoothed): distances are exact distances
  to the faceted surface, signed by the angle-weighted pseudonormal of the closest feature (face,
  edge or vertex; Baerentzen & Aanaes 2005), exact for any closed, consistently oriented
  surface.  ``sdf`` in 3D is VTK's ``vtkImplicitPolyDataDistance`` (C++, over the whole array);
  ``closest`` (and ``sdf`` in 2D) is an exact facet search in numpy: a k-d tree over the facet
  centres (scipy) bounds the candidates, exact point-facet distances pick the closest.  VTK
  gives closest points only one point per call or in single precision; the measured speeds are
  in ``docs/guide/mesh-geometry.md``.
* **Normals.**  ``closest`` returns the direction from the foot to the point (outward), which
  is the facet normal when the foot is inside a facet and a direction in the normal cone at an
  edge or vertex: mirroring along it reflects a point through its foot.  On the surface itself
  (distance below the tolerance) it is the feature's pseudonormal.
* **Mirror images** (``ghost2``): one image per source across its closest point, as for the disk
  and the ball; sharp convex edges of a mesh are then covered only as well as that rule allows.

scipy, VTK and pyvista are imported inside the methods that use them.
"""

import numpy as np

from .domain import _CHUNK, DUMMY_TOL, REL_TOL, Domain, _norm, _per_axis
from .mesh_file import read_surface, triangle_edges

# The most point-facet pairs held at once by the closest-facet search (bounds its temporaries).
_PAIRS = 1 << 21
# The coarse grid of exact signed distances that decides the inside of points far from the
# surface (cells on the longest side), and the number of points an inside test needs to build it.
_SIGN_GRID = 32
_SIGN_GRID_MIN_POINTS = 1 << 15


# --------------------------------------------------------------------------------------------
# Exact closest points on facets, vectorised over (point, facet) pairs
# --------------------------------------------------------------------------------------------


def _dot(u, v):
    s = u[..., 0] * v[..., 0]
    for a in range(1, u.shape[-1]):
        s = s + u[..., a] * v[..., a]
    return s


def _closest_on_segments(p, a, b):
    """Feet on segments ab and the feature: 0 the segment, 1 vertex a, 2 vertex b."""
    ab = b - a
    t = _dot(p - a, ab) / _dot(ab, ab)
    feature = np.where(t <= 0, 1, np.where(t >= 1, 2, 0))
    t = np.clip(t, 0.0, 1.0)
    return a + t[:, None] * ab, feature


def _closest_on_triangles(p, a, ab, ac, aa, ad, dd):
    """Feet on triangles (Ericson, Real-Time Collision Detection 5.1.5) and the feature: 0 the
    face, 1/2/3 vertex a/b/c, 4/5/6 edge ab/bc/ca.

    A triangle is its corner ``a``, edges ``ab = b - a``, ``ac = c - a`` and their products
    ``aa = ab.ab``, ``ad = ab.ac``, ``dd = ac.ac`` (per facet, computed once): Ericson's six
    dot products are then ``d1 = ab.ap``, ``d2 = ac.ap`` and differences of these.
    """
    ap = p - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    d3, d4 = d1 - aa, d2 - ad            # ab.(p - b), ac.(p - b)
    d5, d6 = d1 - ad, d2 - dd            # ab.(p - c), ac.(p - c)
    vc = d1 * d4 - d3 * d2
    vb = d5 * d2 - d1 * d6
    va = d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    conds = [(d1 <= 0) & (d2 <= 0), (d3 >= 0) & (d4 <= d3), (vc <= 0) & (d1 >= 0) & (d3 <= 0),
             (d6 >= 0) & (d5 <= d6), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
             (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)]
    feature = np.select(conds, [1, 2, 4, 3, 6, 5], default=0)
    # Barycentric weights (of b and c) of the foot, per feature.
    v = np.select(conds, [0.0, 1.0, v_ab, 0.0, 0.0, 1.0 - w_bc], default=vb * denom)
    w = np.select(conds, [0.0, 0.0, 0.0, 1.0, w_ac, w_bc], default=vc * denom)
    return a + v[:, None] * ab + w[:, None] * ac, feature


class _Facets:
    """The facets of a surface with their pseudonormals and a k-d tree over their centres."""

    def __init__(self, surface):
        from scipy.spatial import cKDTree
        P, C = surface.points, surface.cells
        self.dim = surface.dim
        self.corners = [P[C[:, k]] for k in range(C.shape[1])]
        self.centre = sum(self.corners) / len(self.corners)
        self.reach = float(max(_norm(c - self.centre).max() for c in self.corners))
        self.tree = cKDTree(self.centre)
        self.part = surface.part
        if self.dim == 2:
            a, b = self.corners
            t = b - a
            n = np.stack([t[:, 1], -t[:, 0]], axis=1)            # outward for counter-clockwise loops
            self.face_normal = n / _norm(n)[:, None]
            self.lengths = _norm(t)
            vn = np.zeros_like(P)
            np.add.at(vn, C[:, 0], self.face_normal)
            np.add.at(vn, C[:, 1], self.face_normal)
            # feature 1/2 -> vertex a/b of the segment
            self.feature_normal = [self.face_normal, _unit(vn)[C[:, 0]], _unit(vn)[C[:, 1]]]
        else:
            a, b, c = self.corners
            ab, ac = b - a, c - a
            self._edge_data = (ab, ac, _dot(ab, ab), _dot(ab, ac), _dot(ac, ac))
            n = np.cross(ab, ac)
            self.areas = 0.5 * _norm(n)
            self.face_normal = n / _norm(n)[:, None]
            # Angle-weighted vertex pseudonormals, and edge pseudonormals (the two faces' sum).
            vn = np.zeros_like(P)
            for k in range(3):
                u = self.corners[(k + 1) % 3] - self.corners[k]
                w = self.corners[(k + 2) % 3] - self.corners[k]
                angle = np.arctan2(_norm(np.cross(u, w)), _dot(u, w))
                np.add.at(vn, C[:, k], angle[:, None] * self.face_normal)
            _, pairs, edge_of, _ = triangle_edges(C)
            en = np.zeros((len(pairs), 3))
            for k in range(3):
                np.add.at(en, edge_of[:, k], self.face_normal)
            vn, en = _unit(vn), _unit(en)
            self.feature_normal = [self.face_normal, vn[C[:, 0]], vn[C[:, 1]], vn[C[:, 2]],
                                   en[edge_of[:, 0]], en[edge_of[:, 1]], en[edge_of[:, 2]]]
        self.count = len(C)

    def nearest(self, x):
        """Closest facet, foot, distance and pseudonormal of every point (exact).

        The facet with the nearest centre (k-d tree) gives an upper bound ``u`` of the
        distance; a facet closer than ``u`` has its centre within ``u + reach`` (``reach``: the
        largest centre-to-corner distance of a facet), so a ball query of that radius holds the
        closest facet, and the exact point-facet distances pick it.  Ties: the lowest facet
        index.
        """
        n = len(x)
        _, first = self.tree.query(x, k=1)
        _, upper, _ = self._pairs(x, first)
        facet = np.empty(n, np.int64)
        foot = np.empty((n, self.dim))
        dist = np.empty(n)
        feature = np.empty(n, np.int64)
        block = max(1, _PAIRS // 128)
        for s in range(0, n, block):
            idx = np.arange(s, min(s + block, n))
            lists = self.tree.query_ball_point(x[idx], upper[idx] + self.reach * (1 + 1e-12))
            counts = np.fromiter(map(len, lists), np.int64, len(idx))
            cand = np.concatenate(lists).astype(np.int64)
            owner = np.repeat(np.arange(len(idx)), counts)
            f, ft, d, fe = self._best(x[idx], owner, cand, counts)
            facet[idx], foot[idx], dist[idx], feature[idx] = f, ft, d, fe
        pn = np.empty((n, self.dim))
        for code, normals in enumerate(self.feature_normal):
            m = feature == code
            pn[m] = normals[facet[m]]
        return facet, foot, dist, pn

    def _best(self, x, owner, cand, counts):
        """Per point, the closest of its candidate facets (``owner``-sorted pairs, ``counts``
        per point, every point at least one): lowest distance, then lowest facet index."""
        ft, d, fe = self._pairs(x[owner], cand)
        start = np.r_[0, np.cumsum(counts)[:-1]]
        dmin = np.minimum.reduceat(d, start)
        tied = d == dmin[owner]
        fmin = np.minimum.reduceat(np.where(tied, cand, np.iinfo(np.int64).max), start)
        pick = np.flatnonzero(tied & (cand == fmin[owner]))       # one pair per point
        return cand[pick], ft[pick], d[pick], fe[pick]

    def _pairs(self, p, f):
        """Feet, distances and features of points ``p`` on facets ``f`` (one pair each)."""
        if self.dim == 2:
            foot, feature = _closest_on_segments(p, self.corners[0][f], self.corners[1][f])
        else:
            foot, feature = _closest_on_triangles(p, self.corners[0][f], *(q[f] for q in self._edge_data))
        return foot, _norm(p - foot), feature


def _unit(v):
    return v / np.maximum(_norm(v), 1e-300)[:, None]


# --------------------------------------------------------------------------------------------
# The shape
# --------------------------------------------------------------------------------------------


class MeshShape(Domain):
    """The region enclosed by the closed surface (3D) or polylines (2D) of ``domain.file``.

    Parts: the mesh's tags (see the module notes), else one part ``wall``.  ``measure`` and
    ``boundary_measure`` are those of the faceted surface, exactly (enclosed volume by the
    divergence theorem, sum of facet areas or lengths).
    """

    shape = "mesh"
    dims = (2, 3)
    reads_file = True
    doc = "the region enclosed by the closed surface (3D) or polyline (2D) in domain.file; parts from its tags, else wall"

    @classmethod
    def part_names(cls, dim):
        """A mesh's parts are the tags of its file (:func:`~sphpoisson.geometry.mesh_file.read_surface`)."""
        raise TypeError("the parts of domain.shape = \"mesh\" are the tags of domain.file: read them with read_surface")

    def __init__(self, lo, hi, file):
        super().__init__(lo, hi)
        self.surface = read_surface(file, self.dim)
        b = self.surface.bounds
        slack = REL_TOL * self._scale
        if np.any(b[:, 0] < self.lo - slack) or np.any(b[:, 1] > self.hi + slack):
            raise ValueError(f"domain.box {self.box.tolist()} does not contain the mesh {file} "
                             f"(its bounds are {np.round(b, 12).tolist()})")
        self.parts = self.surface.parts
        self._facets = _Facets(self.surface)
        self._implicit = None          # VTK's distance function, built on the first 3D query
        self._sign_grid = None         # exact distances on a coarse grid, built for large inside tests
        # Closest-point decisions on the surface itself: a few ulps of the coordinates.
        self._on_surface = 64 * np.finfo(float).eps * self._scale
        P, C = self.surface.points, self.surface.cells
        # Corners relative to the first point, as in the checks (no cancellation far from 0).
        if self.dim == 2:
            a, b = P[C[:, 0]] - P[0], P[C[:, 1]] - P[0]
            self.measure = 0.5 * float(np.sum(a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]))
            self.boundary_measure = float(np.sum(self._facets.lengths))
        else:
            a, b, c = P[C[:, 0]] - P[0], P[C[:, 1]] - P[0], P[C[:, 2]] - P[0]
            self.measure = float(np.sum(_dot(a, np.cross(b, c)))) / 6.0
            self.boundary_measure = float(np.sum(self._facets.areas))

    def __repr__(self):
        return f"<Domain mesh {self.surface.path} {self.box.tolist()}>"

    def _query(self, x):
        """Facet, foot, signed distance and outward normal, in chunks."""
        x = self._points(x)
        n = len(x)
        facet, foot, sd, normal = np.empty(n, np.int64), np.empty_like(x), np.empty(n), np.empty_like(x)
        for c in range(0, n, _CHUNK):
            xc = x[c:c + _CHUNK]
            f, ft, d, pn = self._facets.nearest(xc)
            v = xc - ft
            outside = _dot(v, pn) > 0
            on = d <= self._on_surface
            sd[c:c + _CHUNK] = np.where(on, 0.0, np.where(outside, d, -d))
            # Outward: from the foot to an outside point, from an inside point to its foot.
            direction = np.where(outside[:, None], v, -v) / np.where(on, 1.0, d)[:, None]
            normal[c:c + _CHUNK] = np.where(on[:, None], pn, direction)
            facet[c:c + _CHUNK], foot[c:c + _CHUNK] = f, ft
        return facet, foot, sd, normal

    def sdf(self, x):
        """Exact signed distance: VTK's ``vtkImplicitPolyDataDistance`` in 3D (C++, vectorised,
        pseudonormal sign), the facet search of :meth:`closest` in 2D."""
        if self.dim == 2:
            return self._query(x)[2]
        x = self._points(x)
        out = np.empty(len(x))
        for c in range(0, len(x), _CHUNK):
            out[c:c + _CHUNK] = self._vtk_distance(x[c:c + _CHUNK])
        return np.where(np.abs(out) <= self._on_surface, 0.0, out)

    def _vtk_distance(self, x):
        from vtkmodules.util.numpy_support import numpy_to_vtk, vtk_to_numpy
        from vtkmodules.vtkCommonCore import vtkDoubleArray
        if self._implicit is None:
            import pyvista as pv
            from vtkmodules.vtkFiltersCore import vtkImplicitPolyDataDistance
            C = self.surface.cells
            self._poly = pv.PolyData(self.surface.points, np.hstack([np.full((len(C), 1), 3), C]).ravel())
            self._implicit = vtkImplicitPolyDataDistance()
            self._implicit.SetInput(self._poly)
        out = vtkDoubleArray()
        self._implicit.FunctionValue(numpy_to_vtk(np.ascontiguousarray(x), deep=True), out)
        return vtk_to_numpy(out).astype(float, copy=True)

    def inside(self, x):
        """``sdf(x) < 0``, exactly; far from the surface decided without a distance query.

        For many points (at least ``_SIGN_GRID_MIN_POINTS``) a grid of exact signed distances
        (``_SIGN_GRID`` cells on the box's longest side, built once) decides them first: a point
        closer to its nearest node ``q`` than ``|sdf(q)|`` lies in a ball free of the surface
        around ``q``, so it has ``q``'s sign.  The others get the exact ``sdf``.
        """
        x = self._points(x)
        if self.dim == 2 or len(x) < _SIGN_GRID_MIN_POINTS:
            return self.sdf(x) < 0
        if self._sign_grid is None:
            g = float(np.max(self.hi - self.lo)) / _SIGN_GRID
            lo = self.lo - g
            shape = np.ceil((self.hi + g - lo) / g).astype(np.int64) + 1
            axes = [lo[a] + g * np.arange(shape[a]) for a in range(3)]
            nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            self._sign_grid = (lo, g, shape, self.sdf(nodes).reshape(tuple(shape)))
        lo, g, shape, node_sdf = self._sign_grid
        k = np.clip(np.rint((x - lo) / g).astype(np.int64), 0, shape - 1)
        q = node_sdf[k[:, 0], k[:, 1], k[:, 2]]
        decided = _norm(x - (lo + g * k)) < np.abs(q)
        out = q < 0
        rest = np.flatnonzero(~decided)
        out[rest] = self.sdf(x[rest]) < 0
        return out

    def _dummy_keep(self, x, radius):
        # The base rule on exact distances, computed only where they can pass the radius cut: a
        # site whose nearest facet centre is farther than radius + reach is farther than radius
        # from every facet (most of the extended lattice: the deep inside and the far corners).
        cut = radius * (1 + DUMMY_TOL)
        r, _ = self._facets.tree.query(x, k=1, distance_upper_bound=cut + self._facets.reach * (1 + 1e-12))
        near = np.flatnonzero(np.isfinite(r))
        keep = np.zeros(len(x), dtype=bool)
        s = self.sdf(x[near])
        keep[near] = (s > 0) & (s <= cut)
        return keep

    def closest(self, x):
        facet, foot, _, normal = self._query(x)
        return foot, normal, self.surface.part[facet]

    def wall_points(self, dx):
        """Points on the surface at spacing about ``h = prod(dx) ** (1/dim)``.

        2D: along each loop, ``N = max(3, round(length / h))`` points at equal arc-length
        steps, at the middle of each step, weight ``length / N``.  3D: the facets are sampled
        at sub-triangle centroids finer than ``h / 2``, the samples are grouped by the cells of
        a grid of side ``h`` (anchored at ``domain.box``'s ``lo``), each group becomes one point
        (its area-weighted centroid moved onto the surface by :meth:`closest`) whose weight is
        the group's area.  Order: loops in file order (2D), grid cells lexicographically, first
        axis fastest (3D).  Normals and parts: those of :meth:`closest` at the points.
        """
        h = float(np.prod(_per_axis(dx, self.dim, "dx")) ** (1.0 / self.dim))
        if self.dim == 2:
            x, w = self._loop_points(h)
        else:
            x, w = self._grouped_samples(h)
        _, normal, part = self.closest(x)
        return x, normal, part, w

    def _loop_points(self, h):
        P, C = self.surface.points, self.surface.cells
        xs, ws = [], []
        for loop in self.surface.loops:
            length = self._facets.lengths[loop]
            total = float(np.sum(length))
            N = max(3, int(round(total / h)))
            s = (np.arange(N) + 0.5) * (total / N)
            ends = np.cumsum(length)
            k = np.minimum(np.searchsorted(ends, s, side="right"), len(loop) - 1)
            t = (s - (ends[k] - length[k])) / length[k]
            a, b = P[C[loop[k], 0]], P[C[loop[k], 1]]
            xs.append(a + t[:, None] * (b - a))
            ws.append(np.full(N, total / N))
        return np.concatenate(xs), np.concatenate(ws)

    def _grouped_samples(self, h):
        F = self._facets
        a, b, c = F.corners
        longest = np.maximum(np.maximum(_norm(b - a), _norm(c - b)), _norm(a - c))
        m = np.maximum(1, np.ceil(2.0 * longest / h)).astype(np.int64)
        pts, area = [], []
        for mm in np.unique(m):
            sel = np.flatnonzero(m == mm)
            i, j = np.meshgrid(np.arange(mm), np.arange(mm), indexing="ij")
            up = (i + j <= mm - 1)
            down = (i + j <= mm - 2)
            bary = np.concatenate([np.stack([i[up] + 1 / 3, j[up] + 1 / 3], 1),
                                   np.stack([i[down] + 2 / 3, j[down] + 2 / 3], 1)]) / mm     # (s, 2)
            ab, ac = (b - a)[sel], (c - a)[sel]
            p = a[sel, None, :] + bary[None, :, 0, None] * ab[:, None, :] + bary[None, :, 1, None] * ac[:, None, :]
            pts.append(p.reshape(-1, 3))
            area.append(np.repeat(F.areas[sel] / mm ** 2, len(bary)))
        pts, area = np.concatenate(pts), np.concatenate(area)
        cell = np.floor((pts - self.lo) / h).astype(np.int64)
        cell -= cell.min(axis=0)
        ext = cell.max(axis=0) + 1
        key = cell[:, 0] + ext[0] * (cell[:, 1] + ext[1] * cell[:, 2])
        groups, inverse = np.unique(key, return_inverse=True)
        weight = np.bincount(inverse, weights=area, minlength=len(groups))
        centroid = np.stack([np.bincount(inverse, weights=area * pts[:, k], minlength=len(groups))
                             for k in range(3)], axis=1) / weight[:, None]
        foot, _, _ = self.closest(centroid)
        return foot, weight
