"""Tests of sphpoisson.output: parallel VTK round trips, atomic files and staged directories.

Every rank asserts on the same data (files on the shared ``mpi_tmp_path``), so a failure fails
all ranks together instead of leaving one waiting in a collective.
"""

import json
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from sphpoisson.outdir import MARKER
from sphpoisson import output
from sphpoisson.output import (atomic_write_json, atomic_write_text, piece_header, read_pvd, read_pvtu,
                               staged_output, write_pvtu)

pytestmark = pytest.mark.mpi


def _count(rank):
    # Uneven piece sizes, and rank 1 (when it exists) owns no points.
    return 0 if rank == 1 else 3 + 2 * rank


def _fields(gid):
    """Point data as a function of the global index, so every rank can build the global result."""
    return {
        "f64": np.sin(gid + 0.25),
        "f32": (gid / 7).astype(np.float32),
        "i8": (gid % 100 - 50).astype(np.int8),
        "u8": (gid * 37 % 256).astype(np.uint8),
        "i32": (-3 * gid).astype(np.int32),
        "i64": gid * 2**40 + 1,
        "vel": np.column_stack([gid * 0.5, -gid * 1.0, np.cos(gid)]),
    }


def _points(gid):
    return np.column_stack([gid * 0.1, 1.0 / (gid + 1)])  # 2-D: the writer pads z with zeros


def _local(comm):
    start = sum(_count(r) for r in range(comm.rank))
    gid = np.arange(start, start + _count(comm.rank), dtype=np.int64)
    return _points(gid), _fields(gid)


def _global(comm):
    gid = np.arange(sum(_count(r) for r in range(comm.size)), dtype=np.int64)
    return np.pad(_points(gid), ((0, 0), (0, 1))), _fields(gid)


EXPECTED_TYPES = {"f64": ("Float64", "1"), "f32": ("Float32", "1"), "i8": ("Int8", "1"),
                  "u8": ("UInt8", "1"), "i32": ("Int32", "1"), "i64": ("Int64", "1"),
                  "vel": ("Float64", "3")}


def test_round_trip_in_global_order(comm, mpi_tmp_path):
    points, fields = _local(comm)
    pvtu = write_pvtu(comm, mpi_tmp_path / "vtk", "particles", points, fields)
    assert pvtu == mpi_tmp_path / "vtk" / "particles.pvtu"
    assert comm.allgather(str(pvtu)) == [str(pvtu)] * comm.size

    got_points, got = read_pvtu(pvtu)
    want_points, want = _global(comm)
    assert got_points.dtype == np.float64 and got_points.shape == want_points.shape
    np.testing.assert_array_equal(got_points, want_points)
    assert set(got) == set(want)
    for key, value in want.items():
        assert got[key].dtype == value.dtype, key
        assert got[key].shape == value.shape, key
        np.testing.assert_array_equal(got[key], value, err_msg=key)


def test_pvtu_and_pvd_structure(comm, mpi_tmp_path):
    points, fields = _local(comm)
    pvtu = write_pvtu(comm, mpi_tmp_path, "step", points, fields)
    grid = ET.parse(pvtu).getroot().find("PUnstructuredGrid")
    assert grid.get("GhostLevel") == "0"
    sources = [p.get("Source") for p in grid.iterfind("Piece")]
    assert sources == [f"step/piece_{r:04d}.vtu" for r in range(comm.size)]
    assert all((mpi_tmp_path / s).is_file() for s in sources)
    declared = {a.get("Name"): (a.get("type"), a.get("NumberOfComponents"))
                for a in grid.iterfind("PPointData/PDataArray")}
    assert declared == EXPECTED_TYPES
    assert grid.find("PPointData").get("Scalars") in declared
    (pts,) = grid.iterfind("PPoints/PDataArray")
    assert (pts.get("type"), pts.get("NumberOfComponents")) == ("Float64", "3")

    # The declarations must match what each piece actually contains, or ParaView rejects it.
    for s in sources:
        piece = piece_header(mpi_tmp_path / s)
        in_piece = {a.get("Name"): (a.get("type"), a.get("NumberOfComponents", "1"))
                    for a in piece.iterfind(".//PointData/DataArray")}
        assert in_piece == EXPECTED_TYPES, s

    assert read_pvd(mpi_tmp_path / "step.pvd") == [(0.0, "step.pvtu")]
    assert not list(mpi_tmp_path.rglob("*.tmp"))


def test_all_ranks_zero_points(comm, mpi_tmp_path):
    fields = {"phi": np.zeros(0), "tag": np.zeros(0, np.int32), "v": np.zeros((0, 3))}
    pvtu = write_pvtu(comm, mpi_tmp_path, "empty", np.zeros((0, 3)), fields)
    pts, data = read_pvtu(pvtu)
    assert pts.shape == (0, 3) and pts.dtype == np.float64
    assert {k: (v.dtype, v.shape) for k, v in data.items()} == {
        "phi": (np.float64, (0,)), "tag": (np.int32, (0,)), "v": (np.float64, (0, 3))}
    piece = ET.parse(mpi_tmp_path / "empty" / "piece_0000.vtu").getroot()
    assert piece.get("type") == "UnstructuredGrid"
    assert piece.find(".//Piece").get("NumberOfPoints") == "0"
    assert [a.get("type") for a in piece.iterfind(".//PointData/DataArray")] == [
        "Float64", "Int32", "Float64"]


