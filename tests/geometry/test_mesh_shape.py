"""Geometry from a surface mesh (sphpoisson.geometry.mesh_file, mesh_shape): distances against
VTK and brute force, against the analytic disk and ball within the facets' tolerance, tags,
orientation, wall points; and the Poisson solve on mesh domains: observed order with
fatehi_manzari in 2D and 3D, every boundary treatment, rank independence.  The meshes are made
by scripts/make_mesh.py."""

import os
import sys

import numpy as np
import pytest
from mpi4py import MPI

from conftest import ROOT
from sph_helpers import same_solution_on_any_ranks
from sphpoisson.case import load_case
from sphpoisson.geometry.mesh_file import read_surface
from sphpoisson.geometry.shapes import make_domain
from sphpoisson.pipeline import solve_sph
from sphpoisson.timing import StageTimer

sys.path.insert(0, os.path.join(ROOT, "scripts"))
import make_mesh  # noqa: E402

DISK_MESH = os.path.join(ROOT, "cases", "meshes", "disk.msh")
SPHERE_MESH = os.path.join(ROOT, "cases", "meshes", "sphere.stl")
MESH_DISK = os.path.join(ROOT, "cases", "mesh_disk.toml")
MESH_SPHERE = os.path.join(ROOT, "cases", "mesh_sphere.toml")


def mesh_domain(path, dim):
    return make_domain("mesh", read_surface(path, dim).bounds.tolist(), path)


def facet_tolerance(surface, centre, radius):
    """An upper bound of the distance between a faceted circle/sphere and the exact one: each
    facet's plane (line) is no farther from the centre than its closest point, plus how far
    the vertices are off (float32 STL coordinates)."""
    P, C = surface.points, surface.cells
    off = float(np.max(np.abs(np.linalg.norm(P - centre, axis=1) - radius)))
    a = P[C[:, 0]] - centre
    if surface.dim == 2:
        t = P[C[:, 1]] - P[C[:, 0]]
        n = np.stack([t[:, 1], -t[:, 0]], 1)
    else:
        n = np.cross(P[C[:, 1]] - P[C[:, 0]], P[C[:, 2]] - P[C[:, 0]])
    plane = np.abs(np.einsum("na,na->n", n / np.linalg.norm(n, axis=1)[:, None], a))
    return float(radius - plane.min()) + off


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("dim", [2, 3])
def test_sdf_agrees_with_the_analytic_shape_within_the_facet_tolerance(dim):
    path, centre = (DISK_MESH, np.full(2, 0.5)) if dim == 2 else (SPHERE_MESH, np.full(3, 0.5))
    D = mesh_domain(path, dim)
    tol = facet_tolerance(D.surface, centre, 0.5)
    x = np.random.default_rng(dim).uniform(-0.2, 1.2, (20000, dim))
    exact = np.linalg.norm(x - centre, axis=1) - 0.5
    sd = D.sdf(x)
    assert np.max(np.abs(sd - exact)) <= tol * (1 + 1e-9), (np.max(np.abs(sd - exact)), tol)
    # the mesh is the geometry: it is not the analytic shape (the facets are measurably inside)
    assert np.max(np.abs(sd - exact)) > 0.1 * tol
    far = np.abs(exact) > tol
    assert np.array_equal(D.inside(x[far]), exact[far] < 0)
    # enclosed measure and boundary measure are the faceted ones, within the tolerance of the exact
    measure = np.pi * 0.25 if dim == 2 else 4 / 3 * np.pi * 0.125
    boundary = np.pi if dim == 2 else np.pi
    assert abs(D.measure - measure) <= dim * tol / 0.5 * measure
    assert abs(D.boundary_measure - boundary) <= 2 * dim * tol / 0.5 * boundary


