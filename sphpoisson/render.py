"""``sphpoisson render OUTDIR [--field error] [--png PATH]``: a PNG of a point field, off screen.

The field is ``error`` by default, or ``u`` for a run without an exact solution (no
``problem.exact``: no ``u_exact`` nor ``error`` array); the title and the command's output then
say that there is no error field.

The run's ``solution.pvtu`` is read through VTK's own reader (pyvista), the one ParaView uses.
2D runs are drawn as the Delaunay triangulation of the particles (triangles no longer than a few
particle spacings, so holes and re-entrant corners stay open) with the field interpolated across
each triangle; 3D runs as the particles of the half x <= x_mid, clipped at the mid-plane so that
the inside of the set shows, with the outline of the whole set.  A vertical scalar bar named
after the field sits at the right (:data:`SCALAR_BAR`), the title names the run.  1D runs are a
line plot (matplotlib).  A vector field is drawn by its magnitude.

VTK renders without a display through EGL on Mesa's software rasteriser (Debian's ``libegl1``
and ``libgl1-mesa-dri``): when no ``DISPLAY`` is set, ``VTK_DEFAULT_OPENGL_WINDOW`` is set to
``vtkEGLRenderWindow`` before VTK loads, unless the user chose a window class.
"""

import json
import os

import numpy as np

from .errors import CaseError
from .output import atomic_write

# Where the scalar bar goes, in normalised viewport coordinates (the camera leaves this strip free).
SCALAR_BAR = {"vertical": True, "position_x": 0.84, "position_y": 0.12, "width": 0.09, "height": 0.76}
WINDOW = (1000, 800)
COLORMAP = "viridis"
NO_ERROR = "no error field: the run has no exact solution (problem.exact)"


def _png_path(run_dir, field, png):
    """``png`` as given, or ``<dir>/<field>.png`` when it names a directory (or is not given)."""
    if png is None:
        return os.path.join(run_dir, f"{field}.png")
    if os.path.isdir(png) or png.endswith(os.sep):
        return os.path.join(png, f"{field}.png")
    return png


def _title(run_dir, field, n_points, has_error=True):
    note = "" if has_error else f"\n{NO_ERROR}"       # a line of its own: the title is long already
    try:
        with open(os.path.join(run_dir, "summary.json")) as f:
            s = json.load(f)
    except (OSError, ValueError):
        return f"{field}: {n_points} points{note}"
    case = s.get("case", {})
    sph = case.get("sph", {})
    parts = [f"{field}: {s.get('name', os.path.basename(run_dir))}",
             f"{s.get('n_particles', n_points)} unknowns"]
    if s.get("method", "sph") == "sph" and sph:
        p = case.get("particles", {})
        kind = p.get("distribution", "")
        if kind == "perturbed":
            kind += f" eta {p.get('eta')}"
        parts.append(f"{kind}, {sph.get('kernel')}, h/dx {sph.get('h_over_dx')}, {sph.get('laplacian')}")
    l2 = (s.get("error") or {}).get("l2")      # error: null for a run without problem.exact
    if l2 is not None:
        parts.append(f"L2 {l2:.3g}")
    return "   ".join(parts) + note


def _field(grid, field, path):
    if field not in grid.point_data:
        names = ", ".join(sorted(grid.point_data.keys()))
        why = " (the run has no exact solution, problem.exact)" if field in ("error", "u_exact") else ""
        raise CaseError(f"--field: no point array {field!r} in {path}{why} (arrays: {names})")
    values = np.asarray(grid.point_data[field], dtype=float)
    return np.linalg.norm(values, axis=1) if values.ndim == 2 else values


def _spacing(points, dim):
    """A typical particle spacing: (bounding-box volume / N)^(1/dim)."""
    span = np.ptp(points[:, :dim], axis=0)
    return float((np.prod(span[span > 0]) / max(len(points), 1)) ** (1.0 / dim))


def _render_line(points, values, field, title, png):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    axis = int(np.argmax(np.ptp(points, axis=0)))
    o = np.argsort(points[:, axis])
    fig, ax = plt.subplots(figsize=(7.0, 4.5))
    ax.plot(points[o, axis], values[o], ".-", ms=3)
    ax.set_xlabel("xyz"[axis])
    ax.set_ylabel(field)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    atomic_write(png, lambda tmp: fig.savefig(tmp, format="png", dpi=110))
    plt.close(fig)


