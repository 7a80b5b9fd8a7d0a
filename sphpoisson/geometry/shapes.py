"""The shapes a case solves on (``domain.shape``) and their registry, :data:`SHAPES`.

:func:`make_domain` builds the shape named by ``domain.shape`` from ``domain.box`` (``[[lo, hi],
...]``, one pair per axis):

* ``box``    - the box itself (1D, 2D, 3D).  Parts ``xmin, xmax, ymin, ymax, zmin, zmax`` (as many
  as dimensions), part ``2 a + s`` is the ``lo`` (s = 0) or ``hi`` (s = 1) wall of axis ``a``.
* ``lshape`` - 2D: the box with its upper-right quarter ``[xm, hi_x] x [ym, hi_y]`` removed
  (``xm``, ``ym`` the box midpoints): a re-entrant corner at ``(xm, ym)``.  One part, ``wall``.
* ``disk``   - 2D, ``ball`` - 3D: the largest disk/ball inside the box (centre the box centre,
  radius half the smallest side).  One part, ``wall``.
* ``mesh``   - 2D, 3D: the region a closed polyline / surface mesh (``domain.file``) encloses,
  see :mod:`sphpoisson.geometry.mesh_shape`.  Parts from the mesh's tags, else ``wall``.

Adding a shape
--------------
A class here, subclassing :class:`~sphpoisson.geometry.domain.Domain` (or
:class:`~sphpoisson.geometry.axis_facets.AxisFacets` if its boundary is made of axis-aligned
facets): it declares ``shape``, ``dims`` (the dimensions it exists in) and ``doc``, sets
``parts``, ``measure`` and ``boundary_measure`` in its constructor and implements ``sdf``,
``closest`` and ``wall_points``; and its entry in :data:`SHAPES`.  That is the one place:
``domain.shape`` is validated against the names and dimensions read from :data:`SHAPES`
(:func:`names`, :func:`dims`).  A shape in a module of its own that is imported only when a
case uses it (the mesh) has a :class:`LazyShape` entry, which declares its dimensions too.

Facets and corners of the box and the L-shape
---------------------------------------------
``sdf`` is the distance to the nearest facet (a face, or a segment of the L), not the
max-of-planes bound, which underestimates the distance outside near corners.

Where the closest boundary point is a corner (box edges and corners, L-shape vertices) the
normal is undefined; the normal returned is that of the facet, among those containing the foot,
whose *plane* is farthest from the point (signed distance along its outward normal): the
dominant violated face outside, the nearest face inside.  Exact ties go to the lowest facet
index.  Box facets are numbered like the parts; the L-shape's six segments are numbered ``0: x =
xm`` (``ym <= y <= hi_y``, normal +x, pointing into the removed quarter), ``1: y = ym`` (``xm <=
x <= hi_x``, normal +y), ``2: y = lo_y`` (-y), ``3: x = hi_x`` (``y <= ym``, +x), ``4: y = hi_y``
(``x <= xm``, +y), ``5: x = lo_x`` (-x).  Points with two distinct closest points (the medial
axis) get the lowest-index facet by the same rule.
"""

import importlib
import itertools
import math
from dataclasses import dataclass

import numpy as np

from ..registry import Registry
from .axis_facets import AxisFacets
from .domain import _CHUNK, REL_TOL, Domain, _norm, _per_axis

_AXES = "xyz"


def box_parts(dim):
    """Names of a box's boundary parts, its faces: ``xmin, xmax, ymin, ...`` up to ``dim``."""
    return tuple(f"{_AXES[a]}{s}" for a in range(dim) for s in ("min", "max"))