def test_closest_points_match_vtk_cell_locator():
    """The fast facet search against VTK's vtkStaticCellLocator, point by point (the slow
    reference), and VTK's signed distance (the one ``sdf`` uses) against the foot distance."""
    from vtkmodules.vtkCommonCore import reference
    from vtkmodules.vtkCommonDataModel import vtkGenericCell, vtkStaticCellLocator
    D = mesh_domain(SPHERE_MESH, 3)
    D.sdf(np.zeros((1, 3)))                          # builds the VTK polydata
    locator = vtkStaticCellLocator()
    locator.SetDataSet(D._poly)
    locator.BuildLocator()
    x = np.random.default_rng(0).uniform(-0.1, 1.1, (400, 3))
    foot, normal, part = D.closest(x)
    ref = np.empty_like(x)
    cp, cid, sid, d2, cell = [0.0] * 3, reference(0), reference(0), reference(0.0), vtkGenericCell()
    for i, p in enumerate(x):
        locator.FindClosestPoint(p, cp, cell, cid, sid, d2)
        ref[i] = cp
    assert np.max(np.linalg.norm(foot - ref, axis=1)) < 1e-12
    sd = D.sdf(x)
    assert np.max(np.abs(np.abs(sd) - np.linalg.norm(x - foot, axis=1))) < 1e-14
    # the outward normal reflects through the foot: x = foot + sdf * n, |n| = 1
    assert np.max(np.abs(foot + sd[:, None] * normal - x)) < 1e-14
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    assert np.all(part == 0) and D.parts == ("wall",)


def test_shortcuts_give_the_exact_answers():
    """The coarse sign grid of ``inside`` (used for large sets) and the facet-centre cut of the
    dummy sites change nothing: the same answers as ``sdf`` itself gives."""
    from sphpoisson.geometry.domain import Domain
    from sphpoisson.geometry.mesh_shape import _SIGN_GRID_MIN_POINTS
    D = mesh_domain(SPHERE_MESH, 3)
    x = np.random.default_rng(5).uniform(-0.05, 1.05, (_SIGN_GRID_MIN_POINTS + 1000, 3))
    sd = D.sdf(x)
    assert np.array_equal(D.inside(x), sd < 0)
    assert D._sign_grid is not None
    for radius in (0.02, 0.1):
        assert np.array_equal(D._dummy_keep(x, radius), Domain._dummy_keep(D, x, radius))


def test_polyline_closest_points_and_parts_against_brute_force():
    D = mesh_domain(DISK_MESH, 2)
    P, C = D.surface.points, D.surface.cells
    x = np.random.default_rng(1).uniform(-0.3, 1.3, (3000, 2))
    a, b = P[C[:, 0]], P[C[:, 1]]
    t = np.clip(np.einsum("nka,ka->nk", x[:, None] - a, b - a) / np.sum((b - a) ** 2, axis=1), 0, 1)
    feet = a + t[:, :, None] * (b - a)
    d = np.linalg.norm(x[:, None] - feet, axis=2)
    k = np.argmin(d, axis=1)
    foot, normal, part = D.closest(x)
    assert np.max(np.abs(foot - feet[np.arange(len(x)), k])) < 1e-14
    assert np.max(np.abs(np.abs(D.sdf(x)) - d.min(axis=1))) < 1e-14
    # the tags of the file: part "upper" (Gmsh physical 1) above the centre line, "lower" below
    assert D.parts == ("upper", "lower")
    clear = np.abs(foot[:, 1] - 0.5) > 1e-3
    assert np.array_equal(part[clear], np.where(foot[clear, 1] > 0.5, 0, 1))


def test_orientation_and_holes_come_from_the_geometry(tmp_path):
    """A clockwise polyline, an annulus (two loops, one a hole, written in the same sense) and an
    inside-out sphere all give the same inside."""
    import meshio
    outer = make_mesh.circle_polyline(str(tmp_path / "ccw.vtk"), segments=64)
    m = meshio.read(outer)
    meshio.write(str(tmp_path / "cw.vtk"), meshio.Mesh(m.points, [("line", m.cells[0].data[:, ::-1])]))
    x = np.random.default_rng(2).uniform(0, 1, (2000, 2))
    assert np.array_equal(mesh_domain(outer, 2).sdf(x), mesh_domain(str(tmp_path / "cw.vtk"), 2).sdf(x))
    inner = meshio.read(make_mesh.circle_polyline(str(tmp_path / "in.vtk"), radius=0.25, segments=32))
    pts = np.concatenate([m.points, inner.points])
    cells = np.concatenate([m.cells[0].data, inner.cells[0].data + len(m.points)])
    meshio.write(str(tmp_path / "annulus.vtk"), meshio.Mesh(pts, [("line", cells)]))
    A = mesh_domain(str(tmp_path / "annulus.vtk"), 2)
    r = np.linalg.norm(x - 0.5, axis=1)
    clear = (np.abs(r - 0.5) > 2e-3) & (np.abs(r - 0.25) > 2e-3)
    assert np.array_equal(A.inside(x[clear]), ((r > 0.25) & (r < 0.5))[clear])
    assert abs(A.measure - (mesh_domain(outer, 2).measure - mesh_domain(str(tmp_path / "in.vtk"), 2).measure)) < 1e-12
    s = meshio.read(make_mesh.sphere_surface(str(tmp_path / "s.stl"), resolution=16))
    meshio.write(str(tmp_path / "flipped.stl"), meshio.Mesh(s.points, [("triangle", s.cells[0].data[:, ::-1])]))
    y = np.random.default_rng(3).uniform(0, 1, (2000, 3))
    assert np.array_equal(mesh_domain(str(tmp_path / "s.stl"), 3).inside(y),
                          mesh_domain(str(tmp_path / "flipped.stl"), 3).inside(y))


