"""The particle stage of an SPH run: generate, partition, gather the halo, build the images."""

import functools

import numpy as np

from .. import boundary, kernels, neighbours
from ..errors import CaseError, guarded
from ..halo import gather_halo, row_boxes, select_halo
from ..particle_set import HeldParticles, ParticleSet
from ..partition import partition
from ..particles import INTERIOR, Lattice, Particles, generate_interior, id_slice


def smoothing_length(case, lattice):
    """``h`` of a lattice case: ``sph.h_over_dx`` times the lattice spacing."""
    return case["sph"]["h_over_dx"] * lattice.spacing


def build_particles(comm, case, timer, exact=None, scene_rows=None, relinkable=False):
    """Generate and partition the particles of an SPH case, gather the halo, build the images.

    Collective.  Returns the :class:`~sphpoisson.particle_set.ParticleSet`: its ``held``
    particles are the owned ones, the halo copies, then the image particles, with their unknown
    numbers and :class:`~sphpoisson.boundary.Links`.  A scene (``particles.file``, or
    ``scene_rows`` given by the Python API) is built by :func:`sphpoisson.scene.build_particles`.
    The stages ``particles``, ``partition``, ``halo`` and ``boundary`` are timed on ``timer``.
    ``relinkable``: the set's ``relink`` gives the links of other boundary data on the same
    particles (repeated solves, :mod:`sphpoisson.pipeline.repeated`).
    """
    if case["particles"]["file"]:
        from .. import scene        # only a scene needs its readers and checks
        return scene.build_particles(comm, case, timer, exact=exact, rows=scene_rows, relinkable=relinkable)
    rank, size = comm.Get_rank(), comm.Get_size()
    lattice, kernel, h, radius, domain, walls, cond = lattice_geometry(case, exact)
    dim = lattice.dim
    periodic = case["boundary"]["periodic"]
    with timer.stage("particles"):
        local, nlayers, key_box = lattice_particles(comm, case, lattice, domain, walls, cond, radius, rank, size)
    with timer.stage("partition"):
        part = partition(comm, local, *key_box)
    if part.n_global == 0:
        where = f" of {case['domain']['file']}" if case["domain"]["shape"] == "mesh" else ""
        raise CaseError(f"particles.n = {case['particles']['n']}: no lattice cell centre lies inside the "
                        f"{case['domain']['shape']}{where}, so there is no unknown to solve for; a finer "
                        f"particles.n (or a larger shape) puts cells inside it")
    with timer.stage("halo"):
        # A relative margin so that pairs exactly at the support radius are never lost.
        halo, halo_unknown = gather_halo(comm, part, radius * (1 + 1e-9))
        held = Particles.concat([part.particles, halo], dim)
        unknown = np.concatenate([part.unknown, halo_unknown])
    with timer.stage("boundary"):
        need_layer = boundary.treatment(case).needs_layer(cond)
        if need_layer:
            layer = boundary.gather_layer(comm, part, walls, domain, [("x", "y", "z").index(a) for a in periodic],
                                          layer_width(radius, lattice), layer_reach(radius, lattice))
        else:
            layer = None
        base = held
        rows = part.particles.kind == INTERIOR
        boxes = row_boxes(part.particles.x[rows], None if part.key is None else part.key[rows])

        def link(cond):
            """The held particles' links under ``cond``, and the images kept (once)."""
            links = guarded(comm, lambda: boundary.boundary_links(case, cond, walls, base, unknown, layer,
                                                                  lattice.spacing))
            if not need_layer:
                return links, None
            made, image_links = guarded(comm, lambda: boundary.build_images(case, cond, walls, domain, layer, radius,
                                                                            lattice.spacing))
            keep = near_rows(boxes, made.x, radius * (1 + 1e-9))
            return boundary.Links.concat([links, image_links.take(keep)]), made.take(keep)

        links, images = link(cond)
        n_images = 0
        if images is not None:
            held = Particles.concat([held, images], dim)
            n_images = len(images)
    relink = (lambda conditions: link(conditions)[0]) if relinkable else None
    return ParticleSet(lattice=lattice, domain=domain, walls=walls, conditions=cond, kernel=kernel, h=h,
                       layers=nlayers, part=part, held=HeldParticles(held, unknown, links),
                       n_halo=len(halo), n_images=n_images, n_layer=0 if layer is None else len(layer["gid"]),
                       relink=relink)


