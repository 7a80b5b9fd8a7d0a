"""Building a scene's particle set: the :class:`~sphpoisson.particle_set.ParticleSet` of
:func:`sphpoisson.pipeline.build_particles`, for a scene.

The scene is partitioned like any other particle set, its volumes estimated where the file has
none, its halo gathered, and its boundary particles linked to the unknowns
(:func:`given_links`, the rules of :mod:`sphpoisson.scene`).
"""

from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from .. import kernels
from ..boundary import Links, gmls_neumann_links, mls_coefficients
from ..errors import CaseError, tally
from ..halo import gather_halo, gather_near
from ..neighbours import pair_chunks
from ..partition import Partition, partition
from ..particle_set import HeldParticles, ParticleSet
from ..particles import INTERIOR, Particles, bounding_box
from .checks import DIRICHLET, NEUMANN, UNKNOWN, field_names, load


class PointField:
    """A point array known at given positions (the owned particles), looked up by position.

    Stands where an expression stands (``at(points)``): the pipeline evaluates the source and
    the exact solution at owned particles only, whose positions are unique (coincident
    particles are refused).
    """

    def __init__(self, x, values, key):
        from scipy.spatial import cKDTree
        self.tree, self.values, self.key = cKDTree(x), np.asarray(values, dtype=np.float64), key

    def at(self, points):
        dist, idx = self.tree.query(np.asarray(points, dtype=np.float64))
        if len(idx) and np.max(dist) > 0:
            raise ValueError(f"{self.key}: a field of the scene is only known at its own particles")
        return self.values[idx]


@dataclass(frozen=True)
class Spacing:
    """What the pipeline reads of a lattice, for a scene: its dimension and ``dx``."""

    dim: int
    spacing: float

    @property
    def dx(self):
        return np.full(self.dim, self.spacing)


class GivenConditions:
    """The boundary conditions of a scene, as the pipeline asks them of :class:`boundary.Conditions`."""

    def __init__(self, scene):
        self.parts = ("dirichlet", "neumann")
        self.neumann = np.array([False, True])
        self.present = np.array([scene.n_dirichlet > 0, scene.n_neumann > 0])
        self.periodic = ()

    @property
    def pure_neumann(self):
        return not self.present[0]


def _bounds(comm, x, dim):
    lo, hi = (np.full(dim, np.inf), np.full(dim, -np.inf)) if not len(x) else bounding_box(x)
    comm.Allreduce(MPI.IN_PLACE, lo, op=MPI.MIN)
    comm.Allreduce(MPI.IN_PLACE, hi, op=MPI.MAX)
    pad = 1e-9 * max(float(np.max(hi - lo)), 1e-300)
    return lo - pad, hi + pad


def _coincident(comm, scene, owned):
    """Stop every rank if two particles share a position.  Collective."""
    from scipy.spatial import cKDTree
    pairs = cKDTree(owned.x).query_pairs(0.0, output_type="ndarray") if len(owned) > 1 else np.zeros((0, 2), int)
    ids = owned.gid[pairs]
    first = tuple(int(v) for v in ids[np.argmin(ids.min(axis=1))]) if len(ids) else None
    total, example = tally(comm, len(np.unique(ids)), first)
    if total:
        a, b = sorted(example)
        raise CaseError(f"particles.file {scene.path}: points: coincident particles (the same position) at "
                        f"{total} particle(s), e.g. rows {a} and {b}")