def test_part_array_without_names_and_quads(tmp_path):
    """A plain integer cell array ``part`` names the parts part<tag>; a quad surface (a cube)
    works like its triangles."""
    path = make_mesh.circle_polyline(str(tmp_path / "c.vtk"), segments=32, tagged=True)
    assert read_surface(path, 2).parts == ("part1", "part2")
    import pyvista as pv
    cube = pv.Cube(center=(0.5, 0.5, 0.5)).clean()
    cube.save(str(tmp_path / "cube.vtk"))
    D = mesh_domain(str(tmp_path / "cube.vtk"), 3)
    B = make_domain("box", [[0.0, 1.0]] * 3)
    y = np.random.default_rng(4).uniform(-0.5, 1.5, (3000, 3))
    assert np.max(np.abs(D.sdf(y) - B.sdf(y))) < 1e-14
    assert abs(D.measure - 1.0) < 1e-14 and abs(D.boundary_measure - 6.0) < 1e-14


def test_inconsistently_oriented_facets_are_reoriented(tmp_path):
    """Half the facets of a sphere written the other way round: VTK orients them again and the
    inside is the sphere's (the facets' order in the file is kept, so are their tags)."""
    import meshio
    s = meshio.read(make_mesh.sphere_surface(str(tmp_path / "s.stl"), resolution=16))
    tri = s.cells[0].data.copy()
    tri[::2] = tri[::2, ::-1]
    meshio.write(str(tmp_path / "mixed.vtu"), meshio.Mesh(s.points, [("triangle", tri)],
                                                          cell_data={"part": [np.arange(len(tri)) % 3]}))
    D = mesh_domain(str(tmp_path / "mixed.vtu"), 3)
    y = np.random.default_rng(6).uniform(0, 1, (3000, 3))
    assert np.array_equal(D.sdf(y), mesh_domain(str(tmp_path / "s.stl"), 3).sdf(y))
    assert D.parts == ("part0", "part1", "part2") and np.array_equal(D.surface.part, np.arange(len(tri)) % 3)


def test_tagged_surface_through_vtk_readers(tmp_path):
    """A legacy VTK POLYDATA file (meshio does not read it; VTK's reader does) with one tag per
    cube face: each face is its own part, and the closest part is the face's."""
    import pyvista as pv
    cube = pv.Cube(center=(0.5, 0.5, 0.5)).clean()
    cube.cell_data["part"] = np.arange(cube.n_cells) + 10
    cube.save(str(tmp_path / "cube.vtk"))
    D = mesh_domain(str(tmp_path / "cube.vtk"), 3)
    assert D.parts == tuple(f"part{k}" for k in range(10, 16))
    centres = np.asarray(cube.cell_centers().points)
    x = centres + 0.2 * (centres - 0.5)                   # off each face centre, outside
    _, normal, part = D.closest(x)
    assert np.array_equal(part, np.arange(6))
    assert np.allclose(normal, 2 * (centres - 0.5))


@pytest.mark.parametrize("dim", [2, 3])
def test_wall_points_lie_on_the_surface_and_weigh_its_measure(dim):
    D = mesh_domain(DISK_MESH if dim == 2 else SPHERE_MESH, dim)
    h = 0.05
    x, normal, part, w = D.wall_points(h)
    assert np.max(np.abs(D.sdf(x))) < 1e-14
    assert abs(np.sum(w) - D.boundary_measure) < 1e-12 * D.boundary_measure
    assert np.allclose(np.linalg.norm(normal, axis=1), 1.0)
    # about one point per h^(dim-1) of boundary (3D: grid cells cut by the surface hold slivers)
    count = D.boundary_measure / h ** (dim - 1)
    assert 0.9 * count < len(x) < (1.1 if dim == 2 else 2.5) * count
    # mirrored along the normal, a point on the wall stays where it is
    assert np.all(D.inside(x - 0.01 * normal)) and not np.any(D.inside(x + 0.01 * normal))


