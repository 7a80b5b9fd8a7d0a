"""Geometry: the shapes of ``domain.shape``, their walls and the mirror images across them.

* :mod:`~sphpoisson.geometry.shapes`: the shapes (box, L-shape, disk, ball), their registry
  ``SHAPES`` (where a shape is added) and :func:`make_domain`;
* :mod:`~sphpoisson.geometry.domain`: :class:`~sphpoisson.geometry.domain.Domain`, the base of
  every shape: the queries a shape answers (exact signed distance, closest wall point) and what
  is built from them for every shape alike (mirror images, dummy sites; the wall points'
  contract);
* :mod:`~sphpoisson.geometry.axis_facets`: the base of the shapes bounded by axis-aligned facets
  (the box, the L-shape);
* :mod:`~sphpoisson.geometry.mesh_file`: reading and checking the closed surface mesh or
  polyline of ``domain.file``;
* :mod:`~sphpoisson.geometry.mesh_shape`: the shape built on it (``domain.shape = "mesh"``):
  exact distances and closest points on its facets.
"""

from .shapes import SHAPES, make_domain

__all__ = ["SHAPES", "make_domain"]