def lattice_geometry(case, exact=None):
    """``(lattice, kernel, h, radius, domain, walls, conditions)`` of a lattice case: what its
    particles are generated, partitioned and linked from.  Not collective."""
    from ..geometry.shapes import make_domain
    lattice = Lattice.from_case(case)
    kernel = kernels.get(case["sph"]["kernel"], lattice.dim)
    h = smoothing_length(case, lattice)
    domain = make_domain(case["domain"]["shape"], case["domain"]["box"], case["domain"]["file"])
    walls = boundary.wall_geometry(domain, case["boundary"]["periodic"])
    return lattice, kernel, h, kernel.support * h, domain, walls, boundary.Conditions(case, walls, exact)


def layer_width(radius, lattice):
    """How far from a wall or periodic face the layer of :func:`sphpoisson.boundary.gather_layer`
    reaches: the images' and the Neumann links' reach (two supports and two spacings, or the
    ``compact6`` closure's sites)."""
    return max(2.0 * radius + 2.0 * lattice.spacing, (boundary.COMPACT6_SITES + 1.0) * lattice.spacing)


def layer_reach(radius, lattice):
    """How far from a rank's owned particles the layer it holds reaches
    (:func:`sphpoisson.boundary.gather_layer`): the halo's ``radius``, then twice the
    :func:`layer_width`.  A link reads particles no farther from the particle it is built for
    than the width: the MLS fit of a dummy at depth ``d`` lies around its mirror point ``2 d``
    inside (within ``2 d + 2.6 dx``), the ``compact6`` sites ``6.5 dx`` along the normal, a
    ``gmls`` fit its nearest layer points; an image's source lies within two supports of the
    image, and the image within the support of a row.  Twice the width covers these with room
    for the corners (a corner dummy's mirror point is ``2 sqrt(dim) d`` away)."""
    return radius + 2.0 * layer_width(radius, lattice)


def lattice_particles(comm, case, lattice, domain, walls, cond, radius, rank, size):
    """Rank ``rank`` of ``size``'s share of a lattice case's particles before the partition: its
    id slice of the interior and of the static boundary particles.  Returns ``(particles,
    nlayers, (lo, hi))``, ``lo``/``hi`` the box the Morton keys are taken over.  Collective on
    ``comm`` (a chaotic set on a shape counts its particles; ``scripts/scale_sim.py`` passes
    ``MPI.COMM_SELF`` and ``rank, size = 0, 1`` for the whole set).
    """
    dim = lattice.dim
    nlayers = boundary.layers(case, lattice, radius)
    interior = generate_interior(case, lattice, *id_slice(lattice.count, rank, size), domain=domain)
    if case["particles"]["distribution"] == "chaotic" and domain.shape != "box":
        interior.volume[:] = domain.measure / max(comm.allreduce(len(interior)), 1)
    interior = boundary.pin(case, cond, walls, lattice, interior)
    n_static = boundary.static_count(case, walls if domain.shape == "box" else domain, lattice, nlayers)
    static = boundary.static_particles(case, domain if boundary.treatment(case).on_wall else walls,
                                       lattice, nlayers, radius, *id_slice(n_static, rank, size))
    pad = np.asarray(nlayers) * lattice.dx
    return Particles.concat([interior, static], dim), nlayers, (lattice.lo - pad, lattice.hi + pad)


def searching(fn):
    """Run a collective stage of ``(comm, case, ...)`` under the case's neighbour search."""
    @functools.wraps(fn)
    def run_with_search(comm, case, *args, **kwargs):
        with neighbours.searching(case["sph"]["neighbour_search"]):
            return fn(comm, case, *args, **kwargs)
    return run_with_search


def near_rows(boxes, x, radius):
    """Indices (increasing) of the points ``x`` within ``radius``, axis by axis, of one of the
    rows' ``boxes`` (:func:`sphpoisson.halo.row_boxes`, as the halo's): the images a rank keeps.
    Not collective."""
    return select_halo(x, boxes, radius)
