"""The base of the shapes bounded by axis-aligned facets (the box, the L-shape).

A facet is a point (1D), segment (2D) or rectangle (3D) in a plane ``x_a = const``; the distance
to the nearest one is the exact distance to the boundary, and the closest point, its normal at
corners and the chained plane reflections of the mirror images all come from the facets
(:class:`AxisFacets`).  A polygon or polyhedron with slanted sides needs more than this.
"""

import numpy as np

from .domain import _CHUNK, Domain, _norm


class AxisFacets(Domain):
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
