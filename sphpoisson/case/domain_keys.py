"""Checkers of the ``[domain]`` keys and of ``particles.n``: box, shape, mesh file, lattice counts.

Also the boundary parts a shape has (:func:`boundary_parts`), which ``boundary.conditions`` names.
"""

import math
import os

from .values import _describe, _fail, _json, _string


def _dim(case):
    return case["domain"]["dim"]


@_json({"type": "array", "items": {"type": "array", "items": {"type": "number"}, "minItems": 2, "maxItems": 2},
        "minItems": 1, "maxItems": 3})
def _box(key, v, case):
    dim = _dim(case)
    if not isinstance(v, list) or len(v) != dim:
        _fail(key, f"expected {dim} pairs [lo, hi] (one per axis, domain.dim = {dim}), got {v!r}")
    out = []
    for a, pair in enumerate(v):
        if (not isinstance(pair, list) or len(pair) != 2
                or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in pair)):
            _fail(key, f"axis {a}: expected a pair of numbers [lo, hi], got {pair!r}")
        lo, hi = float(pair[0]), float(pair[1])
        if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            _fail(key, f"axis {a}: need lo < hi, both finite (got [{lo:g}, {hi:g}])")
        out.append([lo, hi])
    return out


MAX_CELLS_PER_AXIS = 1 << 21   # Morton keys use 21 bits per axis in 3D


@_json({"oneOf": [{"type": "integer", "minimum": 1, "maximum": MAX_CELLS_PER_AXIS},
                  {"type": "array", "items": {"type": "integer", "minimum": 1, "maximum": MAX_CELLS_PER_AXIS},
                   "minItems": 1, "maxItems": 3}]})
def _counts(key, v, case):
    dim = _dim(case)
    if isinstance(v, int) and not isinstance(v, bool):
        v = [v] * dim
    if not isinstance(v, list) or len(v) != dim:
        _fail(key, f"expected {dim} integers (one per axis, domain.dim = {dim}) or one integer, got {v!r}")
    for a, n in enumerate(v):
        if isinstance(n, bool) or not isinstance(n, int):
            _fail(key, f"axis {a}: expected an integer, got {_describe(n)}")
        if n < 1 or n > MAX_CELLS_PER_AXIS:
            _fail(key, f"axis {a}: must be between 1 and {MAX_CELLS_PER_AXIS} (got {n})")
    return list(v)


AXES = ("x", "y", "z")


def _shape_dims():
    """``domain.shape`` name -> the dimensions it exists in, as the shapes declare them."""
    from ..geometry import shapes
    return {name: shapes.dims(name) for name in shapes.names()}


@_json(lambda: {"type": "string", "enum": sorted(_shape_dims())})
def _shape(key, v, case):
    shape_dims = _shape_dims()
    v = _string(set(shape_dims))(key, v, case)
    if _dim(case) not in shape_dims[v]:
        _fail(key, f"{v!r} is a {' or '.join(f'{d}D' for d in shape_dims[v])} shape (domain.dim = {_dim(case)})")
    return v


def boundary_parts(shape, dim, file=None):
    """Names of the boundary parts a condition can be given for: the shape's ``part_names``,
    a mesh's the tags of its ``file``."""
    if shape == "mesh":
        return _surface("domain.file", file, dim).parts
    from ..geometry.shapes import shape_class
    return tuple(shape_class(shape).part_names(dim))


def _surface(key, path, dim):
    """The checked surface mesh of ``domain.file`` (read once per file and modification)."""
    from ..geometry.mesh_file import read_surface
    try:
        return read_surface(path, dim)
    except ValueError as exc:
        _fail(key, str(exc))


@_json({"type": "string", "minLength": 1, "description": "a path, relative to the case file"})
def _mesh_file(key, v, case):
    """A closed surface (3D) or polyline (2D) that meshio reads; checked here, so that ``check``
    and every rank see a bad file before any particle is made."""
    if not isinstance(v, str) or not v.strip():
        _fail(key, f"expected the path of a mesh file, got {_describe(v)}")
    if case["domain"]["shape"] != "mesh":
        _fail(key, f"is read only with domain.shape = \"mesh\" (shape is {case['domain']['shape']!r})")
    path = os.path.abspath(v)
    _surface(key, path, _dim(case))
    return path
