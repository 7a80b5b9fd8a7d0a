"""Reading and checking the mesh file of ``domain.shape = "mesh"``: :func:`read_surface`.

The file holds a closed surface: in 3D a closed triangle (or quad) surface, in 2D closed
polylines (line cells) in the plane z = 0.  Any file meshio reads will do (STL, OBJ, PLY, VTU,
Gmsh ``.msh``, ...), and what VTK's readers read where meshio does not (legacy ``.vtk``
POLYDATA, ``.vtp``).  :func:`read_surface` returns it as a :class:`Surface`, checked (closed,
manifold, enclosing something) and oriented outward; the shape built on it is
:class:`~sphpoisson.geometry.mesh_shape.MeshShape`.

Decisions written down here:

* **Parts.**  A mesh's boundary parts come from an integer cell array, the first of
  :data:`TAG_ARRAYS` the file has (``gmsh:physical``, as Gmsh writes physical groups, or
  ``part``).  Each distinct tag is a part, ordered by tag value, named by the file's field data
  when it names that tag (Gmsh physical names: ``$PhysicalNames``) and ``part<tag>`` otherwise.
  Without a tag array the whole surface is one part, ``wall``, like the other curved shapes.
* **Orientation.**  The inside is what the surface encloses, whatever the file's orientation: in
  2D each loop is oriented from its nesting depth (even: counter-clockwise, odd - a hole - :
  clockwise); in 3D a consistently oriented surface is kept (flipped as a whole if it encloses a
  negative volume) and an inconsistent one is reoriented by VTK (``vtkPolyDataNormals``, each
  connected piece outward: cavities then need a consistently oriented file).

meshio and VTK (through pyvista) are imported inside the functions that read with them.
"""

import functools
import os
from dataclasses import dataclass

import numpy as np

from .domain import _norm

#: Integer cell arrays read as part tags, in this order of preference.
TAG_ARRAYS = ("gmsh:physical", "part")
# Cell types meshio names that make up a surface (3D) or a polyline (2D).
_SURFACE_TYPES = ("triangle", "quad")
_LINE_TYPES = ("line",)


@dataclass(frozen=True)
class Surface:
    """A closed, outward-oriented surface: what :func:`read_surface` returns.

    Attributes
    ----------
    path : str
    points : ndarray (m, dim)
    cells : ndarray (k, dim) int64
        Triangles (3D) or segments (2D), oriented so that the pseudonormals point outward.
    part : ndarray (k,) int64
        Index into ``parts`` of each cell.
    parts : tuple of str
    loops : tuple of ndarray
        2D: each closed loop as the indices of its cells in order along it; 3D: empty.
    """

    path: str
    points: np.ndarray
    cells: np.ndarray
    part: np.ndarray
    parts: tuple
    loops: tuple

    @property
    def dim(self):
        return self.points.shape[1]

    @property
    def bounds(self):
        """``[[lo, hi], ...]`` per axis, the bounding box of the vertices."""
        return np.stack([self.points.min(axis=0), self.points.max(axis=0)], axis=1)


