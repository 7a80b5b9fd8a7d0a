"""Domain geometry: the shapes a case solves on, as pure vectorised functions of positions.

``domain.shape`` selects one entry of :data:`SHAPES` (name -> class; adding a shape is one entry);
:func:`make_domain` builds it from ``domain.box`` (``[[lo, hi], ...]``, one pair per axis):

* ``box``    - the box itself (1D, 2D, 3D).  Parts ``xmin, xmax, ymin, ymax, zmin, zmax`` (as many
  as dimensions), part ``2 a + s`` is the ``lo`` (s = 0) or ``hi`` (s = 1) wall of axis ``a``.
* ``lshape`` - 2D: the box with its upper-right quarter ``[xm, hi_x] x [ym, hi_y]`` removed
  (``xm``, ``ym`` the box midpoints): a re-entrant corner at ``(xm, ym)``.  One part, ``wall``.
* ``disk``   - 2D, ``ball`` - 3D: the largest disk/ball inside the box (centre the box centre,
  radius half the smallest side).  One part, ``wall``.
* ``mesh``   - 2D, 3D: the region a closed polyline / surface mesh (``domain.file``) encloses,
  see :mod:`sphpoisson.geometry.mesh_shape`.  Parts from the mesh's tags, else ``wall``.

Everything here is pure geometry for the boundary treatments: numpy arrays in, numpy arrays
out, no per-particle Python loops and no MPI.  Every result is an elementwise function of its
inputs (norms are summed in axis order, no reductions across points), so any rank computing the
same points - in any chunking - gets bit-identical results.

Conventions shared by every shape
---------------------------------
``sdf`` is the exact signed Euclidean distance to the boundary (negative inside).  For the box
and the L-shape it is the distance to the nearest facet (a face, or a segment of the L), not the
max-of-planes bound, which underestimates the distance outside near corners.

``closest`` returns the closest boundary point.  Where that point is a corner (box edges and
corners, L-shape vertices) the normal is undefined; the normal returned is that of the facet,
among those containing the foot, whose *plane* is farthest from the point (signed distance
along its outward normal): the dominant violated face outside, the nearest face inside.  Exact
ties go to the lowest facet index.  Box facets are numbered like the parts; the L-shape's six
segments are numbered ``0: x = xm`` (``ym <= y <= hi_y``, normal +x, pointing into the removed
quarter), ``1: y = ym`` (``xm <= x <= hi_x``, normal +y), ``2: y = lo_y`` (-y), ``3: x = hi_x``
(``y <= ym``, +x), ``4: y = hi_y`` (``x <= xm``, +y), ``5: x = lo_x`` (-x).  Points with two
distinct closest points (the medial axis) get the lowest-index facet by the same rule.

Mirror images (ghost particles of type II) are described in :meth:`Domain.mirror_images`, the
dummy-particle sites in :meth:`Domain.dummy_sites`, the boundary (type I) points in
:meth:`Domain.wall_points`.
"""

import itertools
import math

import numpy as np

from ..particles import unravel

#: Relative tolerance (times the domain's length scale) of the geometric decisions: a wall
#: within the mirror radius, an image within it, an image's foot being its closest point.
REL_TOL = 1e-12
#: Relative tolerance of the dummy-site radius cut (the one the layer count uses too).
DUMMY_TOL = 1e-9
# Positions processed per chunk: bounds the (n, facets, d) temporaries to a few tens of MB.
_CHUNK = 1 << 17
_AXES = "xyz"


def _norm(v):
    """Euclidean norm over the last axis, summed in axis order (reproducible bit for bit)."""
    s = v[..., 0] * v[..., 0]
    for a in range(1, v.shape[-1]):
        s = s + v[..., a] * v[..., a]
    return np.sqrt(s)


def _per_axis(value, dim, name):
    v = np.asarray(value, dtype=float)
    if v.ndim == 0:
        v = np.full(dim, float(v))
    if v.shape != (dim,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"{name} must be a positive number or {dim} positive numbers, got {value!r}")
    return v


