"""Every output file read back through VTK's own readers (pyvista), the readers ParaView uses.

On any number of ranks: the ``.pvd`` collection, the ``.pvtu`` index and each ``.vtu`` piece open
in VTK; point counts, array names and dtypes match what the run wrote, and the values agree with
the run's summary (the relative L2 error recomputed from the arrays) and with our own reader.
"""

import importlib.util
import json
import os

import numpy as np
import pytest

from conftest import ROOT
from sph_helpers import collective_check

# pyvista (VTK) is imported by the tests that read, not at collection: it takes seconds to load.
pytestmark = pytest.mark.skipif(importlib.util.find_spec("pyvista") is None, reason="pyvista not installed")

POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")
BALL = os.path.join(ROOT, "cases", "ball.toml")

# dtype of each array the solver writes (the consistency arrays are float64 too).
DTYPES = {"u": np.float64, "u_exact": np.float64, "error": np.float64, "rank": np.int32,
          "kind": np.int32, "global_id": np.int64, "volume": np.float64, "neighbours": np.int32,
          "laplacian_fallback": np.int8}


def _run(comm, path, out, *sets):
    from sphpoisson.case import load_case
    from sphpoisson.pipeline import run
    run(comm, load_case(path, list(sets)), out_dir=str(out))
    with open(out / "summary.json") as f:
        return json.load(f)


def _l2(u, exact, volume):
    return np.sqrt(np.sum(volume * (u - exact) ** 2) / np.sum(volume * exact ** 2))


def _check_run(out, summary):
    import pyvista as pv
    from sphpoisson.output import read_pvtu
    ranks = summary["ranks"]
    n_points = summary["n_particles"] + summary["n_boundary_particles"]

    collection = pv.read(out / "solution.pvd")
    assert isinstance(collection, pv.MultiBlock) and collection.n_blocks == 1
    grid = pv.read(out / "solution.pvtu")
    assert isinstance(grid, pv.UnstructuredGrid)
    assert grid.n_points == collection[0].n_points == n_points
    assert grid.n_cells == n_points                       # one vertex cell per particle

    names = set(grid.point_data.keys())
    assert set(DTYPES) <= names
    assert {f"{k}" for k in summary.get("consistency", {})} <= names
    for name, dtype in DTYPES.items():
        assert grid.point_data[name].dtype == dtype, name
    assert set(collection[0].point_data.keys()) == names

    kind, gid = np.asarray(grid["kind"]), np.asarray(grid["global_id"])
    unknown = kind == 0
    assert int(unknown.sum()) == summary["n_particles"]
    assert len(np.unique(gid[unknown])) == summary["n_particles"]
    u, exact, volume = (np.asarray(grid[k]) for k in ("u", "u_exact", "volume"))
    np.testing.assert_array_equal(grid["error"], u - exact)
    assert _l2(u[unknown], exact[unknown], volume[unknown]) == pytest.approx(summary["error"]["l2"], rel=1e-12)
    assert np.max(np.abs(u - exact)[unknown]) / np.max(np.abs(exact[unknown])) == pytest.approx(
        summary["error"]["linf"], rel=1e-12)

    # The pieces, one per rank, each holding only its rank's particles.
    pieces = [pv.read(out / "solution" / f"piece_{r:04d}.vtu") for r in range(ranks)]
    assert sum(p.n_points for p in pieces) == n_points
    for r, p in enumerate(pieces):
        if p.n_points:
            assert set(p.point_data.keys()) == names
            assert np.all(np.asarray(p["rank"]) == r)
    assert not os.path.exists(out / "solution" / f"piece_{ranks:04d}.vtu")

    # VTK's reader and ours (meshio's) give the same points and arrays.
    points, data = read_pvtu(out / "solution.pvtu")
    np.testing.assert_array_equal(points, np.asarray(grid.points, dtype=np.float64))
    for name in names:
        np.testing.assert_array_equal(data[name], grid[name])


@pytest.mark.mpi
def test_2d_run_reads_back_through_vtk(comm, mpi_tmp_path):
    out = mpi_tmp_path / "p2"
    summary = _run(comm, POISSON, out, "particles.n=[20,20]", 'particles.distribution="perturbed"',
                   "particles.eta=0.3")

    def check():
        assert summary["ranks"] == comm.size
        _check_run(out, summary)
    collective_check(comm, check)


@pytest.mark.mpi
def test_3d_run_reads_back_through_vtk(comm, mpi_tmp_path):
    out = mpi_tmp_path / "ball"
    summary = _run(comm, BALL, out, "particles.n=[10,10,10]")

    def check():
        import pyvista as pv
        _check_run(out, summary)
        grid = pv.read(out / "solution.pvtu")
        assert np.ptp(np.asarray(grid.points), axis=0).min() > 0.9       # a 3D set, not a slab
    collective_check(comm, check)


@pytest.mark.mpi
def test_fd_run_reads_back_through_vtk(comm, mpi_tmp_path):
    out = mpi_tmp_path / "fd"
    summary = _run(comm, POISSON, out, 'method="fd"', "particles.n=[24,24]")

    def check():
        import pyvista as pv
        grid = pv.read(out / "solution.pvtu")
        assert grid.n_points == summary["n_particles"] == 24 * 24
        u, exact = np.asarray(grid["u"]), np.asarray(grid["u_exact"])
        assert grid["u"].dtype == np.float64
        # FD cells all have the same volume: the L2 of the summary is the unweighted one.
        assert np.sqrt(np.sum((u - exact) ** 2) / np.sum(exact ** 2)) == pytest.approx(
            summary["error"]["l2"], rel=1e-10)
    collective_check(comm, check)


@pytest.mark.mpi
@pytest.mark.parametrize("compression", ["none", "lz4", "zlib", "lzma"])
def test_every_compression_reads_back_through_vtk(comm, mpi_tmp_path, compression):
    out = mpi_tmp_path / compression
    summary = _run(comm, POISSON, out, "particles.n=[16,16]", f"output.compression={compression!r}")

    def check():
        _check_run(out, summary)
        header = (out / "solution" / "piece_0000.vtu").read_bytes()[:400]
        named = {"none": None, "lz4": b"vtkLZ4DataCompressor", "zlib": b"vtkZLibDataCompressor",
                 "lzma": b"vtkLZMADataCompressor"}[compression]
        assert (b"compressor" not in header) if named is None else (named in header)
    collective_check(comm, check)