def read_surface(path, dim):
    """Read and check the closed surface in ``path`` for a ``dim``-dimensional domain.

    Not collective (every rank may read; results are cached per file and modification time).

    Raises
    ------
    ValueError
        The file is missing or unreadable, has the wrong dimension, holds no surface cells, is
        not closed, not manifold, or encloses nothing; the message names the file.
    """
    path = os.path.abspath(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise ValueError(f"{path}: no such mesh file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read it ({exc.strerror})") from None
    if not os.path.isfile(path):
        raise ValueError(f"{path}: not a mesh file (a directory?)")
    return _read_cached(path, int(dim), st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=8)
def _read_cached(path, dim, mtime_ns, size):
    mesh, why = _read_meshio(path)
    if mesh is None:
        mesh = _read_vtk(path)
    if mesh is None:
        raise ValueError(f"{path}: cannot read it as a mesh ({why})")
    return _check(path, mesh, dim)


def _read_meshio(path):
    """``(meshio.Mesh, None)`` or ``(None, why)``; meshio's own printing is kept off the console
    (it prints and exits on an unknown format, on every rank)."""
    import contextlib
    import io
    import meshio
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            return meshio.read(path), None
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - meshio raises anything from a bad file
        return None, f"{type(exc).__name__}: {exc}" if not isinstance(exc, SystemExit) else "unknown format"


def _read_vtk(path):
    """VTK's readers through pyvista, for what meshio does not read (VTK legacy POLYDATA, .vtp):
    polygons and polylines split into triangles and segments (``vtkTriangleFilter``), as a
    ``meshio.Mesh`` with the cell arrays; None if VTK cannot read it either."""
    import warnings
    from vtkmodules.vtkCommonCore import vtkObject
    shown = vtkObject.GetGlobalWarningDisplay()
    # A file VTK cannot read either is reported once, by us: not by VTK's error output (on
    # every rank) nor by pyvista's warning.
    vtkObject.GlobalWarningDisplayOff()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import pyvista as pv
            data = pv.read(path)
            if data.n_points == 0:          # VTK's readers fail soft: an empty data set
                return None
            if not isinstance(data, pv.PolyData):
                data = data.extract_surface()
            return pv.to_meshio(data.triangulate().cast_to_unstructured_grid())
    except Exception:  # noqa: BLE001 - not a file VTK reads either
        return None
    finally:
        vtkObject.SetGlobalWarningDisplay(shown)


def _fail(path, msg):
    raise ValueError(f"{path}: {msg}")


def _check(path, mesh, dim):
    pts = np.asarray(mesh.points, dtype=float)
    if pts.ndim != 2 or len(pts) == 0:
        _fail(path, "holds no points")
    if not np.all(np.isfinite(pts)):
        _fail(path, "has points that are not finite numbers")
    if dim == 3 and pts.shape[1] != 3:
        _fail(path, f"has {pts.shape[1]}D points; domain.dim = 3 needs a 3D surface")
    if dim == 2:
        if pts.shape[1] == 3:
            scale = max(float(np.max(np.abs(pts[:, :2]))), 1e-300)
            if np.max(np.abs(pts[:, 2])) > 1e-12 * scale:
                _fail(path, "has points off the plane z = 0; domain.dim = 2 needs a polyline in that plane")
            pts = pts[:, :2]
        elif pts.shape[1] != 2:
            _fail(path, f"has {pts.shape[1]}D points; domain.dim = 2 needs a polyline in the plane")
    wanted = _LINE_TYPES if dim == 2 else _SURFACE_TYPES
    blocks = [(k, b) for k, b in enumerate(mesh.cells) if b.type in wanted]
    if not blocks:
        found = ", ".join(sorted({b.type for b in mesh.cells})) or "none"
        what = "line cells (a closed polyline)" if dim == 2 else "triangles or quads (a closed surface)"
        _fail(path, f"has no {what} for domain.dim = {dim}; cell types found: {found}")
    tag_name = next((n for n in TAG_ARRAYS if n in mesh.cell_data), None)
    cells, tags = [], []
    for k, b in blocks:
        c = np.asarray(b.data, dtype=np.int64)
        t = (np.asarray(mesh.cell_data[tag_name][k]).reshape(-1) if tag_name else np.zeros(len(c), np.int64))
        if b.type == "quad":             # two triangles each (0 1 2, 0 2 3)
            c = np.concatenate([c[:, [0, 1, 2]], c[:, [0, 2, 3]]])
            t = np.concatenate([t, t])
        cells.append(c)
        tags.append(t)
    cells, tags = np.concatenate(cells), np.concatenate(tags)
    if tag_name and (not np.all(np.isfinite(tags)) or np.any(tags != np.round(tags))):
        _fail(path, f"cell array {tag_name!r} (the part tags) must hold integers")
    tags = tags.astype(np.int64)
    # STL files store each facet's own vertices: merge equal points so that facets share edges.
    pts, inverse = np.unique(pts, axis=0, return_inverse=True)
    cells = inverse.reshape(-1)[cells]
    repeated = np.zeros(len(cells), dtype=bool)
    for a in range(cells.shape[1]):
        for b in range(a + 1, cells.shape[1]):
            repeated |= cells[:, a] == cells[:, b]
    cells, tags = cells[~repeated], tags[~repeated]
    if not len(cells):
        _fail(path, "has only degenerate cells")
    parts, part = _parts(mesh, tag_name, tags, dim)
    if dim == 2:
        cells, loops = _closed_loops(path, pts, cells)
        _no_crossing_segments(path, pts, cells)
        return Surface(path, pts, cells, part, parts, loops)
    cells, part = _closed_surface(path, pts, cells, part)
    _no_crossing_facets(path, pts, cells)
    return Surface(path, pts, cells, part, parts, ())


def _parts(mesh, tag_name, tags, dim):
    if tag_name is None:
        return ("wall",), np.zeros(len(tags), np.int64)
    values, part = np.unique(tags, return_inverse=True)
    names = {}
    for name, data in (mesh.field_data or {}).items():
        data = np.asarray(data).reshape(-1)
        if len(data) >= 1 and (len(data) < 2 or int(data[1]) == dim - 1):
            names.setdefault(int(data[0]), str(name))
    return tuple(names.get(int(v), f"part{int(v)}") for v in values), part.astype(np.int64)


def _closed_loops(path, pts, seg):
    """Check that the segments form closed loops; orient every loop by its nesting depth."""
    degree = np.bincount(seg.ravel(), minlength=len(pts))
    used = degree > 0
    if np.any(degree[used] == 1):
        ends = np.flatnonzero(degree == 1)
        _fail(path, f"is not closed: {len(ends)} open end(s) of the polyline, e.g. at "
              f"{tuple(np.round(pts[ends[0]], 6).tolist())}")
    if np.any(degree > 2):
        v = np.flatnonzero(degree > 2)
        _fail(path, f"is not a simple closed polyline: {len(v)} point(s) where more than two segments "
              f"meet, e.g. at {tuple(np.round(pts[v[0]], 6).tolist())}")
    # Walk the loops (a loop over the mesh's segments, not over particles): at each vertex, the
    # two segments through it.
    inc = np.argsort(seg.ravel(), kind="stable") // 2           # segments by vertex, two each
    first = np.searchsorted(np.sort(seg.ravel()), np.arange(len(pts)))
    seen = np.zeros(len(seg), dtype=bool)
    loops, out = [], seg.copy()
    for s0 in range(len(seg)):
        if seen[s0]:
            continue
        order, s, v = [], s0, seg[s0, 1]
        out[s0] = seg[s0]
        while not seen[s]:
            seen[s] = True
            order.append(s)
            a, b = inc[first[v]], inc[first[v] + 1]
            nxt = b if a == s else a
            if seen[nxt]:
                break
            w = seg[nxt, 1] if seg[nxt, 0] == v else seg[nxt, 0]
            out[nxt] = (v, w)
            s, v = nxt, w
        loops.append(np.array(order, dtype=np.int64))
    seg = out
    # Even nesting depth: counter-clockwise (inside on the left); odd (a hole): clockwise.
    flip = []
    for k, loop in enumerate(loops):
        p = pts[seg[loop, 0]]
        area = 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
        if abs(area) <= 1e-14 * float(np.max(np.ptp(pts, axis=0))) ** 2:
            _fail(path, "has a loop that encloses no area")
        depth = sum(_in_polygon(pts[seg[other, 0]], p[:1])[0] for j, other in enumerate(loops) if j != k)
        flip.append((area > 0) == bool(depth % 2))
    for loop, f in zip(loops, flip):
        if f:
            seg[loop] = seg[loop][:, ::-1]
            loop[:] = loop[::-1]
    return seg, tuple(loops)


def _in_polygon(poly, x):
    """Even-odd test of the points ``x`` against the closed polygon ``poly`` (vertices in order)."""
    a, b = poly, np.roll(poly, -1, axis=0)
    yx, yy = x[:, None, 0], x[:, None, 1]
    crosses = (a[None, :, 1] > yy) != (b[None, :, 1] > yy)
    with np.errstate(divide="ignore", invalid="ignore"):
        xc = a[None, :, 0] + (yy - a[None, :, 1]) * (b[None, :, 0] - a[None, :, 0]) / (b[None, :, 1] - a[None, :, 1])
    return np.sum(crosses & (yx < xc), axis=1) % 2 == 1


def _no_crossing_segments(path, pts, seg):
    """Refuse polylines that cross or touch themselves or each other (the region they enclose
    would be ambiguous: the inside test counts crossings, so an overlap of two loops is a hole).
    Pairs of segments near enough to meet are found with a k-d tree over their midpoints."""
    from scipy.spatial import cKDTree
    a, b = pts[seg[:, 0]], pts[seg[:, 1]]
    length = _norm(b - a)
    pairs = cKDTree(0.5 * (a + b)).query_pairs(float(length.max()) * (1 + 1e-9), output_type="ndarray")
    if not len(pairs):
        return
    i, j = pairs[:, 0], pairs[:, 1]
    adjacent = (seg[i][:, :, None] == seg[j][:, None, :]).any(axis=(1, 2))
    i, j = i[~adjacent], j[~adjacent]

    def orient(p, q, r):
        return (q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0])

    tol = 1e-12 * float(length.max()) ** 2
    o1, o2 = orient(a[i], b[i], a[j]), orient(a[i], b[i], b[j])
    o3, o4 = orient(a[j], b[j], a[i]), orient(a[j], b[j], b[i])
    sign = [np.where(np.abs(o) <= tol, 0, np.sign(o)) for o in (o1, o2, o3, o4)]
    meet = (sign[0] * sign[1] <= 0) & (sign[2] * sign[3] <= 0)
    # Collinear segments meet only where their extents overlap.
    collinear = (sign[0] == 0) & (sign[1] == 0)
    lo_i, hi_i = np.minimum(a[i], b[i]), np.maximum(a[i], b[i])
    lo_j, hi_j = np.minimum(a[j], b[j]), np.maximum(a[j], b[j])
    overlap = np.all((lo_i <= hi_j) & (lo_j <= hi_i), axis=1)
    meet &= ~collinear | overlap
    if meet.any():
        k = np.flatnonzero(meet)[0]
        where = tuple(np.round(0.5 * (a[i[k]] + b[i[k]]), 6).tolist())
        _fail(path, f"is not a simple closed polyline: {int(meet.sum())} pair(s) of its segments cross or touch, "
                    f"e.g. near {where} (overlapping loops are not a union: merge them into one loop)")