def _isolated(comm, scene, owned, held, radius):
    """Stop every rank if an unknown has no other particle within the kernel support ``radius``:
    its row would be empty (a zero diagonal) and the solver would not converge.  Collective.

    ``held`` holds every particle within ``radius`` of an owned one (the halo), so the nearest
    other held particle of an owned unknown is its nearest particle of the whole set.
    """
    from scipy.spatial import cKDTree
    mine = np.flatnonzero(owned.kind == UNKNOWN)
    nearest = np.full(len(mine), np.inf)
    if len(mine) and len(held) > 1:
        nearest = cKDTree(held.x).query(owned.x[mine], k=2)[0][:, 1]     # [:, 0] is the particle itself
    lonely = mine[nearest >= radius]
    first = None
    if len(lonely):
        k = lonely[np.argmin(owned.gid[lonely])]
        first = (int(owned.gid[k]), ", ".join(f"{v:.6g}" for v in owned.x[k]))
    total, example = tally(comm, len(lonely), first)
    if total:
        raise CaseError(f"particles.file {scene.path}: points: an unknown (kind 0) with no other particle within "
                        f"the kernel support (radius {radius:.6g}) at {total} particle(s), e.g. row {example[0]} "
                        f"at ({example[1]}): its row would be empty; increase sph.h or sph.h_over_dx, or remove "
                        "the particle")


def _as_rows_partition(part):
    """``part`` with every owned particle as a row, so that the halo covers every one's support."""
    p = part.particles
    everyone = Particles(p.x, p.volume, np.full(len(p), INTERIOR, np.int8), p.gid)
    return Partition(everyone, part.unknown, part.n_local, part.n_global, part.row0, key=part.key)


def _shepard_volumes(comm, part, kernel, h):
    """``V_i = 1 / sum_j W(r_ij, h)`` of every owned particle, over every particle.  Collective."""
    halo, _ = gather_halo(comm, _as_rows_partition(part), kernel.support * h * (1 + 1e-9))
    own = part.particles.x
    all_x = np.concatenate([own, halo.x])
    total = np.zeros(len(own))
    chunk = 1 << 15
    for start, i, j, r in pair_chunks(own, all_x, kernel.support * h, chunk=chunk):
        m = min(chunk, len(own) - start)
        total[start:start + m] += np.bincount(i, weights=kernel.W(r, h), minlength=m)
    return 1.0 / total


def _mean_spacing(comm, volume, dim):
    s = comm.allreduce(np.array([np.sum(volume ** (1.0 / dim)), len(volume)], dtype=np.float64))
    return float(s[0] / s[1])


def given_links(comm, scene, part, held, unknown, dx, exact, sph=None):
    """Links of every held particle of a scene (its boundary particles' data) and its held kind 2
    particles as ``(x, normal, flux)`` (None without any).  Collective.

    The rules of :func:`_given_links`, without the size of the layer it gathered.
    """
    return _given_links(comm, scene, part, held, unknown, dx, exact, sph)[:2]


def _given_links(comm, scene, part, held, unknown, dx, exact, sph=None):
    """:func:`given_links` and the unknowns of the Neumann layer held for them.  Collective.

    Kind 1: the known value (array, else ``problem.exact``); kind 2: the one-sided Neumann rule
    of :mod:`sphpoisson.scene` (for ``sph.laplacian = "gmls"`` the flux-honouring fit of
    :func:`sphpoisson.boundary.gmls_neumann_links`, of the rows' order), with the unknowns near every kind 2 particle gathered on every rank
    in file-id order, so that the links are the same on every rank count.
    """
    links = Links.interior(unknown)
    dirichlet = np.flatnonzero(held.kind == DIRICHLET)
    if "value" in scene.data:
        g = scene.fetch(comm, held.gid[dirichlet], "value")
    else:
        g = exact.at(held.x[dirichlet]) if not isinstance(exact, PointField) else \
            scene.fetch(comm, held.gid[dirichlet], "exact")
    links = links.replaced(dirichlet, Links(np.full(len(dirichlet), -1), np.zeros(len(dirichlet)), g))
    if not scene.n_neumann:
        return links, None, 0
    neu = np.flatnonzero(held.kind == NEUMANN)
    normal = scene.fetch(comm, held.gid[neu], "normal")
    if "flux" in scene.data:
        q = scene.fetch(comm, held.gid[neu], "flux")
    else:
        q = np.einsum("na,na->n", exact.derivatives(held.x[neu])[1], normal)
    gmls = sph is not None and sph["laplacian"] == "gmls"
    xs, us = _neumann_layer(comm, part, dx, held.x[neu], reach=GMLS_REACH if gmls else None)
    if not len(xs):
        raise CaseError(f"particles.file {scene.path}: no unknown near the Neumann (kind 2) particles")
    x = held.x[neu]
    if gmls:
        # On the wall a fit of the GMLS order that honours the flux (as on built-in walls).
        found, fit = gmls_neumann_links(xs, us, x, x, normal, q, sph["order"])
        if found.all():
            return links.replaced(neu, fit), (x, normal, q), len(xs)
    i1, c1 = mls_coefficients(xs, x - dx * normal, dx)
    i2, c2 = mls_coefficients(xs, x - 2.0 * dx * normal, dx)
    ext = Links.padded(np.hstack([us[i1], us[i2]]), np.hstack([4.0 / 3.0 * c1, -1.0 / 3.0 * c2]),
                       2.0 * dx * q / 3.0)
    return links.replaced(neu, ext), (x, normal, q), len(xs)