def layers(dx, radius):
    """Dummy layers per axis that cover ``radius``: ``ceil(radius / dx_a - 1e-9)``.

    The tolerance absorbs the round-off when ``radius / dx_a`` is an integer in exact
    arithmetic (e.g. 2 * 1.5), exactly as :mod:`sphpoisson.boundary` counts them.

    Parameters
    ----------
    dx : sequence of float
        Lattice spacing per axis.
    radius : float
        Radius to cover (the kernel support).

    Returns
    -------
    tuple of int
    """
    return tuple(int(math.ceil(radius / float(d) - 1e-9)) for d in np.atleast_1d(dx))


def extended_count(n, layers):
    """Number of cells of the lattice ``n`` extended by ``layers`` cells on both sides per axis."""
    return int(np.prod([int(na) + 2 * int(la) for na, la in zip(n, layers)], dtype=np.int64))


class Domain:
    """Base class of the shapes.  Build instances with :func:`make_domain`.

    Attributes
    ----------
    shape : str
        Registry name.
    dim : int
    lo, hi : ndarray (dim,)
        The ``domain.box`` the shape is made from (it always contains the shape).
    parts : tuple of str
        Names of the boundary parts; ``closest`` and ``wall_points`` return indices into it.
    measure : float
        ``|Omega|`` (length, area or volume), exact.
    boundary_measure : float
        Size of the boundary (1D: 2, the count of the end points; 2D: perimeter; 3D: area).
    """

    shape = None
    dims = (1, 2, 3)
    doc = ""
    #: Whether the shape is read from ``domain.file`` (its constructor then takes the path).
    reads_file = False

    def __init__(self, lo, hi):
        self.lo = np.array(lo, dtype=float)
        self.hi = np.array(hi, dtype=float)
        self.dim = len(self.lo)
        if self.dim not in self.dims:
            raise ValueError(f"domain.shape = {self.shape!r} needs dim in {list(self.dims)}, "
                             f"got a {self.dim}D box")
        # Length scale of the absolute tolerances: coordinates and sides alike.
        self._scale = float(max(np.max(np.abs(self.lo)), np.max(np.abs(self.hi)),
                                np.max(self.hi - self.lo)))
        self._atol = REL_TOL * self._scale

    def __repr__(self):
        return f"<Domain {self.shape} {self.box.tolist()}>"

    @property
    def box(self):
        """``[[lo, hi], ...]`` as a (dim, 2) array."""
        return np.stack([self.lo, self.hi], axis=1)

    def _points(self, x):
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ValueError(f"expected positions of shape (n, {self.dim}), got {x.shape}")
        return x

    # ---- queries every shape implements -------------------------------------------------
    def sdf(self, x):
        """Exact signed distance to the boundary, negative inside.

        Parameters
        ----------
        x : array_like (n, dim)

        Returns
        -------
        ndarray (n,)
        """
        raise NotImplementedError

    def closest(self, x):
        """Closest boundary point, outward wall normal there, and its part.

        Parameters
        ----------
        x : array_like (n, dim)
            Any points, inside or outside.

        Returns
        -------
        foot : ndarray (n, dim)
            The closest point of the boundary; ``|x - foot| == |sdf(x)|``.
        normal : ndarray (n, dim)
            Outward unit normal of the wall at ``foot``.  At corner feet, the normal of the facet
            whose plane is farthest from ``x`` (ties: lowest facet index; see the module notes);
            at the centre of a disk/ball, +x.
        part : ndarray (n,) int64
            Index into :attr:`parts` of the part ``foot`` lies on (the facet the normal is from).
        """
        raise NotImplementedError

    def inside(self, x):
        """Boolean mask of the points strictly inside: ``sdf(x) < 0``."""
        return self.sdf(x) < 0

    def lattice_mask(self, points):
        """Which lattice sites hold interior particles: nothing more than :meth:`inside`.

        The interior particles of a shape are the cells of the ``domain.box`` lattice whose
        centre is inside the shape (``points`` are those centres); cells cut by a curved or
        re-entrant wall are kept or dropped whole by their centre, so the interior volume is
        ``count * cell volume``, which approaches :attr:`measure` as the lattice is refined.
        """
        return self.inside(points)

    # ---- mirror images (ghost particles of type II) ---------------------------------------
    def mirror_images(self, x, radius):
        """Mirror images of the sources ``x`` across the walls within ``radius``.

        Sources are interior points (points with ``sdf >= 0`` are ignored).  An image is kept
        only if it lies outside (``sdf > 0``) and within ``radius`` of the domain
        (``sdf <= radius * (1 + 1e-12)``).  Each image is produced by a chain of up to ``dim``
        plane reflections: at step ``k`` the point ``p_k`` (the source for k = 0) is reflected
        across a wall, ``p_{k+1} = p_k + 2 dist_k normal_k`` with ``foot_k = p_k + dist_k
        normal_k`` its projection on the wall's plane.  For a chain across several walls the
        later feet lie on the *planes* of those walls, beyond the walls' ends (a box-corner
        image's second foot is outside the box).  Unused trailing steps are identity steps:
        part -1, dist 0, normal 0, foot = the image position, so the formula above holds for
        all ``dim`` steps.

        Per shape:

        * box: for each source and axis, the nearer wall of that axis (ties: the ``lo`` wall)
          if within ``radius``; one image per non-empty subset of those axes, reflected across
          their walls in axis order (a 2D corner source gets 3 images, a 3D one up to 7;
          subsets whose image is farther than ``radius`` from the box are dropped).
        * disk/ball/mesh: one image, ``x + 2 |sdf| n`` across the closest wall point.
        * lshape: see :class:`LShape` (box rule per axis among the walls the axis line meets,
          and a consistency check that gives single coverage at the re-entrant corner).

        Parameters
        ----------
        x : array_like (n, dim)
            Source positions.
        radius : float

        Returns
        -------
        dict of ndarray
            ``src`` (m,) int64 source index, ``pos`` (m, dim) image position, ``steps_part``
            (m, K) int64, ``steps_foot`` (m, K, dim), ``steps_normal`` (m, K, dim),
            ``steps_dist`` (m, K), K = dim.  Ordered by source, then by the subset of axes
            (bit mask, x = 1, y = 2, z = 4) that produced the image.
        """
        x = self._points(x)
        src = np.flatnonzero(self.sdf(x) < 0)
        images = self._images(x[src], float(radius))
        images["src"] = src[images["src"]]
        return images

    def _images(self, x, radius):
        # Default (curved walls): one image across the closest wall point, along its normal.
        d = self.dim
        s = self.sdf(x)
        sel = np.flatnonzero(-s <= radius * (1 + REL_TOL))
        foot, normal, part = self.closest(x[sel])
        dist = -s[sel]
        pos = x[sel] + 2.0 * dist[:, None] * normal
        m = len(sel)
        sp = np.full((m, d), -1, np.int64)
        sp[:, 0] = part
        sf = np.repeat(pos[:, None, :], d, axis=1)
        sf[:, 0] = foot
        sn = np.zeros((m, d, d))
        sn[:, 0] = normal
        sd = np.zeros((m, d))
        sd[:, 0] = dist
        im = {"src": sel, "pos": pos, "steps_part": sp, "steps_foot": sf, "steps_normal": sn,
              "steps_dist": sd, "mask": np.zeros(m, np.int64)}
        return self._finish_images(im, radius)

    def _empty_images(self):
        d = self.dim
        return {"src": np.empty(0, np.int64), "pos": np.empty((0, d)),
                "steps_part": np.empty((0, d), np.int64), "steps_foot": np.empty((0, d, d)),
                "steps_normal": np.empty((0, d, d)), "steps_dist": np.empty((0, d)), "mask": np.empty(0, np.int64)}

    def _finish_images(self, im, radius, keep=None):
        """Apply the keep rule (outside, within radius) and order by (source, subset)."""
        s = self.sdf(im["pos"])
        ok = (s > 0) & (s <= radius * (1 + REL_TOL))
        if keep is not None:
            ok &= keep
        order = np.lexsort((im["mask"][ok], im["src"][ok]))
        out = {k: v[ok][order] for k, v in im.items()}
        del out["mask"]
        return out

    # ---- dummy particles ------------------------------------------------------------------
    def _dummy_keep(self, x, radius):
        s = self.sdf(x)
        return (s > 0) & (s <= radius * (1 + DUMMY_TOL))

    def dummy_sites(self, lattice_lo, dx, n, radius, start=0, stop=None, nlayers=None):
        """Dummy-particle sites: the extended-lattice cells outside the domain within ``radius``.

        The extended lattice has cells ``lattice_lo + (i + 1/2) dx`` with ``-L_a <= i_a < n_a +
        L_a``, ``L = layers(dx, radius)`` (or ``nlayers``), numbered lexicographically from 0,
        first axis fastest (``e``, as in :mod:`sphpoisson.boundary`).  A cell is a dummy site
        if its centre is outside (``sdf > 0``) and ``sdf <= radius * (1 + 1e-9)``; for the box
        the radius cut is not applied, so every extended cell outside the box (corners
        included) is kept, exactly as the current ``dummy`` treatment builds them.

        Only the index range ``start <= e < stop`` is examined (a rank's own slice; slices of a
        partition of ``[0, extended_count)`` give the full set, bit for bit), in chunks.

        Parameters
        ----------
        lattice_lo : array_like (dim,)
        dx : float or array_like (dim,)
        n : sequence of int (dim,)
            Cells per axis of the (unextended) lattice.
        radius : float
        start, stop : int, optional
            Index range; default the whole extended lattice.
        nlayers : sequence of int, optional
            Layers per axis to use instead of ``layers(dx, radius)``; pass the layers an
            index range was computed from (``extended_count(n, nlayers)``) so that ``e``
            means the same cell in both.

        Returns
        -------
        index : ndarray (k,) int64
            Lexicographic index ``e`` of each site, increasing.
        x : ndarray (k, dim)
            Its cell centre.
        """
        d = self.dim
        lattice_lo = np.asarray(lattice_lo, dtype=float).reshape(d)
        dx = _per_axis(dx, d, "dx")
        n = tuple(int(v) for v in n)
        L = layers(dx, radius) if nlayers is None else tuple(int(v) for v in nlayers)
        if len(n) != d or len(L) != d:
            raise ValueError(f"dummy_sites needs {d} cell counts and layer counts, got {n} and {L}")
        ext = tuple(na + 2 * la for na, la in zip(n, L))
        total = extended_count(n, L)
        stop = total if stop is None else min(int(stop), total)
        start = max(int(start), 0)
        idx_out, x_out = [np.empty(0, np.int64)], [np.empty((0, d))]
        for c0 in range(start, stop, _CHUNK):
            e = np.arange(c0, min(c0 + _CHUNK, stop), dtype=np.int64)
            idx = unravel(e, ext) - np.asarray(L)
            # Same expression as boundary.generate_boundary, hence the same bits.
            x = lattice_lo + (idx + 0.5) * dx
            keep = self._dummy_keep(x, radius)
            idx_out.append(e[keep])
            x_out.append(x[keep])
        return np.concatenate(idx_out), np.concatenate(x_out)

    # ---- boundary points (type I) ---------------------------------------------------------
    def wall_points(self, dx):
        """Points on the boundary at spacing about ``dx``, with what each represents.

        Parameters
        ----------
        dx : float or array_like (dim,)
            Target spacing (per axis for the box and the L-shape; curved walls use
            ``prod(dx) ** (1/dim)``).

        Returns
        -------
        x : ndarray (k, dim)
            On the boundary, in a deterministic order (see each shape).
        normal : ndarray (k, dim)
            Outward unit normal (at corners, the one :meth:`closest` returns there).
        part : ndarray (k,) int64
        weight : ndarray (k,)
            Boundary measure the point represents (2D length, 3D area, 1D 1); the weights sum
            to :attr:`boundary_measure` up to round-off.
        """
        raise NotImplementedError