def _no_crossing_facets(path, pts, tri):
    """Refuse a closed surface whose facets cross each other: a surface that passes through
    itself, or parts that overlap (two overlapping spheres in one file), whose inside the
    distance signs cannot tell (it is not the union).  Facets near enough to meet are found with
    a k-d tree over their centres; each pair that shares no vertex is tested edge against facet
    both ways (Moller & Trumbore 1997).  Facets that only touch within rounding are not flagged."""
    from scipy.spatial import cKDTree
    corner = pts[tri]                                             # (facets, 3, 3)
    centre = corner.mean(axis=1)
    reach = float(np.max(_norm((corner - centre[:, None, :]).reshape(-1, 3))))
    pairs = cKDTree(centre).query_pairs(2.0 * reach * (1 + 1e-9), output_type="ndarray")
    if not len(pairs):
        return
    i, j = pairs[:, 0], pairs[:, 1]
    keep = ~(tri[i][:, :, None] == tri[j][:, None, :]).any(axis=(1, 2))
    i, j = i[keep], j[keep]
    hit = np.zeros(len(i), dtype=bool)
    for first, second in ((i, j), (j, i)):
        for e in range(3):
            hit |= _segment_crosses_facet(corner[first, e], corner[first, (e + 1) % 3], corner[second])
    if hit.any():
        k = np.flatnonzero(hit)[0]
        where = tuple(np.round(centre[i[k]], 6).tolist())
        _fail(path, f"is not a simple closed surface: {int(hit.sum())} pair(s) of its facets cross each other, e.g. "
                    f"near {where} (overlapping parts are not a union: merge them into one closed surface)")