class Box(AxisFacets):
    """The box ``domain.box`` (1D, 2D, 3D); its parts are its faces.

    ``sdf`` uses the closed form ``|max(q, 0)| + min(max_a q_a, 0)`` with ``q_a =
    max(lo_a - x_a, x_a - hi_a)`` (exact, and exactly 0 on the faces); ``closest`` uses the
    faces (see the module notes for corners).
    """

    shape = "box"
    dims = (1, 2, 3)
    doc = "the box domain.box (1D/2D/3D); parts xmin, xmax, ymin, ymax, zmin, zmax"

    @classmethod
    def part_names(cls, dim):
        return box_parts(dim)

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        d = self.dim
        self.parts = self.part_names(d)
        side = self.hi - self.lo
        self.measure = float(np.prod(side))
        self.boundary_measure = float(sum(2 * np.prod(np.delete(side, a)) for a in range(d)))
        facets = []
        for a in range(d):
            for s, v in ((0, self.lo[a]), (1, self.hi[a])):
                flo, fhi = self.lo.copy(), self.hi.copy()
                flo[a] = fhi[a] = v
                facets.append((flo, fhi, a, 2 * s - 1, 2 * a + s))
        self._set_facets(facets)

    def sdf(self, x):
        x = self._points(x)
        q = np.maximum(self.lo - x, x - self.hi)
        return _norm(np.maximum(q, 0.0)) + np.minimum(q.max(axis=1), 0.0)

    def _images(self, x, radius):
        d_lo, d_hi = x - self.lo, self.hi - x
        use_hi = d_hi < d_lo                          # ties: the lo wall (lower part index)
        wall = np.where(use_hi, self.hi, self.lo)
        sgn = np.where(use_hi, 1.0, -1.0)
        near = np.minimum(d_lo, d_hi) <= radius * (1 + REL_TOL)
        part = 2 * np.arange(self.dim) + use_hi
        im = self._chains(x, wall, sgn, near, part)
        del im["expected"]
        return self._finish_images(im, radius)

    def _dummy_keep(self, x, radius):
        # Every extended cell outside the box, the layers' corners included (no radius cut).
        return self.sdf(x) > 0

    def wall_points(self, dx):
        """Box boundary points.

        Generated, in this order: for each face in part order, the centres of the cell faces of
        the lattice with ``m_a = max(1, round(side_a / dx_a))`` cells per axis lying on it
        (first tangential axis fastest), weight the cell-face measure (1D: the end point,
        weight 1); then, with weight 0 (the faces' cell centres already partition the boundary,
        midpoint rule), 2D: the 4 corners; 3D: the cell-edge midpoints of the 12 edges, the
        edges taken by their pair of fixed axes in the order (x, y), (x, z), (y, z) (i.e. the
        z-, y-, then x-directed edges), the 4 side combinations of a pair lo/hi with the first
        fixed axis fastest, points along the edge increasing; then the 8 corners
        (lexicographic, first axis fastest, lo before hi).  Normals and parts are those of
        :meth:`closest` (corner and edge points: the lowest-index face through them).
        """
        return self.wall_points_range(dx, 0, self.wall_point_count(dx))

    def _wall_blocks(self, dx):
        """The blocks of :meth:`wall_points` in order: ``(fixed axes, their sides, weight,
        count)``, and the cells ``m`` per axis with their spacing ``h``."""
        d = self.dim
        dx = _per_axis(dx, d, "dx")
        side = self.hi - self.lo
        m = np.maximum(1, np.rint(side / dx)).astype(np.int64)
        h = side / m
        blocks = []
        for a in range(d):
            for s in (0, 1):
                blocks.append(([a], [s], float(np.prod(np.delete(h, a)))))
        for k in range(2, d + 1):
            for fixed in itertools.combinations(range(d), k):
                for sides in itertools.product((0, 1), repeat=k):
                    blocks.append((list(fixed), list(reversed(sides)), 0.0))
        counts = [int(np.prod([m[a] for a in range(d) if a not in fixed])) for fixed, _, _ in blocks]
        return [(f, sd, w, c) for (f, sd, w), c in zip(blocks, counts)], m, h

    def wall_point_count(self, dx):
        return sum(c for _, _, _, c in self._wall_blocks(dx)[0])

    def wall_points_range(self, dx, start, stop):
        """The points ``start <= k < stop`` of :meth:`wall_points`, generated block by block
        from their ids (the same bits as the whole set's)."""
        d = self.dim
        blocks, m, h = self._wall_blocks(dx)
        centres = [self.lo[a] + (np.arange(m[a]) + 0.5) * h[a] for a in range(d)]
        ends = [(self.lo[a], self.hi[a]) for a in range(d)]
        xs, ws = [np.empty((0, d))], [np.empty(0)]
        first = 0
        for fixed, sides, weight, count in blocks:       # a loop over the 2 d + (edges, corners) blocks
            lo, hi = max(start - first, 0), min(stop - first, count)
            first += count
            if lo >= hi:
                continue
            free = [a for a in range(d) if a not in fixed]
            local = np.arange(lo, hi, dtype=np.int64)
            pts = np.empty((hi - lo, d))
            for a in free:                                # first free axis fastest
                pts[:, a] = centres[a][local % m[a]]
                local = local // m[a]
            for a, s in zip(fixed, sides):
                pts[:, a] = ends[a][s]
            xs.append(pts)
            ws.append(np.full(hi - lo, weight))
        x = np.concatenate(xs)
        _, normal, part = self.closest(x)
        return x, normal, part, np.concatenate(ws)


