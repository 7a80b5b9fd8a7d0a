"""The boundary treatments (``boundary.method``), each a :class:`~.registry.Treatment` and its registration.

A treatment only decides which boundary particles exist; what they carry (their links to the
unknowns) follows from the conditions (:mod:`sphpoisson.boundary.links`), so every treatment
works with every Laplacian form.  The matrix stays symmetric (CG) with ``none``, with
Dirichlet-only ``dummy``/``ghost1``, with ``ghost2`` on planar walls (reflection is an isometry)
and across periodic faces; Neumann extrapolation, curved mirrors and the re-entrant-corner filter
make it non-symmetric (GMRES).

A new treatment is a class here, ending with its ``register(...)`` line (docs/dev/extending.md).
"""

import numpy as np

from ..geometry.domain import extended_count, layers
from ..particles import DUMMY, INTERIOR, PINNED, WALL, Particles
from .registry import Treatment, has_neumann, register


class NoTreatment(Treatment):
    """``none``: no particles outside the domain; the kernel support is truncated at the walls.

    Dirichlet data are imposed on the interior particles of the outermost lattice layer (those
    whose cell touches a Dirichlet wall; chaotic sets: within dx/2 of it), which become known
    values (kind ``PINNED``); Neumann data are not imposed at all (the truncated operator's own
    zero-flux behaviour).  This is "no treatment", to be compared with the others.
    """

    name = "none"
    doc = ("no boundary particles: support truncated at the walls, Dirichlet values on the outermost interior "
           "layer, Neumann not imposed")

    def pin(self, case, cond, domain, lattice, particles):
        """Interior particles next to a Dirichlet wall become known values (kind PINNED)."""
        if not len(domain.parts) or case["task"] != "solve":
            return particles        # (operators are evaluated at every interior particle)
        x = particles.x
        if case["particles"]["distribution"] != "chaotic":
            from ..particles import lattice_sites
            x = lattice_sites(lattice, particles.gid)
        sd = domain.sdf(x)
        _, _, part = domain.closest(x)
        # The links take a boundary particle's condition from the wall closest to its actual
        # position (boundary_links): near a corner between a Dirichlet and a Neumann wall that may
        # differ from its lattice site's, so only particles that are Dirichlet by both are pinned.
        _, _, part_here = domain.closest(particles.x)
        pinned = (sd > -0.5 * lattice.spacing * (1 + 1e-9)) & ~cond.neumann[part] & ~cond.neumann[part_here] & \
            (particles.kind == INTERIOR)
        kind = particles.kind.copy()
        kind[pinned] = PINNED
        return Particles(particles.x, particles.volume, kind, particles.gid)

    def is_symmetric(self, cond, domain):
        return True


register(NoTreatment())


def _wall_particles(case, domain, lattice, start, stop, with_part=False):
    """The wall particles of the wall points with ids ``[start, stop)``
    (:meth:`~sphpoisson.geometry.domain.Domain.wall_points_range`), their ids ``2 N + k``."""
    x, normal, part, weight = domain.wall_points_range(lattice.dx, start, stop)
    # Zero-weight points (box corners and edges, already covered by the faces) carry no volume.
    keep = ~np.isin(part, [k for k, p in enumerate(domain.parts) if p[0] in case["boundary"]["periodic"]])
    keep &= weight > 0
    ids = np.flatnonzero(keep)
    # Half of a wall particle's cell lies outside: volume = (boundary measure) * dx / 2.
    walls = Particles(x[ids], weight[ids] * 0.5 * lattice.spacing, np.full(len(ids), WALL, np.int8),
                      2 * lattice.count + start + ids)
    return (walls, part[ids]) if with_part else walls