def _segment_crosses_facet(p, q, facet, tol=1e-10):
    """Whether the segments ``p q`` cross the triangles ``facet`` (n x 3 x 3) strictly inside
    both (Moller-Trumbore; segments parallel to their triangle's plane never count)."""
    v0, e1, e2 = facet[:, 0], facet[:, 1] - facet[:, 0], facet[:, 2] - facet[:, 0]
    d = q - p
    h = np.cross(d, e2)
    det = np.einsum("na,na->n", e1, h)
    scale = _norm(d) * _norm(e1) * _norm(e2)
    ok = np.abs(det) > 1e-12 * np.maximum(scale, 1e-300)
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = p - v0
    u = inv * np.einsum("na,na->n", s, h)
    w = np.cross(s, e1)
    v = inv * np.einsum("na,na->n", d, w)
    t = inv * np.einsum("na,na->n", e2, w)
    return ok & (u > tol) & (v > tol) & (u + v < 1 - tol) & (t > tol) & (t < 1 - tol)


def triangle_edges(tri):
    """Undirected edges of the triangles: (unique pairs, edge of each (triangle, local edge), counts)."""
    directed = np.stack([tri, np.roll(tri, -1, axis=1)], axis=2).reshape(-1, 2)   # a->b, b->c, c->a
    key = np.sort(directed, axis=1)
    pairs, inverse, counts = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return directed, pairs, inverse.reshape(len(tri), 3), counts


