"""Surface meshes made by code, for ``domain.shape = "mesh"`` (cases/meshes/, the tests).

* :func:`circle_polyline` - a regular polygon inscribed in a circle, as line cells (2D),
  optionally tagged by half (``gmsh:physical`` with names, written as Gmsh 2.2 ``.msh``, or a
  plain ``part`` cell array in other formats).
* :func:`sphere_surface` - pyvista's UV sphere (vertices on the sphere), triangulated (3D).

Usage::

    scripts/make_mesh [--out cases/meshes]

writes ``disk.msh`` (circle of radius 0.5 about (0.5, 0.5), 256 segments, parts ``upper`` and
``lower``) and ``sphere.stl`` (sphere of radius 0.5 about (0.5, 0.5, 0.5), 48 x 48 resolution).
"""

import argparse
import os

import numpy as np


def circle_polyline(path, centre=(0.5, 0.5), radius=0.5, segments=256, tagged=False, fmt=None):
    """Write a closed polygon with ``segments`` vertices on the circle; return the path.

    ``tagged``: cells with ``y >= centre_y`` (by their midpoint) get tag 1 (``upper``), the
    others tag 2 (``lower``).
    """
    import meshio
    t = 2 * np.pi * np.arange(segments) / segments
    pts = np.stack([centre[0] + radius * np.cos(t), centre[1] + radius * np.sin(t), np.zeros(segments)], axis=1)
    cells = np.stack([np.arange(segments), (np.arange(segments) + 1) % segments], axis=1)
    cell_data, field_data = {}, {}
    if tagged:
        mid_y = 0.5 * (pts[cells[:, 0], 1] + pts[cells[:, 1], 1])
        tag = np.where(mid_y >= centre[1], 1, 2).astype(int)
        if str(path).endswith(".msh"):
            cell_data = {"gmsh:physical": [tag], "gmsh:geometrical": [tag]}
            field_data = {"upper": np.array([1, 1]), "lower": np.array([2, 1])}
        else:
            cell_data = {"part": [tag]}
    mesh = meshio.Mesh(pts, [("line", cells)], cell_data=cell_data, field_data=field_data)
    kwargs = {"file_format": "gmsh22", "binary": False} if str(path).endswith(".msh") else {}
    if fmt:
        kwargs["file_format"] = fmt
    meshio.write(path, mesh, **kwargs)
    return path


def sphere_surface(path, centre=(0.5, 0.5, 0.5), radius=0.5, resolution=48):
    """Write pyvista's triangulated UV sphere (``resolution`` in both angles); return the path."""
    import pyvista as pv
    s = pv.Sphere(radius=radius, center=centre, theta_resolution=resolution, phi_resolution=resolution)
    s.triangulate().clean().save(path)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                                  "cases", "meshes"))
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    print(circle_polyline(os.path.join(args.out, "disk.msh"), tagged=True))
    print(sphere_surface(os.path.join(args.out, "sphere.stl")))


if __name__ == "__main__":
    main()