def _render_vtk(grid, values, field, title, png, dim):
    if not os.environ.get("DISPLAY"):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    import pyvista as pv
    cloud = pv.PolyData(np.asarray(grid.points, dtype=float))
    cloud.point_data[field] = values
    clim = (float(values.min()), float(values.max())) if len(values) else (0.0, 1.0)
    plotter = pv.Plotter(off_screen=True, window_size=WINDOW)
    try:
        plotter.set_background("white")
        bar = {**SCALAR_BAR, "title": field, "color": "black", "n_labels": 5, "fmt": "%.3g"}
        style = {"scalars": field, "cmap": COLORMAP, "clim": clim, "scalar_bar_args": bar}
        if dim == 2:
            dx = _spacing(cloud.points, 2)
            surface = cloud.delaunay_2d(alpha=3.0 * dx)
            # No lighting in 2D: the pixels show the colormap's own colours.
            if surface.n_cells:
                plotter.add_mesh(surface, lighting=False, **style)
            else:       # collinear or too few points: no triangulation
                plotter.add_mesh(cloud, point_size=8, lighting=False, **style)
            plotter.view_xy()
        else:
            centre = np.asarray(cloud.center)
            half = cloud.clip(normal="x", origin=centre, invert=True)
            dx = _spacing(cloud.points, 3)
            plotter.add_mesh(half if half.n_points else cloud, render_points_as_spheres=True,
                             point_size=max(3.0, 0.55 * WINDOW[1] / max(np.ptp(cloud.points, axis=0).max() / dx, 1.0)),
                             **style)
            plotter.add_mesh(cloud.outline(), color="black")
            plotter.view_isometric()
            plotter.camera.azimuth = plotter.camera.azimuth - 60    # look at the cut face
        plotter.add_title(title, font_size=9, color="black")
        # Leave the right-hand strip to the scalar bar: shift the view to the left.
        plotter.reset_camera()
        plotter.camera.zoom(0.95)
        shift = 0.12 * np.ptp(np.asarray(plotter.bounds).reshape(3, 2), axis=1).max()
        right = np.cross(plotter.camera.direction, plotter.camera.up)
        right /= np.linalg.norm(right) or 1.0
        plotter.camera.position = np.asarray(plotter.camera.position) + shift * right
        plotter.camera.focal_point = np.asarray(plotter.camera.focal_point) + shift * right
        image = plotter.screenshot(return_img=True)
    finally:
        plotter.close()
    from PIL import Image
    atomic_write(png, lambda tmp: Image.fromarray(image).save(tmp, format="PNG"))


def render(run_dir, field=None, png=None):
    """Draw ``field`` of the run in ``run_dir``; return the path of the PNG written.

    Not collective (rank 0 draws).

    Parameters
    ----------
    run_dir : str
        A run's output directory (it holds ``solution.pvtu``).
    field : str, optional
        A point array of the output (``u``, ``u_exact``, ``error``, ``volume``, ...); default
        ``error``, or ``u`` where the run has no ``error`` array (no exact solution).
    png : str, optional
        The PNG to write, or a directory to write ``<field>.png`` in; default
        ``<run_dir>/<field>.png``.

    Raises
    ------
    CaseError
        No ``solution.pvtu`` (e.g. the run had ``output.vtu = false``) or no such field.
    """
    return _draw(run_dir, field, png)[0]


def command_lines(run_dir, field=None, png=None):
    """What ``sphpoisson render`` prints: the PNG written, and whether the run has no error field.

    Not collective (rank 0 draws); see :func:`render`.
    """
    png, has_error = _draw(run_dir, field, png)
    return [f"wrote {png}"] + ([] if has_error else [f"  {NO_ERROR}"])


def _draw(run_dir, field, png):
    """:func:`render`, returning ``(png, whether the run has an error array)``."""
    path = os.path.join(run_dir, "solution.pvtu")
    if not os.path.isfile(path):
        raise CaseError(f"OUTDIR: {run_dir!r} holds no solution.pvtu (was the run made with output.vtu = false?)")
    import pyvista as pv
    grid = pv.read(path)
    has_error = "error" in grid.point_data
    if field is None:
        field = "error" if has_error or "u" not in grid.point_data else "u"
    values = _field(grid, field, path)
    points = np.asarray(grid.points, dtype=float)
    dim = int(np.sum(np.ptp(points, axis=0) > 0)) if len(points) else 1
    png = _png_path(run_dir, field, png)
    os.makedirs(os.path.dirname(os.path.abspath(png)), exist_ok=True)
    title = _title(run_dir, field, len(points), has_error or "u" not in grid.point_data)
    if dim <= 1:
        _render_line(points, values, field, title, png)
    else:
        _render_vtk(grid, values, field, title, png, dim)
    return png, has_error