#: Spacings from a kind 2 particle within which the ``gmls`` Neumann fits find their points.
GMLS_REACH = 8.0


def _neumann_layer(comm, part, dx, near, reach=None):
    """The unknowns within reach of the kind 2 particles ``near`` (those this rank holds), in
    file-id order: the owners' data, through the halo's point-to-point exchange
    (:func:`sphpoisson.halo.gather_near`), so every rank that holds one computes the same links
    from it.  Collective.

    The reach is that of the MLS probes, ``dx`` and ``2 dx`` inside a particle with the points
    within ``MLS_RADIUS * dx`` of them, or ``reach`` spacings (the ``gmls`` fits, which take the
    nearest points, ties by file id).
    """
    from scipy.spatial import cKDTree
    from ..boundary import MLS_RADIUS
    p = part.particles
    within = ((2.0 + MLS_RADIUS) if reach is None else reach) * dx * (1 + 1e-9)
    got = gather_near(comm, part, p.kind == INTERIOR, _cell_boxes(near, 4.0 * within), within)
    keep = np.zeros(len(got["x"]), dtype=bool)
    if len(near) and len(keep):
        keep = np.isfinite(cKDTree(near).query(got["x"], distance_upper_bound=within)[0])
    return got["x"][keep], got["unknown"][keep]


def _cell_boxes(x, side):
    """Tight boxes ``(k, 2 dim)`` of the points ``x`` grouped by the cells of side ``side`` they
    fall in: boxes that follow a curved wall, where one bounding box would hold its inside too.
    Not collective."""
    dim = x.shape[1]
    if not len(x):
        return np.empty((0, 2 * dim))
    cell = np.floor(x / side).astype(np.int64)
    order = np.lexsort(cell.T[::-1])
    cell, xs = cell[order], x[order]
    first = np.flatnonzero(np.r_[True, np.any(cell[1:] != cell[:-1], axis=1)])
    return np.hstack([np.minimum.reduceat(xs, first, axis=0), np.maximum.reduceat(xs, first, axis=0)])


def build_particles(comm, case, timer, exact=None, rows=None, relinkable=False):
    """Read, validate and partition a scene, gather the halo, link the boundary particles.

    Collective.  Returns the :class:`~sphpoisson.particle_set.ParticleSet` of
    :func:`sphpoisson.pipeline.build_particles` (``lattice`` a :class:`Spacing`, ``domain`` and
    ``walls`` None, ``conditions`` a :class:`GivenConditions`) with ``fields``: the problem's
    entries given as fields, as :class:`PointField` objects at the owned particles, and
    ``scene``.  ``rows`` are the API's arrays instead of the file.  ``relinkable``: the set's
    ``relink(scene, exact)`` gives the links and flux points of other boundary data on the same
    particles (:func:`given_links`; repeated solves, :mod:`sphpoisson.pipeline.repeated`).
    """
    dim = case["domain"]["dim"]
    with timer.stage("particles"):
        scene = load(comm, case, rows)
    with timer.stage("partition"):
        lo, hi = _bounds(comm, scene.particles.x, dim)
        part = partition(comm, scene.particles, lo, hi)
    return complete_particles(comm, case, timer, scene, part, exact, relinkable, estimate_volumes=not scene.has_volume)


