"""The boundary-treatment protocol and its registry; it knows no treatment.

A treatment (``boundary.method``) is a :class:`Treatment` subclass that declares what the
pipeline asks of it: the layers padding the partition box, the static boundary particles
(generated with the interior and partitioned with it) and the size of their id range, whether
interior particles are pinned, whether type II mirror images are added, whether the matrix
stays symmetric.  The treatments themselves are in :mod:`sphpoisson.boundary.treatments`, each
a class followed by its :func:`register` call.
"""

import numpy as np

from ..particles import Particles
from ..registry import Registry


class Treatment:
    """A boundary treatment: which boundary particles a case builds.

    A subclass sets the class attributes and overrides the methods that differ from these
    defaults (no layers, no static particles, nothing pinned, not symmetric).  Every method is
    not collective: each rank calls it on its own data with the same arguments.

    Attributes
    ----------
    name : str
        The value of ``boundary.method`` that selects it.
    doc : str
        One line for ``sphpoisson info``.
    mirrors : bool
        Whether the case adds type II mirror images of the interior particles across the walls
        (:func:`sphpoisson.boundary.images.build_images`).
    on_wall : bool
        Whether the static particles are type I particles on the real walls: they are then
        generated from the domain with its periodic faces (and drop those), not from the walls
        widened along the periodic axes.
    """

    name = ""
    doc = ""
    mirrors = False
    on_wall = False

    def layers(self, case, lattice, support_radius):
        """Boundary layers per axis (the padding of the partition box, in lattice cells)."""
        return (0,) * lattice.dim

    def count(self, case, domain, lattice, layers):
        """Size of the id range the static boundary particles are generated from."""
        return 0

    def static_particles(self, case, domain, lattice, layers, support_radius, start, stop):
        """The static boundary particles with ids in ``[start, stop)`` of :meth:`count`'s range."""
        return Particles.concat([], lattice.dim)

    def pin(self, case, cond, domain, lattice, particles):
        """The interior particles with those that carry Dirichlet data made known values."""
        return particles

    def is_symmetric(self, cond, domain):
        """Whether the treatment keeps ``-V L`` symmetric (given a symmetric Laplacian form).

        The default is False: GMRES solves either matrix, CG only a symmetric one.
        """
        return False

    def needs_layer(self, cond):
        """Whether the links need the layer of particles near the walls.

        The mirror images, the periodic images and the Neumann links are built from that layer
        (:func:`sphpoisson.boundary.images.gather_layer`).
        """
        return self.mirrors or bool(cond.periodic) or has_neumann(cond)


def has_neumann(cond):
    """Whether some part present in the conditions ``cond`` carries Neumann data."""
    return bool(np.any(cond.neumann & cond.present))


#: The treatments by name, filled by :func:`register`.
REGISTRY = Registry("boundary treatment", key="boundary.method")


def register(treatment):
    """Make ``treatment`` (a :class:`Treatment`) the one of ``boundary.method = treatment.name``."""
    return REGISTRY.register(treatment.name, treatment)


def names():
    """Names of the available boundary treatments."""
    return sorted(REGISTRY)


def get(name):
    """The treatment registered as ``name``."""
    return REGISTRY.get(name)


def treatment(case):
    """The treatment of a case (``boundary.method``)."""
    return REGISTRY.get(case["boundary"]["method"])


def layers(case, lattice, support_radius):
    """Boundary layers per axis for this case (the padding of the partition box)."""
    return treatment(case).layers(case, lattice, support_radius)


def static_count(case, domain, lattice, layers_):
    """Size of the id range the static boundary particles are generated from."""
    return treatment(case).count(case, domain, lattice, layers_)


def static_particles(case, domain, lattice, layers_, support_radius, start, stop):
    """This rank's slice ``[start, stop)`` of the static boundary particles.  Not collective."""
    return treatment(case).static_particles(case, domain, lattice, layers_, support_radius, start, stop)


def pin(case, cond, domain, lattice, particles):
    """The interior particles, those the treatment pins made known values (kind PINNED)."""
    return treatment(case).pin(case, cond, domain, lattice, particles)


def is_symmetric(case, cond, domain):
    """Whether the case's treatment keeps ``-V L`` symmetric (given a symmetric Laplacian form)."""
    return treatment(case).is_symmetric(cond, domain)
