"""Scenes: particle sets read from files, with their boundary particles and their data as arrays.

A case with ``particles.file`` solves on the points of that file instead of a built-in lattice
(``boundary.method = "given"``).  The file holds points and point arrays; the array names are
case keys (defaults in brackets):

* ``particles.kind`` ["kind"]: 0 an unknown, 1 a Dirichlet boundary particle, 2 a Neumann one.
  No kind array: every particle is an unknown (then there is no Dirichlet particle: an error).
  These are the pipeline's own particle kinds (interior, dummy, wall), so the ``kind`` array of
  a run's output is the kind array of a scene.
* ``particles.volume`` ["volume"]: the particle volumes.  Missing: the Shepard estimate
  ``V_i = 1 / sum_j W(|x_i - x_j|, h0)`` over every particle of the file, with ``h0 = sph.h``, or
  ``h0 = sph.h_over_dx * dx0``, ``dx0 = (bounding-box measure / N)**(1/dim)``.
* ``particles.value`` ["value"]: the Dirichlet value of kind 1 particles (missing: taken from
  ``problem.exact``, an expression or a field).
* ``particles.flux`` ["flux"] and ``particles.normal`` ["normal"] (``dim`` components, any
  length): the outward normal derivative and the outward normal at kind 2 particles (flux
  missing: the exact normal derivative of ``problem.exact``, which must then be an expression).
* ``problem.source = {field = "f"}`` (and ``problem.exact = {field = ...}``): any other array.

Kind 1 particles are known values, as the built-in ``dummy`` particles are: a scene that holds
the dummy set of a built-in case gives the same matrix.  A kind 2 particle is read as a wall
particle (on the wall, as the built-in ``ghost1`` wall layer): its value is the second-order
one-sided rule ``u_b = (4 u(x_b - dx n) - u(x_b - 2 dx n) + 2 dx q) / 3``, the values inside
quadratic moving-least-squares interpolants of the unknowns (:func:`boundary.mls_coefficients`);
``q`` is the normal derivative at the particle's own position, so particles off the wall are
consistent too when ``q`` is given there.  A scene needs at least one unknown and one Dirichlet
particle (pure Neumann scenes, defined up to a constant, are not built yet).

The smoothing length is ``sph.h`` or ``sph.h_over_dx * dx`` with ``dx`` the mean of
``volume**(1/dim)`` over the unknowns (boundary particles may stand for other volumes: a wall
layer's particles for half cells); ``dx`` is also the probe distance of the Neumann rule.

The file formats and how a file is shared among the ranks are in :mod:`.formats`.  Bad files
stop every rank with one :class:`~sphpoisson.errors.CaseError` naming the file and the array.

One module per concept:

* :mod:`.formats` - reading the file formats (``.npz``, ``.csv``, ``.pvtu``, meshio's): each rank
  gets its :class:`Rows` (:func:`read_rows`, :data:`READERS`).
* :mod:`.checks` - checking the arrays (positions, kinds, volumes, data): :func:`load` gives the
  validated :class:`Scene`.
* :mod:`.build` - the particle set of a scene (:func:`build_particles`): partition, Shepard
  volumes, halo, and the links of its boundary particles (:func:`given_links`).
"""

from .build import GivenConditions, PointField, Spacing, build_particles, given_links
from .checks import DIRICHLET, NEUMANN, UNKNOWN, Scene, load
from .formats import AXES, READERS, Rows, read_rows

__all__ = ["AXES", "DIRICHLET", "NEUMANN", "READERS", "UNKNOWN", "GivenConditions", "PointField", "Rows", "Scene",
           "Spacing", "build_particles", "given_links", "load", "read_rows"]
