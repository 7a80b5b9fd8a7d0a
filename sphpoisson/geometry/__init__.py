"""Geometry: the shapes of ``domain.shape``, their walls and the mirror images across them.

* :mod:`~sphpoisson.geometry.shapes`: the shapes (box, L-shape, disk, ball; registry ``SHAPES``),
  exact signed distances, closest wall points, mirror images, dummy sites, :func:`make_domain`;
* :mod:`~sphpoisson.geometry.mesh_shape`: the shape of a closed surface mesh or polyline
  (``domain.shape = "mesh"``).
"""

from .shapes import SHAPES, make_domain

__all__ = ["SHAPES", "make_domain"]