def test_bad_surfaces_name_the_file_and_the_problem(tmp_path):
    import meshio
    path = make_mesh.sphere_surface(str(tmp_path / "s.stl"), resolution=8)
    m = meshio.read(path)
    tri = m.cells[0].data
    meshio.write(str(tmp_path / "nonmanifold.stl"),
                 meshio.Mesh(m.points, [("triangle", np.concatenate([tri, tri[:1]]))]))
    with pytest.raises(ValueError, match=r"nonmanifold.stl: is not manifold: 3 edge\(s\) shared"):
        read_surface(str(tmp_path / "nonmanifold.stl"), 3)
    with pytest.raises(ValueError, match=r"s.stl: has 3D points|s.stl: has points off the plane"):
        read_surface(path, 2)
    c = meshio.read(make_mesh.circle_polyline(str(tmp_path / "c.vtk"), segments=16))
    meshio.write(str(tmp_path / "eight.vtk"), meshio.Mesh(
        np.concatenate([c.points, c.points + [1.0, 0, 0]]),
        [("line", np.concatenate([c.cells[0].data, c.cells[0].data + 16, [[0, 24]]]))]))
    with pytest.raises(ValueError, match="eight.vtk: is not a simple closed polyline"):
        read_surface(str(tmp_path / "eight.vtk"), 2)
    with pytest.raises(ValueError, match="needs domain.file"):
        make_domain("mesh", [[0, 1], [0, 1]])


def test_a_mesh_that_holds_no_lattice_cell_is_refused_and_cells_not_square_are_warned_about(tmp_path):
    import sphpoisson
    from sphpoisson.errors import CaseError
    tiny = make_mesh.sphere_surface(str(tmp_path / "tiny.stl"), radius=0.01, resolution=8)
    case = {"domain": {"dim": 3, "shape": "mesh", "file": tiny, "box": [[0.0, 1.0]] * 3},
            "particles": {"n": [8, 8, 8]}, "problem": {"exact": "x", "source": "0"}}
    with pytest.raises(CaseError, match=r"particles.n = \[8, 8, 8\]: no lattice cell centre lies inside the mesh "
                                        r"of .*tiny.stl, so there is no unknown to solve for"):
        sphpoisson.run(case, comm=MPI.COMM_SELF)
    r = sphpoisson.run({"particles": {"n": [24, 12]}, "problem": {"exact": "x*y", "source": "0"}}, comm=MPI.COMM_SELF)
    assert r.summary["warnings"] == [
        "particles.n = [24, 12] over domain.box gives cells of 0.0417 x 0.0833, not square: the kernel is isotropic, "
        "so the error is the coarser spacing's; particles.n = [24, 24] gives square cells"]


def test_surfaces_that_cross_themselves_are_refused_and_cavities_are_not(tmp_path):
    """Overlapping parts (two spheres, two circles in one file) and a surface pushed through
    itself are refused naming the file and where; a part wholly inside another (a cavity, an
    annulus) is a domain."""
    import meshio
    sphere = meshio.read(make_mesh.sphere_surface(str(tmp_path / "s.stl"), resolution=12))
    circle = meshio.read(make_mesh.circle_polyline(str(tmp_path / "c.vtk"), segments=32))

    def two(mesh, other, name, flip=False):
        cells = mesh.cells[0].data
        second = cells[:, ::-1] if flip else cells
        path = str(tmp_path / name)
        meshio.write(path, meshio.Mesh(np.concatenate([mesh.points, other]),
                                       [(mesh.cells[0].type, np.concatenate([cells, second + len(mesh.points)]))]))
        return path

    shrunk = sphere.points.copy()
    shrunk = (shrunk - 0.5) * 0.3 + 0.5
    ring = circle.points.copy()
    ring[:, :2] = (ring[:, :2] - 0.5) * 0.3 + 0.5
    poked = sphere.points.copy()
    poked[np.argmax(poked[:, 0])] = [-0.2, 0.5, 0.5]                   # a vertex through the far side
    meshio.write(str(tmp_path / "poked.stl"), meshio.Mesh(poked, [("triangle", sphere.cells[0].data)]))
    for path, dim in ((two(sphere, sphere.points + [0.4, 0, 0], "overlap.stl"), 3), (str(tmp_path / "poked.stl"), 3)):
        with pytest.raises(ValueError, match=r"is not a simple closed surface: \d+ pair\(s\) of its facets cross"):
            read_surface(path, dim)
    with pytest.raises(ValueError, match=r"overlap.vtk: is not a simple closed polyline: \d+ pair\(s\) of its "
                                         r"segments cross or touch"):
        read_surface(two(circle, circle.points + [0.4, 0, 0], "overlap.vtk"), 2)
    cavity = read_surface(two(sphere, shrunk, "cavity.stl", flip=True), 3)
    annulus = read_surface(two(circle, ring, "annulus.vtk"), 2)
    assert len(cavity.cells) == 2 * len(sphere.cells[0].data) and len(annulus.loops) == 2


