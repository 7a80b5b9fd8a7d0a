"""Scenes from files (particles.file, boundary.method = "given") and the Python API.

The scenes are the particle sets of built-in cases written to files (cases/scene_disk.py builds
them with the library's own generators), so a scene and its built-in case must give the same
solution; their difference is only the solver's (both solve to rtol 1e-12).  Marked ``mpi``:
they run serially and on 2 ranks, and compare across rank counts inside one run.
"""

import importlib.util
import os

import numpy as np
import pytest
from mpi4py import MPI

from conftest import ROOT
from sph_helpers import collective_assert, gather_by_id

pytestmark = pytest.mark.mpi

TIGHT = {"rtol": 1e-12}


def _disk_module():
    spec = importlib.util.spec_from_file_location("scene_disk", os.path.join(ROOT, "cases", "scene_disk.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


sd = _disk_module()


def _write_on_rank0(comm, path, points, arrays):
    if comm.rank == 0:
        sd.write(str(path), points, arrays)
    comm.Barrier()
    return str(path)


def _scene_case(path, laplacian="mcg", exact=sd.EXACT, **sph):
    return {"domain": {"dim": 2}, "particles": {"file": str(path)}, "boundary": {"method": "given"},
            "sph": {**({} if "h" in sph else {"h_over_dx": 1.5}), "laplacian": laplacian, **sph}, "solver": TIGHT,
            "problem": {"source": {"field": "f"}, **({"exact": exact} if exact else {})}}


def _unknowns(comm, result, name="u"):
    """Positions and ``name`` of every unknown (all ranks), sorted by position."""
    m = result["kind"] == 0
    x = np.concatenate(comm.allgather(result.points[m]))
    v = np.concatenate(comm.allgather(result[name][m]))
    order = np.lexsort(x.T[::-1])
    return x[order], v[order]


def _same_solution(comm, a, b):
    xa, ua = _unknowns(comm, a)
    xb, ub = _unknowns(comm, b)
    assert np.array_equal(xa, xb), "not the same particle set"
    return float(np.max(np.abs(ua - ub)) / np.max(np.abs(ua)))


@pytest.mark.parametrize("fmt,laplacian", [("npz", "mcg"), ("vtu", "fatehi_manzari"), ("csv", "mea")])
def test_disk_scene_file_gives_the_builtin_disk_solution(comm, mpi_tmp_path, fmt, laplacian):
    import sphpoisson
    points, arrays = sd.disk_scene(24)
    path = _write_on_rank0(comm, mpi_tmp_path / f"disk.{fmt}", points, arrays)
    builtin = sd.builtin_case(24)
    builtin["sph"]["laplacian"] = laplacian
    builtin["solver"] = TIGHT
    a = sphpoisson.run(builtin, comm=comm)
    b = sphpoisson.run(_scene_case(path, laplacian), comm=comm)
    assert b.summary["n_particles"] == a.summary["n_particles"]
    assert b.summary["nnz"] == a.summary["nnz"]
    assert b.summary["h"] == pytest.approx(a.summary["h"], rel=1e-14)
    assert _same_solution(comm, a, b) < 1e-10
    assert b.summary["error"]["l2"] == pytest.approx(a.summary["error"]["l2"], rel=1e-8)


def _box_wall_scene(n, exact, neumann_part=1):
    """The particles of the built-in box case with ``ghost1`` wall particles: the lattice cell
    centres (unknowns) and the wall points (corners excluded, as ghost1 does), Dirichlet on every
    wall but xmax, which carries Neumann particles (flux and outward normal)."""
    from sphpoisson.geometry.shapes import make_domain
    from sphpoisson.expressions import compile_expression
    box = make_domain("box", [[0.0, 1.0], [0.0, 1.0]])
    dx = 1.0 / n
    c = (np.arange(n) + 0.5) * dx
    inner = np.stack(np.meshgrid(c, c, indexing="ij"), axis=-1).reshape(-1, 2)
    wx, wnormal, wpart, weight = box.wall_points(np.array([dx, dx]))
    keep = weight > 0
    wx, wnormal, wpart, weight = wx[keep], wnormal[keep], wpart[keep], weight[keep]
    u = compile_expression(exact)
    points = np.concatenate([inner, wx])
    m = len(inner)
    kind = np.concatenate([np.zeros(m, np.int32), np.where(wpart == neumann_part, 2, 1)])
    normal = np.concatenate([np.zeros((m, 2)), wnormal])
    grad = u.derivatives(points)[1]
    arrays = {"volume": np.concatenate([np.full(m, dx * dx), weight * 0.5 * dx]), "kind": kind,
              "value": np.where(kind == 1, u.at(points), 0.0), "flux": np.einsum("na,na->n", grad, normal),
              "normal": np.pad(normal, ((0, 0), (0, 1))), "f": -2 * np.pi ** 2 * u.at(points)}
    return points, arrays


@pytest.mark.parametrize("laplacian", ["mcg", "fatehi_manzari"])
def test_box_scene_with_neumann_particles_gives_the_builtin_ghost1_solution(comm, mpi_tmp_path, laplacian):
    import sphpoisson
    n = 20
    points, arrays = _box_wall_scene(n, sd.EXACT)
    path = _write_on_rank0(comm, mpi_tmp_path / "box.vtu", points, arrays)
    builtin = {"particles": {"n": [n, n]}, "sph": {"h_over_dx": 1.3, "laplacian": laplacian},
               "boundary": {"method": "ghost1", "conditions": {"xmax": {"type": "neumann"}}},
               "problem": {"exact": sd.EXACT, "source": sd.SOURCE}, "solver": TIGHT}
    a = sphpoisson.run(builtin, comm=comm)
    b = sphpoisson.run(_scene_case(path, laplacian, h_over_dx=1.3), comm=comm)
    assert not b.summary["boundary"]["symmetric"]       # the Neumann rule is not symmetric, as ghost1's
    assert _same_solution(comm, a, b) < 1e-10


@pytest.mark.mpi
@pytest.mark.parallel
def test_a_scenes_neumann_layer_is_held_where_its_rows_are(comm, mpi_tmp_path):
    """The unknowns near the kind 2 particles come to the ranks whose particles need them, not
    to every rank: on several ranks the largest share is below the one-rank layer, and the
    solution is the one-rank solution."""
    import sphpoisson
    points, arrays = _box_wall_scene(24, sd.EXACT)
    path = _write_on_rank0(comm, mpi_tmp_path / "box.vtu", points, arrays)
    case = _scene_case(path, "mcg", h_over_dx=1.3)
    many = sphpoisson.run(case, comm=comm)
    one = sphpoisson.run(case, comm=MPI.COMM_SELF) if comm.Get_rank() == 0 else None
    layer = many.summary["partition"]["layer_per_rank"]
    whole = comm.bcast(one.summary["partition"]["layer_per_rank"][0] if one else None)
    collective_assert(comm, max(layer) < whole, f"layer per rank {layer}, whole {whole}")
    if comm.Get_rank() == 0:
        ids = np.argsort(one.arrays["global_id"])
        u_one = one.arrays["u"][ids]
    gathered = gather_by_id(comm, many.arrays["global_id"], many.arrays["u"])
    collective_assert(comm, comm.Get_rank() != 0 or np.max(np.abs(gathered[1] - u_one)) < 1e-10)


def observed_orders(dx, err):
    dx, err = np.log(dx), np.log(err)
    return np.diff(err) / np.diff(dx)


def test_fatehi_manzari_converges_at_second_order_on_disk_scenes(comm, mpi_tmp_path):
    import sphpoisson
    ns, dx, err = (16, 32, 64), [], []
    for n in ns:
        points, arrays = sd.disk_scene(n)
        path = _write_on_rank0(comm, mpi_tmp_path / f"disk{n}.npz", points, arrays)
        s = sphpoisson.run(_scene_case(path, "fatehi_manzari"), comm=comm).summary
        dx.append(s["dx"])
        err.append(s["error"]["l2"])
    orders = observed_orders(dx, err)
    print(f"fatehi_manzari on disk scenes n = {ns}: L2 {err}, observed orders {orders}")
    assert np.all(orders >= 1.8), (err, orders)


def test_a_run_without_exact_solution_reports_no_error_norms(comm, mpi_tmp_path):
    import json
    import sphpoisson
    points, arrays = sd.disk_scene(16)
    path = _write_on_rank0(comm, mpi_tmp_path / "disk.npz", points, arrays)
    out = mpi_tmp_path / "noexact"
    r = sphpoisson.run(_scene_case(path, exact=None), comm=comm, out_dir=str(out))
    s = r.summary
    assert s["error"] is None and s["exact_solution"] is False
    assert s["ksp"]["converged"] and s["ksp"]["true_residual_relative"] < 1e-10
    assert "consistency" in s and "u_exact" not in r.arrays and "error" not in r.arrays
    with_exact = sphpoisson.run(_scene_case(path), comm=comm)
    assert _same_solution(comm, r, with_exact) == 0.0
    ok = None
    if comm.rank == 0:
        with open(out / "summary.json") as f, open(out / "run.log") as g:
            ok = json.load(f)["error"] is None and "error: none measured (no problem.exact" in g.read()
    collective_assert(comm, ok, "summary.json or run.log report an error norm")


def test_the_output_of_a_run_is_the_input_of_the_next(comm, mpi_tmp_path):
    """Round trip: a run's solution.pvtu as the scene of the next run, its "u" as the Dirichlet
    values, its "source" as the source, its "u_exact" as the exact solution."""
    import sphpoisson
    points, arrays = sd.disk_scene(20)
    path = _write_on_rank0(comm, mpi_tmp_path / "disk.vtu", points, arrays)
    first = sphpoisson.run(_scene_case(path, "fatehi_manzari"), comm=comm, out_dir=str(mpi_tmp_path / "first"))
    again = {"domain": {"dim": 2}, "particles": {"file": str(mpi_tmp_path / "first" / "solution.pvtu"), "value": "u"},
             "boundary": {"method": "given"}, "sph": {"h_over_dx": 1.5, "laplacian": "fatehi_manzari"},
             "solver": TIGHT, "problem": {"source": {"field": "source"}, "exact": {"field": "u_exact"}}}
    second = sphpoisson.run(again, comm=comm)
    assert second.summary["n_particles"] == first.summary["n_particles"]
    assert _same_solution(comm, first, second) < 1e-10
    assert second.summary["error"]["l2"] == pytest.approx(first.summary["error"]["l2"], rel=1e-8)


@pytest.mark.parallel
def test_results_do_not_depend_on_the_rank_count(comm, mpi_tmp_path):
    """Rank 0 alone (COMM_SELF) and every rank together solve the same scene."""
    import sphpoisson
    from mpi4py import MPI
    points, arrays = sd.disk_scene(20)
    path = _write_on_rank0(comm, mpi_tmp_path / "disk.npz", points, arrays)
    case = _scene_case(path, "fatehi_manzari")
    together = sphpoisson.run(case, comm=comm)
    x, u = _unknowns(comm, together)
    alone = sphpoisson.run(case, comm=MPI.COMM_SELF) if comm.rank == 0 else None
    diff = None
    if comm.rank == 0:
        xs, us = _unknowns(MPI.COMM_SELF, alone)
        same = np.array_equal(x, xs) and alone.summary["nnz"] == together.summary["nnz"]
        diff = float(np.max(np.abs(u - us)) / np.max(np.abs(u))) if same else np.inf
    diff = comm.bcast(diff)
    print(f"1 rank vs {comm.size} ranks: max |u_1 - u_{comm.size}| / max |u| = {diff:.2e}")
    assert diff < 1e-10


def test_solve_on_arrays_equals_run_on_the_file(comm, mpi_tmp_path):
    """sphpoisson.solve: each rank passes its slice of the arrays; the answer is the file's."""
    import sphpoisson
    from sphpoisson.particles import id_slice
    points, arrays = sd.disk_scene(20)
    path = _write_on_rank0(comm, mpi_tmp_path / "disk.npz", points, arrays)
    from_file = sphpoisson.run(_scene_case(path, "fatehi_manzari"), comm=comm)
    a, b = id_slice(len(points), comm.rank, comm.size)
    r = sphpoisson.solve(points[a:b], arrays["volume"][a:b], arrays["f"][a:b], kind=arrays["kind"][a:b],
                         value=arrays["value"][a:b], exact=sd.EXACT, comm=comm,
                         options={"sph.h_over_dx": 1.5, "sph.laplacian": "fatehi_manzari", "solver.rtol": 1e-12})
    assert _same_solution(comm, from_file, r) < 1e-10
    assert r.summary["error"]["l2"] == pytest.approx(from_file.summary["error"]["l2"], rel=1e-8)
    # global ids are the rows of the input: every owned particle's position is that row's
    assert np.array_equal(r.points, points[r["global_id"]])


def test_shepard_volumes_of_a_scene_without_volumes(comm, mpi_tmp_path):
    """Without a volume array: V = 1 / sum_j W; on a lattice, inside the set by more than the
    support, that is the cell volume to the kernel's lattice sum rule."""
    import sphpoisson
    from sphpoisson import kernels
    n = 32
    points, arrays = sd.disk_scene(n, eta=0.0)
    del arrays["volume"]
    path = _write_on_rank0(comm, mpi_tmp_path / "disk.npz", points, arrays)
    r = sphpoisson.run(_scene_case(path, h=1.5 / n, laplacian="mcg"), comm=comm)
    h = 1.5 / n
    # The lattice sum of the cubic spline at h = 1.5 dx, from the kernel itself (no solve).
    k = kernels.get("cubic_spline", 2)
    i = np.arange(-4, 5) * (1.0 / n)
    rr = np.hypot(*np.meshgrid(i, i))
    cell = 1.0 / k.W(rr, h).sum()
    deep = np.hypot(*(r.points - 0.5).T) < 0.5 - k.support * h
    assert comm.allreduce(int(deep.sum())) > 100
    assert np.allclose(r["volume"][deep], cell, rtol=1e-12, atol=0)
    assert abs(cell * n * n - 1.0) < 1e-2          # the Shepard cell volume is the lattice's to 1 %
    assert r.summary["ksp"]["converged"]


@pytest.mark.parametrize("fmt", ["npz", "npz-compressed", "csv", "vtu", "vtk", "pvtu"])
def test_every_format_gives_each_rank_its_rows_in_file_order(comm, mpi_tmp_path, fmt):
    """Each rank reads a slice (npz: memory-mapped or decompressed; pvtu: whole pieces; csv and
    meshio formats: scattered by rank 0); together the slices are the file, in order."""
    from sphpoisson.output import write_pvtu
    from sphpoisson.scene import read_rows
    rng = np.random.default_rng(3)
    points = rng.random((101, 2))
    arrays = {"volume": rng.random(101), "normal": rng.random((101, 2)), "kind": rng.integers(0, 3, 101)}
    path = str(mpi_tmp_path / f"scene.{fmt.split('-')[0]}")
    if fmt == "pvtu":
        # three pieces of unequal size, whatever the rank count of this run
        path = str(mpi_tmp_path / "three")
        if comm.rank == 0:
            from mpi4py import MPI
            cuts = [0, 10, 60, 101]
            for k in range(3):
                sub = slice(cuts[k], cuts[k + 1])
                write_pvtu(MPI.COMM_SELF, f"{path}{k}", "solution", points[sub],
                           {"volume": arrays["volume"][sub], "kind": arrays["kind"][sub].astype(np.int32),
                            "normal": np.pad(arrays["normal"][sub], ((0, 0), (0, 1)))})
            # one index over the three pieces
            with open(f"{path}0/solution.pvtu") as f:
                text = f.read()
            pieces = "".join(f'    <Piece Source="{path}{k}/solution/piece_0000.vtu"/>\n' for k in range(3))
            text = text.replace('    <Piece Source="solution/piece_0000.vtu"/>\n', pieces)
            with open(f"{path}.pvtu", "w") as f:
                f.write(text)
        path += ".pvtu"
    elif comm.rank == 0:
        if fmt == "npz-compressed":
            np.savez_compressed(path, points=points, **arrays)
        else:
            sd.write(path, points, arrays)
    comm.Barrier()
    rows = read_rows(comm, path, {"volume", "normal", "kind", "absent"})
    got = comm.allgather((rows.start, rows.x, rows.arrays))
    assert all(r[0] == sum(len(g[1]) for g in got[:k]) for k, r in enumerate(got))
    assert rows.n_total == 101 and "absent" not in rows.arrays
    x = np.concatenate([g[1] for g in got])
    assert np.array_equal(x[:, :2], points) and np.all(x[:, 2:] == 0)
    for name in ("volume", "kind"):
        assert np.array_equal(np.concatenate([g[2][name] for g in got]), arrays[name]), name
    normal = np.concatenate([g[2]["normal"] for g in got])
    assert np.array_equal(normal[:, :2], arrays["normal"])


def test_a_builtin_case_without_exact_solution(comm):
    """problem.exact is optional for built-in cases too where nothing needs it: a periodic box
    (pure Neumann-like: defined up to a constant, fixed at zero mean) gives the solution of the
    same case with its (zero-mean) exact solution, without error norms."""
    import sphpoisson
    case = {"particles": {"n": [24, 24]}, "boundary": {"periodic": ["x", "y"]}, "solver": TIGHT,
            "problem": {"source": "sin(2*pi*x)*sin(2*pi*y)"}}
    a = sphpoisson.run(case, comm=comm)
    b = sphpoisson.run({**case, "problem": {**case["problem"], "exact": "-sin(2*pi*x)*sin(2*pi*y)/(8*pi^2)"}},
                       comm=comm)
    assert a.summary["error"] is None and b.summary["error"]["l2"] < 1e-2
    assert _same_solution(comm, a, b) < 1e-12


def test_fatehi_manzari_converges_at_second_order_with_neumann_particles(comm, mpi_tmp_path):
    """The box scene with a Neumann wall layer (kind 2, flux and normal as arrays) on xmax."""
    import sphpoisson
    ns, dx, err = (16, 32, 64), [], []
    for n in ns:
        points, arrays = _box_wall_scene(n, sd.EXACT)
        path = _write_on_rank0(comm, mpi_tmp_path / f"box{n}.npz", points, arrays)
        s = sphpoisson.run(_scene_case(path, "fatehi_manzari", h_over_dx=1.3), comm=comm).summary
        dx.append(s["dx"])
        err.append(s["error"]["l2"])
    orders = observed_orders(dx, err)
    print(f"fatehi_manzari on box scenes with a Neumann wall, n = {ns}: L2 {err}, observed orders {orders}")
    assert np.all(orders >= 1.8), (err, orders)