def _closed_surface(path, pts, tri, part):
    directed, pairs, _, counts = triangle_edges(tri)
    if np.any(counts == 1):
        e = pairs[counts == 1]
        _fail(path, f"is not closed: {len(e)} edge(s) belong to one facet only (a hole), e.g. at "
              f"{tuple(np.round(pts[e[0, 0]], 6).tolist())}")
    if np.any(counts > 2):
        e = pairs[counts > 2]
        _fail(path, f"is not manifold: {len(e)} edge(s) shared by more than two facets, e.g. at "
              f"{tuple(np.round(pts[e[0, 0]], 6).tolist())}")
    if len(np.unique(directed, axis=0)) != len(directed):
        tri, part = _reoriented(path, pts, tri, part)
    # Corners relative to the first point: the volume's sum does not cancel far from the origin.
    a, b, c = (pts[tri[:, k]] - pts[0] for k in range(3))
    volume = float(np.sum(np.einsum("na,na->n", a, np.cross(b, c)))) / 6.0
    if abs(volume) <= 1e-14 * float(np.max(np.ptp(pts, axis=0))) ** 3:
        _fail(path, "encloses no volume")
    if volume < 0:
        tri = tri[:, ::-1].copy()
    area = _norm(np.cross(b - a, c - a))
    if np.any(area <= 1e-14 * float(np.max(area))):
        _fail(path, f"has {int(np.sum(area <= 1e-14 * float(np.max(area))))} facet(s) of zero area")
    return tri, part


def _reoriented(path, pts, tri, part):
    """Consistent, outward facet orientation by VTK (vtkPolyDataNormals), cell order kept."""
    import pyvista as pv
    faces = np.hstack([np.full((len(tri), 1), 3), tri]).ravel()
    poly = pv.PolyData(pts, faces)
    poly.cell_data["_id"] = np.arange(len(tri))
    try:
        fixed = poly.compute_normals(cell_normals=True, point_normals=False, consistent_normals=True,
                                     auto_orient_normals=True, split_vertices=False, non_manifold_traversal=False)
    except Exception as exc:  # noqa: BLE001 - VTK's filter failing is the file's problem here
        _fail(path, f"has inconsistently oriented facets that VTK could not orient ({exc})")
    ids = np.asarray(fixed.cell_data["_id"])
    new = np.asarray(fixed.faces).reshape(-1, 4)[:, 1:].astype(np.int64)
    if len(ids) != len(tri) or not np.array_equal(np.sort(ids), np.arange(len(tri))):
        _fail(path, "could not be oriented consistently")
    out = np.empty_like(tri)
    out[ids] = new
    directed, _, _, _ = triangle_edges(out)
    if len(np.unique(directed, axis=0)) != len(directed):
        _fail(path, "is not orientable (its facets cannot be oriented consistently)")
    return out, part