class _Facets(Domain):
    """Shapes bounded by axis-aligned facets (box faces, L segments): exact distances by facet.

    Facet ``f`` is the set ``flo[f] <= x <= fhi[f]`` with ``flo == fhi == fval`` on its normal
    axis ``faxis``; its outward normal is ``fsgn * e_faxis`` and it belongs to part ``fpart``.
    The distance to a facet is the distance to its clamp, which is exact and gives the same
    bits for two facets sharing a corner foot (the tie rule of ``closest`` relies on it).
    """

    def _set_facets(self, facets):
        # facets: list of (lo_corner, hi_corner, axis, sign, part)
        self._flo = np.array([f[0] for f in facets], dtype=float)
        self._fhi = np.array([f[1] for f in facets], dtype=float)
        self._faxis = np.array([f[2] for f in facets], dtype=np.int64)
        self._fsgn = np.array([f[3] for f in facets], dtype=float)
        self._fpart = np.array([f[4] for f in facets], dtype=np.int64)
        self._fval = self._flo[np.arange(len(facets)), self._faxis]
        self._fnormal = np.zeros((len(facets), self.dim))
        self._fnormal[np.arange(len(facets)), self._faxis] = self._fsgn

    def _facet_geometry(self, x):
        """Feet (n, F, d), distances (n, F) and signed plane distances (n, F) for every facet."""
        feet = np.minimum(np.maximum(x[:, None, :], self._flo), self._fhi)
        dist = _norm(x[:, None, :] - feet)
        plane = self._fsgn * (x[:, self._faxis] - self._fval)
        return feet, dist, plane

    def _boundary_distance(self, x):
        """Unsigned distance to the boundary (min over facets), chunked."""
        out = np.empty(len(x))
        for c in range(0, len(x), _CHUNK):
            out[c:c + _CHUNK] = self._facet_geometry(x[c:c + _CHUNK])[1].min(axis=1)
        return out

    def _closest_facet(self, x):
        """Index of the facet ``closest`` reports, and the feet on every facet."""
        feet, dist, plane = self._facet_geometry(x)
        tied = dist == dist.min(axis=1)[:, None]
        # Among the facets at the minimal distance: farthest plane first, then lowest index.
        f = np.argmax(np.where(tied, plane, -np.inf), axis=1)
        return f, feet

    def closest(self, x):
        x = self._points(x)
        foot = np.empty_like(x)
        f = np.empty(len(x), dtype=np.int64)
        for c in range(0, len(x), _CHUNK):
            fc, feet = self._closest_facet(x[c:c + _CHUNK])
            f[c:c + _CHUNK] = fc
            foot[c:c + _CHUNK] = feet[np.arange(len(fc)), fc]
        return foot, self._fnormal[f], self._fpart[f]

    def _chains(self, x, wall, sgn, near, part):
        """Chained plane reflections of the sources ``x`` (all inside).

        On axis ``a`` source ``i`` has one candidate wall, the plane ``x_a = wall[i, a]`` with
        outward normal ``sgn[i, a] e_a``, usable if ``near[i, a]``.  One image per non-empty
        subset of usable axes, reflected in axis order.  Also returns the expected foot of each
        image (its projection on all its walls at once: the foot, or the corner, the image
        should be closest to) and the subset's bit mask.
        """
        n, d = x.shape
        chunks = []
        for mask in range(1, 1 << d):
            axes = [a for a in range(d) if mask >> a & 1]
            sel = np.flatnonzero(np.all(near[:, axes], axis=1))
            m = len(sel)
            if not m:
                continue
            p = x[sel].copy()
            expected = p.copy()
            sp = np.full((m, d), -1, dtype=np.int64)
            sf = np.empty((m, d, d))
            sn = np.zeros((m, d, d))
            sd = np.zeros((m, d))
            for k, a in enumerate(axes):
                w, s = wall[sel, a], sgn[sel, a]
                sd[:, k] = s * (w - p[:, a])
                sf[:, k] = p
                sf[:, k, a] = w
                sn[:, k, a] = s
                sp[:, k] = part[sel, a]
                p[:, a] = w + (w - p[:, a])
                expected[:, a] = w
            sf[:, len(axes):] = p[:, None, :]     # identity steps
            chunks.append({"src": sel, "pos": p, "steps_part": sp, "steps_foot": sf,
                           "steps_normal": sn, "steps_dist": sd, "mask": np.full(m, mask, np.int64),
                           "expected": expected})
        if not chunks:
            im = self._empty_images()
            im["expected"] = np.empty((0, d))
            return im
        return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}