class Ghost1(Treatment):
    """``ghost1``: Liu & Liu's type I particles, one layer ON the wall at spacing dx (kind ``WALL``).

    The support is truncated beyond them.  Dirichlet: the wall value; Neumann: the second-order
    one-sided rule from MLS values one and two spacings inside
    (``_extrapolated`` in :mod:`sphpoisson.boundary.links`).  Our reading: the type I repulsive force of
    the book has no role in a scalar solve; the particles carry data.
    """

    name = "ghost1"
    doc = "Liu & Liu type I: one layer of particles on the wall carrying the condition"
    on_wall = True

    def count(self, case, domain, lattice, layers):
        return domain.wall_point_count(lattice.dx)

    def static_particles(self, case, domain, lattice, layers, support_radius, start, stop):
        return _wall_particles(case, domain, lattice, start, stop)

    def is_symmetric(self, cond, domain):
        return not has_neumann(cond)


register(Ghost1())


class Ghost2(Treatment):
    """``ghost2``: Liu & Liu's type II particles, mirror images of the interior across the walls.

    The images (kind ``IMAGE``) are generated on the fly and never partitioned
    (:func:`sphpoisson.boundary.images.mirror_images`).  Dirichlet (antisymmetric mirror)
    ``u_g = 2 g(x_w) - u_i``, Neumann (symmetric) ``u_g = u_i + 2 d q(x_w)``; corner images apply
    the rules in succession (docs/guide/theory.md §6.2).  Curved walls mirror along the
    normal; at the L-shape's re-entrant corner each outside point gets the image from its nearest
    wall only (see :class:`sphpoisson.geometry.shapes.LShape`).
    """

    name = "ghost2"
    doc = ("Liu & Liu type II: mirror images across the walls (antisymmetric for Dirichlet, symmetric for "
           "Neumann, composed at corners)")
    mirrors = True

    def is_symmetric(self, cond, domain):
        return domain.shape == "box"


register(Ghost2())


class Ghost12(Ghost1):
    """``ghost12``: types I and II together, as Liu & Liu's codes use them.

    The wall layer of ``ghost1`` and the mirror images of ``ghost2`` (images of interior particles
    only, so no image falls on a wall particle).  Our reading of "combined": both sets enter the
    sums, each with its own rule; the wall particles then sit where the images' antisymmetric
    rule has its fixed point, so the two agree there.
    """

    name = "ghost12"
    doc = "Liu & Liu types I and II together: the wall layer of ghost1 and the mirror images of ghost2"
    mirrors = True

    def is_symmetric(self, cond, domain):
        return not has_neumann(cond) and domain.shape == "box"


register(Ghost12())


def dummy_layers(case, lattice, support_radius):
    """Dummy layers per axis: ``boundary.layers``, or as many as cover the support
    (:func:`sphpoisson.geometry.domain.layers`); 0 on periodic axes."""
    fixed = case["boundary"]["layers"]
    periodic = case["boundary"]["periodic"]
    cover = layers(lattice.dx, support_radius)
    return tuple(0 if ("x", "y", "z")[a] in periodic else (fixed or cover[a]) for a in range(lattice.dim))


def _box_dummies(lattice, nlayers, start, stop):
    """Every extended-lattice cell ``start <= e < stop`` outside the box (corners included).

    Dummy particles stay on the lattice for every distribution (walls do not move); their ids
    are ``N + e``, independent of the rank count.
    """
    from ..particles import unravel
    ext = tuple(n + 2 * L for n, L in zip(lattice.n, nlayers))
    e = np.arange(start, stop, dtype=np.int64)
    idx = unravel(e, ext) - np.asarray(nlayers)
    outside = np.any((idx < 0) | (idx >= np.asarray(lattice.n)), axis=1)
    e, idx = e[outside], idx[outside]
    x = lattice.lo + (idx + 0.5) * lattice.dx
    n = len(e)
    return Particles(x, np.full(n, lattice.volume), np.full(n, DUMMY, np.int8), lattice.count + e)