class LShape(AxisFacets):
    """2D L-shape: the box minus its upper-right quarter ``Q = [xm, hi_x] x [ym, hi_y]``.

    Six segments (numbered as in the module notes), one part ``wall``.  ``sdf`` is the exact
    distance to the nearest segment with the sign of the inside test (in the open box and not
    in ``Q``).

    Mirror images.  Plain mirroring is ambiguous at the re-entrant corner (the two internal
    walls' mirror images overlap in ``Q``), so this is the rule:

    * On each axis a source reflects across the wall its axis line meets on the nearer side,
      if within ``radius``: on x, ``x = lo_x``, or on the right ``x = xm`` if ``y > ym``, else
      ``x = hi_x``; on y, ``y = lo_y``, or above ``y = ym`` if ``x > xm``, else ``y = hi_y``.
      As for the box, one image per non-empty subset of those walls, in axis order.  So the
      internal walls ``x = xm`` / ``y = ym`` reflect only sources with ``y > ym`` / ``x > xm``,
      the outer box walls and corners work as for the box, and the two convex corners where an
      internal wall meets an outer one, ``(hi_x, ym)`` and ``(xm, hi_y)``, get corner images
      like box corners (this covers the region beyond them).
    * An image is kept only if it is consistent: its expected foot (its projection on all its
      walls: the reflection's foot, or the corner for a chain) is on the boundary and is its
      closest boundary point, within ``1e-12`` relative.  An image across ``x = xm`` that ends
      up closer to ``y = ym`` is dropped (the ``y = ym`` reflection of a lower-right source
      covers that point), and vice versa; images of chains through the removed corner
      ``(hi_x, hi_y)`` are dropped too.  On the diagonal of ``Q``, where both internal walls
      are equally close (within the tolerance), only the ``x = xm`` image is kept.

    This leaves exactly one image per point of ``Q`` near the corner (for a cell-centred
    lattice with ``xm, ym`` on cell faces, images plus interior sites are exactly the lattice
    sites within ``radius`` of the domain), and sources in the lower-left quadrant near the
    corner produce no image there.  Single coverage is guaranteed while ``radius`` is below the
    arms' half-widths; beyond that the walls of different arms can compete.
    """

    shape = "lshape"
    dims = (2,)
    doc = "2D box without its upper-right quarter (re-entrant corner at the box centre); part wall"

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        self.parts = self.part_names(self.dim)
        (lx, ly), (hx, hy) = self.lo, self.hi
        self.mid = 0.5 * (self.lo + self.hi)
        xm, ym = self.mid
        self.measure = 0.75 * float(np.prod(self.hi - self.lo))
        self.boundary_measure = 2.0 * float(np.sum(self.hi - self.lo))
        self._set_facets([
            ((xm, ym), (xm, hy), 0, +1, 0),   # 0: x = xm, into the removed quarter
            ((xm, ym), (hx, ym), 1, +1, 0),   # 1: y = ym
            ((lx, ly), (hx, ly), 1, -1, 0),   # 2: bottom
            ((hx, ly), (hx, ym), 0, +1, 0),   # 3: right, lower arm
            ((lx, hy), (xm, hy), 1, +1, 0),   # 4: top, upper arm
            ((lx, ly), (lx, hy), 0, -1, 0),   # 5: left
        ])
        # Counter-clockwise vertices from (lo_x, lo_y) and the facet of the edge leaving each.
        self._vertices = np.array([(lx, ly), (hx, ly), (hx, ym), (xm, ym), (xm, hy), (lx, hy)])
        self._edge_facet = (2, 3, 1, 0, 4, 5)

    def _inside_test(self, x):
        inbox = np.all((x > self.lo) & (x < self.hi), axis=1)
        return inbox & ~np.all(x >= self.mid, axis=1)

    def sdf(self, x):
        x = self._points(x)
        dist = self._boundary_distance(x)
        return np.where(self._inside_test(x), -dist, dist)

    def _images(self, x, radius):
        (lx, ly), (hx, hy) = self.lo, self.hi
        xm, ym = self.mid
        # The hi-side wall each axis line meets: internal (x = xm / y = ym) or outer.
        hi_wall = np.stack([np.where(x[:, 1] > ym, xm, hx), np.where(x[:, 0] > xm, ym, hy)], axis=1)
        d_lo, d_hi = x - self.lo, hi_wall - x
        use_hi = d_hi < d_lo
        wall = np.where(use_hi, hi_wall, self.lo)
        sgn = np.where(use_hi, 1.0, -1.0)
        near = np.minimum(d_lo, d_hi) <= radius * (1 + REL_TOL)
        im = self._chains(x, wall, sgn, near, np.zeros_like(use_hi, dtype=np.int64))
        # Whether the chain crosses y = ym (the wall that yields to x = xm on ties).
        via_h = np.zeros(len(im["src"]), dtype=bool)
        if len(via_h):
            uses_y = (im["mask"] & 2) > 0
            via_h = uses_y & use_hi[im["src"], 1] & (hi_wall[im["src"], 1] == ym)
        keep = self._consistent(im["pos"], im["expected"], via_h)
        del im["expected"]
        return self._finish_images(im, radius, keep)

    def _consistent(self, pos, expected, via_h):
        keep = np.empty(len(pos), dtype=bool)
        tol = self._atol
        for c in range(0, len(pos), _CHUNK):
            p, e = pos[c:c + _CHUNK], expected[c:c + _CHUNK]
            _, dist, _ = self._facet_geometry(p)
            de = _norm(p - e)
            ok = (np.abs(de - dist.min(axis=1)) <= tol) & (self._boundary_distance(e) <= tol)
            # Diagonal of Q: x = xm (facet 0) wins ties against y = ym.
            ok &= ~(via_h[c:c + _CHUNK] & (dist[:, 0] <= de + tol))
            keep[c:c + _CHUNK] = ok
        return keep

    def wall_points(self, dx):
        """L-shape boundary points.

        Counter-clockwise from ``(lo_x, lo_y)``, along the six segments in turn, each split into
        ``N = max(1, round(length / dx_axis))`` equal intervals (``dx_axis`` the spacing of the
        segment's axis); each segment contributes its start vertex and its interior points, so
        every vertex appears once.  Weights: the interval length inside a segment; at a vertex,
        half of each adjacent interval (trapezoid rule, exact perimeter).  Normals: the
        segment's; at a vertex, the one :meth:`closest` returns there.
        """
        dx = _per_axis(dx, 2, "dx")
        V = self._vertices
        xs, ws, ns = [], [], []
        counts, spacings = [], []
        for k in range(6):
            a, b = V[k], V[(k + 1) % 6]
            axis = 0 if a[1] == b[1] else 1
            length = abs(b[axis] - a[axis])
            N = max(1, int(round(length / dx[axis])))
            t = np.arange(N) / N
            pts = np.repeat(a[None, :], N, axis=0)
            pts[:, axis] = a[axis] + (b[axis] - a[axis]) * t
            xs.append(pts)
            counts.append(N)
            spacings.append(length / N)
            w = np.full(N, length / N)
            ns.append(np.repeat(self._fnormal[self._edge_facet[k]][None, :], N, axis=0))
            ws.append(w)
        for k in range(6):
            ws[k][0] = 0.5 * (spacings[k] + spacings[k - 1])
            _, n_vertex, _ = self.closest(V[k:k + 1])
            ns[k][0] = n_vertex[0]
        x = np.concatenate(xs)
        return x, np.concatenate(ns), np.zeros(len(x), np.int64), np.concatenate(ws)


