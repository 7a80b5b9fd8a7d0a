"""A rank's particle set of an SPH run: what the particle stage builds and the later stages read.

Built by :func:`sphpoisson.pipeline.build_particles` for a lattice case and by
:func:`sphpoisson.scene.build_particles` for a scene; read by the discretisation, the solve and
the operators task.  Plain data: the types of the fields live in the layers that make them.
"""

from dataclasses import dataclass, field


@dataclass
class HeldParticles:
    """The particles a rank holds for its pair searches, and how each enters the system.

    Attributes
    ----------
    particles : sphpoisson.particles.Particles
        The owned particles, then the halo copies of other ranks' particles, then the image
        particles (mirrors, periodic images).
    unknown : ndarray of int64
        The unknown number of every held particle, -1 where it has none.
    links : sphpoisson.boundary.Links
        Every held particle's value as a combination of unknowns plus an offset (an unknown's
        own number, a boundary particle's known value, an image's reflection).
    """

    particles: object
    unknown: object
    links: object


@dataclass
class ParticleSet:
    """The particles of an SPH case on this rank, partitioned, with their halo and images.

    Attributes
    ----------
    lattice : sphpoisson.particles.Lattice or sphpoisson.scene.Spacing
        The spacing the particle set was built on (``dim``, ``spacing``, ``dx``).
    domain : sphpoisson.geometry.domain.Domain or None
        The domain (None for a scene).
    walls : sphpoisson.geometry.domain.Domain or None
        The domain without its periodic faces (None for a scene).
    conditions : sphpoisson.boundary.Conditions or sphpoisson.scene.GivenConditions
        The boundary conditions per boundary part.
    kernel : sphpoisson.kernels.Kernel
    h : float
        The smoothing length.
    layers : tuple of int
        Boundary particle layers per axis.
    part : sphpoisson.partition.Partition
        The owned particles, their unknown numbers and this rank's block of rows.
    held : HeldParticles or None
        What the pair searches need beyond ``part``; None once :meth:`release_held` let it go.
    n_halo : int
        Halo copies held on this rank.
    n_images : int
        Image particles held on this rank.
    n_layer : int
        Copies of near-wall particles held on this rank for the boundary links and images (the
        layer of :func:`sphpoisson.boundary.gather_layer`, a scene's Neumann layer).
    fields : dict
        A scene's problem entries given as fields (``"source"``, ``"exact"``:
        :class:`sphpoisson.scene.PointField` at the owned particles); empty otherwise.
    scene : sphpoisson.scene.Scene or None
        A scene's rows on this rank (None for a lattice case).
    flux_points : tuple or None
        A scene's Neumann (kind 2) particles this rank holds, ``(x, normal, flux)``: the wall a
        scene has instead of a geometry (None for a lattice case or a scene without them).
    """

    lattice: object
    domain: object
    walls: object
    conditions: object
    kernel: object
    h: float
    layers: tuple
    part: object
    held: HeldParticles
    n_halo: int
    n_images: int
    n_layer: int = 0
    fields: dict = field(default_factory=dict)
    scene: object = None
    flux_points: object = None
    relink: object = None

    def release_held(self):
        """Let go of the held particles, their unknown numbers and their links.  Not collective.

        Called once the matrix rows are built and before PETSc's matrix and the AMG hierarchy are
        (the memory peak of a run): the halo and the images are then no longer needed.  The
        arrays are freed with their last reference; the caller keeps none.
        """
        self.held = None