def box_parts(dim):
    """Names of a box's boundary parts, its faces: ``xmin, xmax, ymin, ...`` up to ``dim``."""
    return tuple(f"{_AXES[a]}{s}" for a in range(dim) for s in ("min", "max"))


class Box(_Facets):
    """The box ``domain.box`` (1D, 2D, 3D); its parts are its faces.

    ``sdf`` uses the closed form ``|max(q, 0)| + min(max_a q_a, 0)`` with ``q_a =
    max(lo_a - x_a, x_a - hi_a)`` (exact, and exactly 0 on the faces); ``closest`` uses the
    faces (see the module notes for corners).
    """

    shape = "box"
    doc = "the box domain.box (1D/2D/3D); parts xmin, xmax, ymin, ymax, zmin, zmax"

    def __init__(self, lo, hi):
        super().__init__(lo, hi)
        d = self.dim
        self.parts = box_parts(d)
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
        d = self.dim
        dx = _per_axis(dx, d, "dx")
        side = self.hi - self.lo
        m = np.maximum(1, np.rint(side / dx)).astype(np.int64)
        h = side / m
        centres = [self.lo[a] + (np.arange(m[a]) + 0.5) * h[a] for a in range(d)]
        ends = [(self.lo[a], self.hi[a]) for a in range(d)]
        xs, ws = [], []

        def block(fixed, sides, weight):
            free = [a for a in range(d) if a not in fixed]
            grids = np.meshgrid(*[centres[a] for a in free], indexing="ij") if free else []
            count = int(np.prod([m[a] for a in free])) if free else 1
            pts = np.empty((count, d))
            for a, g in zip(free, grids):
                pts[:, a] = g.ravel(order="F")            # first free axis fastest
            for a, s in zip(fixed, sides):
                pts[:, a] = ends[a][s]
            xs.append(pts)
            ws.append(np.full(count, weight))

        for a in range(d):
            for s in (0, 1):
                block([a], [s], float(np.prod(np.delete(h, a))))
        for k in range(2, d + 1):
            for fixed in itertools.combinations(range(d), k):
                for sides in itertools.product((0, 1), repeat=k):
                    block(list(fixed), list(reversed(sides)), 0.0)
        x = np.concatenate(xs)
        _, normal, part = self.closest(x)
        return x, normal, part, np.concatenate(ws)


class LShape(_Facets):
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
        self.parts = ("wall",)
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
        self.parts = ("wall",)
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


#: ``domain.shape`` name -> class taking ``(lo, hi)`` (``(lo, hi, file)`` where ``reads_file``).
#: Adding a shape is one entry; a ``"module:Class"`` string is imported on first use (a shape
#: in its own module subclasses :class:`Domain`, so this module cannot import it up front).
SHAPES = {"box": Box, "lshape": LShape, "disk": Disk, "ball": Ball, "mesh": "mesh_shape:MeshShape"}


def names():
    """Names of the available shapes."""
    return sorted(SHAPES)


def shape_class(shape):
    """The class of ``domain.shape = shape`` (importing it if it is registered by name)."""
    cls = SHAPES[shape]
    if isinstance(cls, str):
        import importlib
        module, _, name = cls.partition(":")
        cls = getattr(importlib.import_module(f".{module}", __package__), name)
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
    ValueError
        Unknown shape, malformed box, a dimension the shape does not exist in, a missing or
        unexpected file, or a file the shape cannot use.
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown domain.shape {shape!r}; choose one of {', '.join(names())}")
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