class _Round(Domain):
    """The largest disk (2D) or ball (3D) inside the box: one part, ``wall``."""

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        self.parts = self.part_names(self.dim)
        self.centre = 0.5 * (self.lo + self.hi)
        self.radius = 0.5 * float(np.min(self.hi - self.lo))

    def sdf(self, x):
        x = self._points(x)
        return _norm(x - self.centre) - self.radius

    def closest(self, x):
        x = self._points(x)
        v = x - self.centre
        r = _norm(v)
        normal = np.zeros_like(x)
        normal[:, 0] = 1.0                              # the centre: +x, any direction would do
        pos = r > 0
        normal[pos] = v[pos] / r[pos, None]
        return self.centre + self.radius * normal, normal, np.zeros(len(x), np.int64)


class Disk(_Round):
    """2D disk of radius ``R`` = half the box's smaller side, centred in the box."""

    shape = "disk"
    dims = (2,)
    doc = "2D: the largest disk inside domain.box; part wall"

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        self.measure = math.pi * self.radius ** 2
        self.boundary_measure = 2.0 * math.pi * self.radius

    def wall_points(self, dx):
        """``N = max(1, round(2 pi R / dx))`` points at angles ``2 pi k / N`` (k = 0 first, at
        +x), counter-clockwise, weight ``2 pi R / N`` each."""
        h = float(np.prod(_per_axis(dx, 2, "dx")) ** 0.5)
        N = max(1, int(round(2 * math.pi * self.radius / h)))
        theta = 2 * math.pi * np.arange(N) / N
        normal = np.stack([np.cos(theta), np.sin(theta)], axis=1)
        x = self.centre + self.radius * normal
        return x, normal, np.zeros(N, np.int64), np.full(N, self.boundary_measure / N)


