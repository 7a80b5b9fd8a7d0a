"""The base of every shape: the queries a shape answers, and what is built from them.

A shape (:mod:`sphpoisson.geometry.shapes`, :mod:`sphpoisson.geometry.mesh_shape`) is a
subclass of :class:`Domain` that sets its ``parts``, ``measure`` and ``boundary_measure`` and
implements ``sdf``, ``closest`` and ``wall_points``.  From ``sdf`` and ``closest`` this class
derives, for every shape alike, the inside test and the lattice mask, the mirror images
(Liu & Liu's type II particles, :meth:`Domain.mirror_images`) and the dummy-particle sites
(:meth:`Domain.dummy_sites`); :meth:`Domain.wall_points` are the boundary (type I) points.

Everything here is pure geometry for the boundary treatments: numpy arrays in, numpy arrays
out, no per-particle Python loops and no MPI.  Every result is an elementwise function of its
inputs (norms are summed in axis order, no reductions across points), so any rank computing the
same points - in any chunking - gets bit-identical results.

``sdf`` is the exact signed Euclidean distance to the boundary (negative inside); ``closest``
returns the closest boundary point, the outward normal there and the part it lies on.  Where the
normal is not defined (corners, the centre of a disk) each shape says which one it returns.
"""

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
    """Base class of the shapes.  Build instances with :func:`~sphpoisson.geometry.shapes.make_domain`.

    A shape declares, as class attributes, ``shape`` (its name in
    :data:`~sphpoisson.geometry.shapes.SHAPES`), ``dims`` (the dimensions it exists in: what
    ``domain.shape`` is validated against), ``doc`` (one line) and, if it is read from
    ``domain.file``, ``reads_file = True``; a shape whose boundary is more than one part,
    ``wall``, says so in :meth:`part_names` (what ``boundary.conditions`` may name).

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
    dims = ()                   # every shape declares its own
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

    @classmethod
    def part_names(cls, dim):
        """The names of the shape's boundary parts in ``dim`` dimensions (its ``parts``; what
        ``boundary.conditions`` may name, checked before a domain is built): one part, ``wall``."""
        return ("wall",)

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
            whose plane is farthest from ``x`` (ties: lowest facet index; see
            :mod:`~sphpoisson.geometry.shapes`); at the centre of a disk/ball, +x.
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

    # ---- mirror images (Liu & Liu's type II particles) -----------------------------------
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
        * lshape: see :class:`~sphpoisson.geometry.shapes.LShape` (box rule per axis among the
          walls the axis line meets, and a consistency check that gives single coverage at the
          re-entrant corner).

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

    def wall_point_count(self, dx):
        """How many points :meth:`wall_points` returns at ``dx``."""
        return len(self.wall_points(dx)[0])

    def wall_points_range(self, dx, start, stop):
        """The points ``start <= k < stop`` of :meth:`wall_points` (their ids ``k``: the
        positions in its order, so a rank's share is an id slice).  This default generates
        every point and keeps the range; the box generates the range alone."""
        return tuple(a[start:stop] for a in self.wall_points(dx))