def _gmls_neumann_walls(case, domain, lattice, dummies, total, start, stop):
    """The boundary particles of a ``gmls`` Neumann closure: the dummies of the Dirichlet walls,
    and on the Neumann walls the wall particles of ``ghost1`` instead of dummies.

    A Neumann boundary particle's value is a fit of the interior that honours the flux
    (:func:`~sphpoisson.boundary.links.gmls_neumann_links`), and the rows next to a Neumann wall
    fit under the flux themselves (:meth:`sphpoisson.laplacians.gmls.GmlsForm.constrain`).  On
    the wall the fit interpolates; beyond it, it extrapolates, and its coefficients grow fast with
    the depth (order 4: sum |c| 3 at half a spacing, 90 at 1.5, 1500 at 3.5): deep dummies made
    the matrix unstable (eigenvalues of the wrong sign), and one layer half a spacing out left
    rows with negative diagonals; with wall particles and constrained rows GMRES + BoomerAMG
    takes 15-18 iterations from 32^2 to 256^2 at eta = 0.3 (measured on a mixed box).  This
    rank's wall particles are its share ``[start, stop)`` of the dummies' id range (``total``),
    scaled to the wall points'.
    """
    conds = case["boundary"]["conditions"]
    neumann = np.array([conds.get(p, {}).get("type") == "neumann" for p in domain.parts] + [False])
    if not neumann.any():
        return dummies
    if len(dummies):
        _, _, part = domain.closest(dummies.x)
        dummies = dummies.take(np.flatnonzero(~neumann[part]))
    n_wall = domain.wall_point_count(lattice.dx)
    walls, part = _wall_particles(case, domain, lattice, start * n_wall // max(total, 1),
                                  stop * n_wall // max(total, 1), with_part=True)
    return Particles.concat([dummies, walls.take(np.flatnonzero(neumann[part]))], lattice.dim)


class Dummy(Treatment):
    """``dummy``: fixed lattice layers outside the walls covering the support (kind ``DUMMY``).

    Dirichlet: the condition's value at the dummy's own position (exact data); Neumann: the value
    at the dummy's mirror point plus ``2 delta q`` (``delta`` its distance beyond the wall), the
    mirror value a quadratic moving-least-squares interpolant of the interior particles nearby,
    so a link to several unknowns (``_extrapolated`` in :mod:`sphpoisson.boundary.links`).  With
    ``boundary.neumann = "gmls"`` the Neumann walls get the wall particles of ``ghost1`` instead
    of dummies (:func:`_gmls_neumann_walls`), each carrying the fit of
    :func:`~sphpoisson.boundary.links.gmls_neumann_links`.
    """

    name = "dummy"
    doc = "fixed lattice layers outside the walls: exact Dirichlet data, Neumann extrapolated"

    def layers(self, case, lattice, support_radius):
        return dummy_layers(case, lattice, support_radius)

    def count(self, case, domain, lattice, layers):
        return extended_count(lattice.n, layers)

    def static_particles(self, case, domain, lattice, layers, support_radius, start, stop):
        if not any(layers):
            return Particles.concat([], lattice.dim)
        if domain.shape == "box":
            dummies = _box_dummies(lattice, layers, start, stop)
        else:
            idx, x = domain.dummy_sites(lattice.lo, lattice.dx, lattice.n, support_radius, start, stop, nlayers=layers)
            n = len(idx)
            dummies = Particles(x, np.full(n, lattice.volume), np.full(n, DUMMY, np.int8), lattice.count + idx)
        if case["boundary"]["neumann"] == "gmls":
            dummies = _gmls_neumann_walls(case, domain, lattice, dummies, self.count(case, domain, lattice, layers),
                                          start, stop)
        return dummies

    def is_symmetric(self, cond, domain):
        return not has_neumann(cond)


register(Dummy())


class Given(Treatment):
    """``given``: the boundary particles of a scene file, built by :mod:`sphpoisson.scene`.

    The lattice path never builds particles for it: a scene brings kind 1 (Dirichlet value) and
    kind 2 (Neumann flux and normal) particles with its interior.
    """

    name = "given"
    doc = ("the boundary particles of the scene file (particles.file): kind 1 carry a Dirichlet value, kind 2 a "
           "Neumann flux and normal")

    def is_symmetric(self, cond, domain):
        return not has_neumann(cond)


register(Given())
