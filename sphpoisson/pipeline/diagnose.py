"""The consistency diagnostics of a particle set: residuals per particle and its disorder."""

import numpy as np

from .. import resources
from ..particles import lattice_sites


def _lattice_displacement(case, lattice, particles, rows):
    """``|x - x_lattice| / dx`` of interior rows, or None for a chaotic set."""
    if case["particles"]["distribution"] == "chaotic" or case["particles"]["file"]:
        return None
    site = lattice_sites(lattice, particles.gid[rows])
    return np.linalg.norm(particles.x[rows] - site, axis=1) / lattice.spacing


def consistency_diagnostics(comm, case, particles, timer, sums=None):
    """Consistency residuals per particle and globally, and the disorder of the set.

    Collective.  ``particles`` is the :class:`~sphpoisson.particle_set.ParticleSet`; its held
    particles are read only where ``sums`` lack something, so they may have been released when
    ``sums`` hold the nearest neighbours.  ``sums`` are the kernel moments if a pass over the
    pairs already computed them (the assembly's, or an operator pass); otherwise one pass
    computes them.  Returns ``(per_particle, summary)``.
    """
    from .. import consistency, operators
    part = particles.part
    held = particles.held.particles if particles.held is not None else None
    rows = np.flatnonzero(part.unknown >= 0)
    with timer.stage("consistency"):
        if sums is None:
            _, sums, _ = operators.evaluate(held, rows, particles.kernel, particles.h, case["sph"], [], None, None)
        per = consistency.residuals(sums, particles.h)
        nn = sums.get("nearest")
        if nn is None:
            nn = consistency.nearest_distances(held.x, held.x[rows])
        disorder = consistency.disorder(comm, nn, per["C_0^1"],
                                        _lattice_displacement(case, particles.lattice, part.particles, rows))
        # The residuals come from one set of sums; only the requested ones are reported.
        names = consistency.requested(case["diagnostics"]["consistency"] or True)
        # Held through the solve for the output: apart from the heap that the solve reuses.
        per = {name: resources.outside_heap(per[name]) for name in names}
        summary = {"consistency": consistency.summarise(comm, per), "disorder": disorder}
    return per, summary