class Ball(_Round):
    """3D ball of radius ``R`` = half the box's smallest side, centred in the box."""

    shape = "ball"
    dims = (3,)
    doc = "3D: the largest ball inside domain.box; part wall"

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        self.measure = 4.0 / 3.0 * math.pi * self.radius ** 3
        self.boundary_measure = 4.0 * math.pi * self.radius ** 2

    def wall_points(self, dx):
        """Fibonacci sphere: ``N = max(1, round(4 pi R^2 / dx^2))`` points, ``z_k = 1 - (2k+1)/N``,
        azimuth ``k`` golden angles ``pi (3 - sqrt 5)``, k = 0..N-1; weight ``4 pi R^2 / N`` each."""
        h = float(np.prod(_per_axis(dx, 3, "dx")) ** (1.0 / 3.0))
        N = max(1, int(round(self.boundary_measure / h ** 2)))
        k = np.arange(N)
        z = 1.0 - (2.0 * k + 1.0) / N
        rho = np.sqrt(np.maximum(0.0, 1.0 - z * z))
        phi = k * (math.pi * (3.0 - math.sqrt(5.0)))
        normal = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
        normal /= _norm(normal)[:, None]
        x = self.centre + self.radius * normal
        return x, normal, np.zeros(N, np.int64), np.full(N, self.boundary_measure / N)