# --------------------------------------------------------------------------------------------
# The Poisson solve on mesh domains
# --------------------------------------------------------------------------------------------


def errors(case, ns, *overrides, comm=MPI.COMM_SELF):
    out = []
    for n in ns:
        _, s = solve_sph(comm, load_case(case, [f"particles.n={n}", "solver.rtol=1e-12", *overrides]), StageTimer())
        assert s["ksp"]["converged"], s["ksp"]
        out.append(s["error"]["l2"])
    return np.array(out)


def observed_orders(ns, e):
    ns = np.asarray(ns, dtype=float)
    return np.log(e[:-1] / e[1:]) / np.log(ns[1:] / ns[:-1])


@pytest.mark.parametrize("extra", [(), ("particles.distribution=perturbed", "particles.eta=0.3")],
                         ids=["uniform", "perturbed"])
def test_mesh_disk_converges_at_second_order_with_fatehi_manzari(extra):
    ns = [16, 32, 64]
    e = errors(MESH_DISK, ns, *extra)
    p = observed_orders(ns, e)
    assert np.all(p >= 1.8), f"orders {p}, errors {e}"


def test_mesh_sphere_converges_at_second_order_with_fatehi_manzari():
    ns = [8, 12, 16]
    e = errors(MESH_SPHERE, ns)
    p = observed_orders(ns, e)
    assert np.all(p >= 1.8), f"orders {p}, errors {e}"


def test_mesh_disk_solves_the_analytic_disk_problem_where_the_particles_coincide():
    """At these lattices no cell centre lies between the 256-gon and its circle, the dummies
    carry exact data and the walls enter only through which sites are inside: the mesh case
    and the analytic disk case (cases/disk.toml) solve the same system."""
    ns = [16, 32, 64]
    e_mesh = errors(MESH_DISK, ns)
    e_disk = errors(os.path.join(ROOT, "cases", "disk.toml"), ns, "sph.laplacian=fatehi_manzari")
    assert np.allclose(e_mesh, e_disk, rtol=1e-8, atol=0), (e_mesh, e_disk)


@pytest.mark.parametrize("method", ["none", "ghost1", "ghost2", "ghost12", "dummy"])
def test_every_boundary_treatment_works_on_a_mesh(method):
    """Each treatment on the mesh disk gives the analytic disk's error to within the facets'
    effect (the sites, images and wall points move by at most the facet tolerance, 3.8e-5,
    against dx = 1/32) and the analytic disk's convergence (the truncated ones: first order)."""
    ns = [16, 32]
    e_mesh = errors(MESH_DISK, ns, f"boundary.method={method}", "sph.laplacian=mea")
    e_disk = errors(os.path.join(ROOT, "cases", "disk.toml"), ns, f"boundary.method={method}")
    assert np.all(np.abs(e_mesh - e_disk) <= 0.05 * e_disk), (method, e_mesh, e_disk)


@pytest.mark.parametrize("method", ["ghost1", "ghost2"])
def test_wall_particles_and_mirror_images_on_a_surface_mesh(method):
    e_mesh = errors(MESH_SPHERE, [12], f"boundary.method={method}", "sph.laplacian=mea")
    e_ball = errors(os.path.join(ROOT, "cases", "ball.toml"), [12], f"boundary.method={method}")
    assert abs(e_mesh[0] - e_ball[0]) <= 0.1 * e_ball[0], (e_mesh, e_ball)