@pytest.mark.parametrize("bad", ["name", "dtype"])
def test_mismatched_arrays_raise_on_every_rank(comm, mpi_tmp_path, bad):
    if comm.size == 1:
        pytest.skip("needs at least two ranks")
    n = _count(comm.rank)
    fields = {"a": np.zeros(n)}
    if comm.rank == comm.size - 1:
        fields = {"b": np.zeros(n)} if bad == "name" else {"a": np.zeros(n, np.int32)}
    with pytest.raises(ValueError, match="disagree"):
        write_pvtu(comm, mpi_tmp_path, "bad", np.zeros((n, 3)), fields)
    comm.Barrier()
    assert not (mpi_tmp_path / "bad").exists() and not (mpi_tmp_path / "bad.pvtu").exists()


def test_invalid_input_on_one_rank_raises_on_every_rank(comm, mpi_tmp_path):
    n = 4
    shape = (n, 2) if comm.rank == 0 else (n,)  # (n, 2) is neither a scalar nor a 3-vector
    with pytest.raises(ValueError, match="rank 0"):
        write_pvtu(comm, mpi_tmp_path, "bad", np.zeros((n, 3)), {"a": np.zeros(shape)})
    comm.Barrier()
    assert not (mpi_tmp_path / "bad").exists()


def test_piece_write_failure_raises_on_every_rank(comm, mpi_tmp_path, monkeypatch):
    def broken(*args, **kwargs):
        raise OSError("disk full")

    if comm.rank == comm.size - 1:
        monkeypatch.setattr(output, "write_piece", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_pvtu(comm, mpi_tmp_path, "broken", np.ones((2, 3)), {"a": np.ones(2)})
    comm.Barrier()
    assert not (mpi_tmp_path / "broken.pvtu").exists()
    assert not list(mpi_tmp_path.rglob("*.tmp"))


def test_a_piece_that_cannot_be_written_is_an_error_naming_it(tmp_path, capfd):
    with pytest.raises(OSError, match="could not write .*missing/piece.vtu: No such file or directory"):
        output.write_piece(tmp_path / "missing" / "piece.vtu", np.ones((2, 3)), {"a": np.ones(2)}, "none")
    assert capfd.readouterr().err == ""


def test_a_piece_vtk_cannot_read_is_an_error_with_vtks_message(tmp_path, capfd):
    (tmp_path / "bad.vtu").write_text("<VTKFile type='UnstructuredGrid'><UnstructuredGrid><Piece")
    with pytest.raises(ValueError, match="bad.vtu: VTK cannot read it as an unstructured grid"):
        output.read_piece(tmp_path / "bad.vtu")
    assert capfd.readouterr().err == ""


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir() if ".partial-" in p.name or ".old-" in p.name)


def test_staged_output_publishes_on_success(comm, mpi_tmp_path):
    final = mpi_tmp_path / "results" / "run1"
    for attempt in range(2):  # the second run replaces a previous complete result
        with staged_output(comm, final) as stage:
            assert stage.is_dir() and [p.name for p in stage.iterdir()] == [MARKER]  # only the marker
            assert ".partial-" in stage.name and stage.parent == final.parent
            assert comm.allgather(str(stage)) == [str(stage)] * comm.size
            assert not final.exists() or (final / "summary.json").is_file()
            points, fields = _local(comm)
            write_pvtu(comm, stage, "particles", points, fields)
            if comm.rank == 0:
                atomic_write_json(stage / "summary.json", {"attempt": attempt})
        assert json.loads((final / "summary.json").read_text()) == {"attempt": attempt}
        assert (final / "particles.pvtu").is_file() and (final / "particles.pvd").is_file()
        np.testing.assert_array_equal(read_pvtu(final / "particles.pvtu")[0], _global(comm)[0])
        assert _leftovers(final.parent) == []
        comm.Barrier()


@pytest.mark.parametrize("previous", [False, True])
def test_staged_output_exception_leaves_no_result(comm, mpi_tmp_path, previous):
    final = mpi_tmp_path / "run"
    if previous:
        with staged_output(comm, final) as stage:
            if comm.rank == 0:
                atomic_write_text(stage / "marker.txt", "complete")
    with pytest.raises(RuntimeError, match="solver blew up"):
        with staged_output(comm, final) as stage:
            if comm.rank == 0:
                atomic_write_text(stage / "marker.txt", "half")
                atomic_write_text(stage / "extra.txt", "half")
            comm.Barrier()  # every rank is done with the stage before rank 0 removes it
            raise RuntimeError("solver blew up")
    comm.Barrier()
    if previous:
        assert sorted(p.name for p in final.iterdir()) == sorted([MARKER, "marker.txt"])
        assert (final / "marker.txt").read_text() == "complete"
    else:
        assert not final.exists()
    assert _leftovers(mpi_tmp_path) == []