@dataclass(frozen=True)
class LazyShape:
    """A :data:`SHAPES` entry whose class is imported on first use.

    The mesh shape is imported only by a case that uses it: its modules stay out of
    ``import sphpoisson.geometry``, as do meshio, VTK and scipy, which they import inside the
    functions that use them.  Its dimensions are declared in the entry, so that validating
    ``domain.shape`` imports nothing; :func:`shape_class` checks them against the class's
    ``dims`` when it imports it.

    Attributes
    ----------
    target : str
        ``"module:Class"``, the module relative to this package.
    dims : tuple of int
        The dimensions the shape exists in (the class's ``dims``).
    """

    target: str
    dims: tuple


#: ``domain.shape`` name -> class taking ``(lo, hi)`` (``(lo, hi, file)`` where ``reads_file``),
#: or a :class:`LazyShape` naming it.  Adding a shape is its class and one ``register`` line here.
SHAPES = Registry("shape", key="domain.shape")
SHAPES.register("box", Box)
SHAPES.register("lshape", LShape)
SHAPES.register("disk", Disk)
SHAPES.register("ball", Ball)
SHAPES.register("mesh", LazyShape("mesh_shape:MeshShape", (2, 3)))


def names():
    """Names of the available shapes."""
    return sorted(SHAPES)


def dims(shape):
    """The dimensions ``domain.shape = shape`` exists in, without importing a lazy shape."""
    return tuple(SHAPES.get(shape).dims)


def shape_class(shape):
    """The class of ``domain.shape = shape`` (importing it if its entry is a :class:`LazyShape`)."""
    entry = SHAPES.get(shape)
    if not isinstance(entry, LazyShape):
        return entry
    module, _, name = entry.target.partition(":")
    cls = getattr(importlib.import_module(f".{module}", __package__), name)
    if tuple(cls.dims) != tuple(entry.dims):
        raise TypeError(f"SHAPES[{shape!r}] declares dims {entry.dims}, its class {entry.target} {cls.dims}")
    return cls


def make_domain(shape, box, file=None):
    """The :class:`Domain` of ``domain.shape = shape`` made from ``domain.box``.

    Parameters
    ----------
    shape : str
        A key of :data:`SHAPES`.
    box : array_like (dim, 2)
        ``[[lo, hi], ...]`` with ``lo < hi`` per axis, 1 <= dim <= 3.
    file : str, optional
        ``domain.file``: the geometry of a shape that reads one (``mesh``), else not allowed.

    Raises
    ------
    CaseError
        Unknown shape (:data:`SHAPES`).
    ValueError
        Malformed box, a dimension the shape does not exist in, a missing or
        unexpected file, or a file the shape cannot use.
    """
    if shape not in SHAPES:
        raise SHAPES.unknown(shape)
    b = np.asarray(box, dtype=float)
    if b.ndim != 2 or b.shape[1] != 2 or not 1 <= b.shape[0] <= 3:
        raise ValueError(f"domain.box must be [[lo, hi], ...] for 1 to 3 axes, got {box!r}")
    if not np.all(np.isfinite(b)) or np.any(b[:, 0] >= b[:, 1]):
        raise ValueError(f"domain.box needs finite lo < hi on every axis, got {box!r}")
    cls = shape_class(shape)
    if cls.reads_file != (file is not None):
        raise ValueError(f"domain.shape = {shape!r} " + ("needs domain.file" if cls.reads_file
                                                         else "reads no domain.file"))
    return cls(b[:, 0], b[:, 1], file) if cls.reads_file else cls(b[:, 0], b[:, 1])