def test_neumann_on_a_tagged_part_converges():
    ns = [16, 32, 64]
    e = errors(MESH_DISK, ns, 'boundary.conditions.lower={type="neumann"}', "boundary.method=dummy")
    p = observed_orders(ns, e)
    assert np.all(p > 1.6), f"orders {p}, errors {e}"


def test_chaotic_particles_fill_the_mesh():
    _, s = solve_sph(MPI.COMM_SELF, load_case(MESH_DISK, ["particles.n=32", "particles.distribution=chaotic",
                                                          "sph.h_over_dx=2.0"]), StageTimer())
    assert s["ksp"]["converged"] and s["error"]["l2"] < 0.05


@pytest.mark.mpi
@pytest.mark.parallel
@pytest.mark.parametrize("overrides", [
    ("domain.shape=mesh", f'domain.file="{DISK_MESH}"', "boundary.method=dummy", "sph.laplacian=fatehi_manzari",
     "particles.distribution=perturbed", "particles.eta=0.3", 'boundary.conditions.lower={type="neumann"}'),
    ("domain.shape=mesh", f'domain.file="{DISK_MESH}"', "boundary.method=ghost2"),
    ("domain.dim=3", "domain.shape=mesh", f'domain.file="{SPHERE_MESH}"', "domain.box=[[0,1],[0,1],[0,1]]",
     "particles.n=[10,10,10]", "boundary.method=dummy", "sph.laplacian=fatehi_manzari",
     "particles.distribution=perturbed", "particles.eta=0.3"),
    ("domain.dim=3", "domain.shape=mesh", f'domain.file="{SPHERE_MESH}"', "domain.box=[[0,1],[0,1],[0,1]]",
     "particles.n=[10,10,10]", "boundary.method=ghost1", "particles.distribution=chaotic", "sph.h_over_dx=2.0"),
], ids=["disk-dummy-mixed-perturbed", "disk-ghost2", "sphere-dummy-perturbed", "sphere-ghost1-chaotic"])
def test_mesh_cases_give_the_same_solution_on_any_number_of_ranks(comm, overrides):
    s = same_solution_on_any_ranks(comm, "particles.n=[24,24]", *overrides)
    assert s["ksp"]["converged"]


def test_mesh_files_are_relative_to_the_case_file(tmp_path, monkeypatch):
    """``domain.file`` names a file next to the case file, from any working directory, in a
    study's base case and in its sweep too; the resolved case holds the absolute path."""
    from sphpoisson.studies.study import Study
    sub = tmp_path / "sub"
    sub.mkdir()
    make_mesh.circle_polyline(str(sub / "a.vtk"), segments=32)
    make_mesh.circle_polyline(str(sub / "b.vtk"), segments=64)
    (sub / "case.toml").write_text('[domain]\nshape = "mesh"\nfile = "a.vtk"\n'
                                   '[problem]\nexact = "x"\nsource = "0"\n')
    (tmp_path / "study.toml").write_text('base.case = "sub/case.toml"\n'
                                         '[sweep]\nvalues = { "domain.file" = ["a.vtk", "b.vtk"] }\n')
    monkeypatch.chdir(tmp_path)
    assert load_case(str(sub / "case.toml"))["domain"]["file"] == str(sub / "a.vtk")
    assert load_case("sub/case.toml", ['domain.file="b.vtk"'])["domain"]["file"] == str(sub / "b.vtk")
    study = Study(str(tmp_path / "study.toml"))
    files = [study._resolved(r["overrides"])[0]["domain"]["file"] for r in study.runs]
    assert files == [str(sub / "a.vtk"), str(sub / "b.vtk")]


def test_shipped_meshes_are_what_the_script_makes(tmp_path):
    """cases/meshes/ is scripts/make_mesh's output: the same surfaces (points, cells, parts)."""
    make_mesh.main(["--out", str(tmp_path)])
    for name, dim in (("disk.msh", 2), ("sphere.stl", 3)):
        a, b = read_surface(str(tmp_path / name), dim), read_surface(os.path.join(ROOT, "cases", "meshes", name), dim)
        assert np.array_equal(a.points, b.points) and np.array_equal(a.cells, b.cells)
        assert a.parts == b.parts and np.array_equal(a.part, b.part)