def test_atomic_write_json_numpy_round_trip(comm, mpi_tmp_path):
    path = mpi_tmp_path / f"summary_{comm.rank}.json"  # one file per rank: no write races
    obj = {"l2": np.float64(1.5e-3), "n": np.int64(12345678901), "ok": np.bool_(True),
           "f32": np.float32(0.5), "hist": np.arange(4, dtype=np.int32),
           "nested": {"grid": np.array([[1.0, 2.0], [3.0, 4.0]]), "name": "case"}}
    atomic_write_json(path, obj)
    assert json.loads(path.read_text()) == {
        "l2": 1.5e-3, "n": 12345678901, "ok": True, "f32": 0.5, "hist": [0, 1, 2, 3],
        "nested": {"grid": [[1.0, 2.0], [3.0, 4.0]], "name": "case"}}
    assert "\n  " in path.read_text()  # indented

    # An unserialisable value fails before the file is touched: the old content survives.
    with pytest.raises(TypeError):
        atomic_write_json(path, {"bad": object()})
    assert json.loads(path.read_text())["n"] == 12345678901
    atomic_write_text(path, "replaced")
    assert path.read_text() == "replaced"
    assert not list(mpi_tmp_path.glob(f".summary_{comm.rank}.json.*"))


def _strict_json(text):
    def refuse(word):
        raise ValueError(f"not JSON: {word}")
    return json.loads(text, parse_constant=refuse)


def test_atomic_write_json_writes_non_finite_numbers_as_null(tmp_path):
    path = tmp_path / "summary.json"
    obj = {"ksp": {"residual_norm": float("nan"), "true_residual_relative": np.float64(np.inf)},
           "error": {"l2": -np.inf, "linf": np.float32(np.nan), "relative": True},
           "rms": np.array([1.0, np.nan]), "pair": (np.inf, 2.5), "n": 3}
    atomic_write_json(path, obj)
    assert _strict_json(path.read_text()) == {
        "ksp": {"residual_norm": None, "true_residual_relative": None},
        "error": {"l2": None, "linf": None, "relative": True},
        "rms": [1.0, None], "pair": [None, 2.5], "n": 3}


@pytest.mark.mpi
@pytest.mark.parametrize("method", ["sph", "fd"])
def test_every_solve_writes_a_paraview_state(comm, mpi_tmp_path, method):
    import ast
    import subprocess
    from conftest import subprocess_env
    from sph_helpers import case_with, collective_check, paraview_batch
    from sphpoisson.pipeline import run
    out = mpi_tmp_path / f"view_{method}"
    summary = run(comm, case_with("particles.n=[12,12]", f"method={method}"), out_dir=str(out))
    assert "view.py" in summary["files"]
    text = (out / "view.py").read_text()
    ast.parse(text)                                        # valid Python
    assert "solution.pvd" in text and '("u", "error")' in text and repr(str(out.resolve())) in text
    comm.Barrier()
    command, env, _ = paraview_batch(subprocess_env())
    if command is None:
        return                                             # rendered only where ParaView can render

    def check():
        proc = subprocess.run([*command, str(out / "view.py"), "--save"], capture_output=True, text=True,
                              timeout=300, env=env)
        assert proc.returncode == 0, proc.stdout + proc.stderr
        for array in ("u", "error"):
            assert (out / f"view_{array}.png").stat().st_size > 1000
    collective_check(comm, check)


def test_staged_output_never_replaces_a_directory_that_appeared_meanwhile(comm, mpi_tmp_path):
    final = mpi_tmp_path / "run"
    with pytest.raises(RuntimeError, match="did not create"):
        with staged_output(comm, final) as stage:
            if comm.rank == 0:
                atomic_write_text(stage / "summary.json", "{}")
                final.mkdir()                                   # the user's, made during the run
                atomic_write_text(final / "thesis.tex", "years of work")
            comm.Barrier()
    comm.Barrier()
    assert (final / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in final.iterdir()) == ["thesis.tex"]
    assert _leftovers(mpi_tmp_path) == []


def test_the_staging_directory_goes_while_another_writer_still_adds_pieces(tmp_path):
    # A signal ends the job from rank 0 while the other ranks still write their pieces: the
    # removal must not stop at the first rmdir that finds a new file.
    import threading
    from sphpoisson.output import _remove_tree
    staging = tmp_path / "out.partial-0123456789ab"
    staging.mkdir()
    stop = threading.Event()

    def writer():                         # the pieces of the ranks still at work: a bounded number
        for k in range(300):
            if stop.is_set():
                return
            try:
                (staging / f"piece_{k}.vtu").write_bytes(b"x" * 4096)
            except OSError:               # the directory is gone: nothing recreates it
                return

    for k in range(2000):
        (staging / f"old_{k}.vtu").write_bytes(b"y")
    t = threading.Thread(target=writer)
    t.start()
    try:
        _remove_tree(staging)
        gone = not staging.exists()
    finally:
        stop.set()
        t.join()
    assert gone