def moved_particles(comm, case, timer, particles, x, volume=None, exact=None):
    """The particle set of a scene whose particles moved, each rank passing the new positions
    (and volumes) of its rows of the scene: the same owners, a new halo and new links.

    Collective.  ``particles`` is the set before the move (built ``relinkable``).  Volumes not
    given are those of the set, or Shepard's estimate again where the scene had none.
    """
    scene, part = particles.scene, particles.part
    scene.particles.x[:] = x
    if volume is not None:
        scene.particles.volume[:] = volume
    owned = part.particles
    owned.x[:] = _fetch_rows(comm, scene, owned.gid, scene.particles.x)
    if volume is not None:
        owned.volume[:] = _fetch_rows(comm, scene, owned.gid, scene.particles.volume)
    return complete_particles(comm, case, timer, scene, part, exact, True,
                              estimate_volumes=volume is None and not scene.has_volume)


def _fetch_rows(comm, scene, gid, values):
    """``values`` (this rank's rows of the scene) at the particles with file ids ``gid``.  Collective."""
    data, scene.data = scene.data, {"_": values}
    try:
        return scene.fetch(comm, gid, "_")
    finally:
        scene.data = data


def complete_particles(comm, case, timer, scene, part, exact=None, relinkable=False, estimate_volumes=False):
    """The particle set of a partitioned scene: coincident particles refused, Shepard volumes,
    ``dx`` and ``h``, the halo, the fields and the links.  Collective."""
    dim = case["domain"]["dim"]
    kernel = kernels.get(case["sph"]["kernel"], dim)
    sph = case["sph"]
    with timer.stage("partition"):
        # Before any pair search (which refuses coincident particles).  Particles at one position
        # have one Morton key, hence one owner: the owned particles alone show every such pair.
        _coincident(comm, scene, part.particles)
        if estimate_volumes:
            lo, hi = _bounds(comm, part.particles.x, dim)
            n_total = comm.allreduce(len(part.particles))
            dx0 = (float(np.prod(np.maximum(hi - lo, 1e-300))) / max(n_total, 1)) ** (1.0 / dim)
            part.particles.volume[:] = _shepard_volumes(comm, part, kernel, sph["h"] or sph["h_over_dx"] * dx0)
        dx = _mean_spacing(comm, part.particles.volume[part.particles.kind == UNKNOWN], dim)
        h = sph["h"] or sph["h_over_dx"] * dx
    radius = kernel.support * h
    with timer.stage("halo"):
        halo, halo_unknown = gather_halo(comm, part, radius * (1 + 1e-9))
        held = Particles.concat([part.particles, halo], dim)
        unknown = np.concatenate([part.unknown, halo_unknown])
        _isolated(comm, scene, part.particles, held, radius)
    with timer.stage("boundary"):
        fields = {role: PointField(part.particles.x, scene.fetch(comm, part.particles.gid, role), f"problem.{role}")
                  for role in field_names(case)}
        links, flux_points, n_layer = _given_links(comm, scene, part, held, unknown, dx, fields.get("exact", exact),
                                                   sph)
    relink = None
    if relinkable:
        def relink(scene, exact):
            return given_links(comm, scene, part, held, unknown, dx, exact, sph)
    return ParticleSet(lattice=Spacing(dim, dx), domain=None, walls=None, conditions=GivenConditions(scene),
                       kernel=kernel, h=h, layers=(0,) * dim, part=part, held=HeldParticles(held, unknown, links),
                       n_halo=len(halo), n_images=0, n_layer=n_layer, fields=fields, scene=scene,
                       flux_points=flux_points, relink=relink)
