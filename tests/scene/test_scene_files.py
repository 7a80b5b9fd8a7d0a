"""Scene files from outside: files replaced while they are read, malformed arrays, CSV dialects.

In process (marked ``mpi``: the message is the same on every rank count), and a trial through
``mpirun -n 2 sphpoisson run`` that replaces the file while the runs read it: every run solves
one version of the file or stops with one message, exit status 2.
"""

import importlib.util
import os
import random
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from conftest import ROOT, subprocess_env
from mpi4py import MPI
from sph_helpers import collective_assert

spec = importlib.util.spec_from_file_location("scene_disk", os.path.join(ROOT, "cases", "scene_disk.py"))
sd = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sd)

CHANGED = "the file changed while it was read"


def _case(path, dim=2):
    return {"domain": {"dim": dim}, "particles": {"file": str(path)}, "boundary": {"method": "given"},
            "problem": {"source": {"field": "f"}, "exact": sd.EXACT}}


def _versions(n=8):
    """Two versions of one scene whose solutions differ: the source and the values doubled."""
    points, arrays = sd.disk_scene(n)
    twice = {k: (2.0 * v if k in ("f", "value") else v) for k, v in arrays.items()}
    return points, dict(arrays), twice


def _on_rank0(comm, write):
    """``write()`` on rank 0 once every rank is done with what was there before.  Collective."""
    comm.Barrier()
    if comm.rank == 0:
        write()
    comm.Barrier()


@pytest.mark.mpi
def test_a_file_replaced_between_the_reads_of_the_ranks_is_refused(comm, mpi_tmp_path, monkeypatch):
    """Rank 0 reads the first array of the old file, then the file is replaced (an atomic rename),
    then the other ranks (and rank 0's other arrays) read: never one solution of two files."""
    import sphpoisson
    from sphpoisson.errors import CaseError
    from sphpoisson.scene import formats
    points, a, b = _versions()
    path, new = str(mpi_tmp_path / "scene.npz"), str(mpi_tmp_path / "new.npz")
    marker = mpi_tmp_path / "replaced"
    _on_rank0(comm, lambda: (np.savez(path, points=points, **a), np.savez(new, points=points, **b)))
    member = formats._npz_member

    def replacing(*args, **kw):
        if comm.rank == 0:
            out = member(*args, **kw)
            if not marker.exists():
                os.replace(new, path)
                marker.write_text("")
            return out
        while not marker.exists():           # the other ranks read after the replacement
            time.sleep(0.001)
        return member(*args, **kw)
    monkeypatch.setattr(formats, "_npz_member", replacing)
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_case(path), comm=comm)
    assert str(info.value).startswith(f"particles.file {path}: {CHANGED} ")


@pytest.mark.mpi
def test_the_summary_names_the_version_of_the_file_solved(comm, mpi_tmp_path):
    import hashlib
    import sphpoisson
    points, a, b = _versions()
    path = str(mpi_tmp_path / "scene.npz")
    seen = []
    for arrays in (a, b):
        _on_rank0(comm, lambda: np.savez(path, points=points, **arrays))
        scene = sphpoisson.run(_case(path), comm=comm).summary["scene"]
        with open(path, "rb") as fh:
            digest = hashlib.blake2b(fh.read(), digest_size=32).hexdigest()
        st = os.stat(path)
        expected = {"file": path, "size": st.st_size, "mtime_ns": st.st_mtime_ns, "blake2b": digest}
        collective_assert(comm, comm.allreduce(scene == expected, op=MPI.LAND), (scene, expected))
        seen.append(digest)
    collective_assert(comm, seen[0] != seen[1])


def _structured_volume(p, a):
    a["volume"] = np.zeros(len(p), dtype=[("v", "f8"), ("w", "f8")])


def _structured_points(p, a):
    return np.zeros(len(p), dtype=[("x", "f8"), ("y", "f8")]), a


def _zero_d_points(p, a):
    return np.float64(0.5), a


def _zero_d_kind(p, a):
    a["kind"] = np.int64(0)


def _four_columns(p, a):
    return np.pad(p, ((0, 0), (0, 2))), a


def _no_rows(p, a):
    return np.zeros((0, 2)), {k: v[:0] for k, v in a.items()}


#: id -> (change of the arrays, domain.dim, the message after "particles.file <path>: ")
MALFORMED = {
    "structured-volume": (_structured_volume, 2, "array 'volume': not an array of numbers (dtype [('v', '<f8'), "
                                                 "('w', '<f8')])"),
    "structured-points": (_structured_points, 2, "points: not an array of numbers (dtype [('x', '<f8'), "
                                                 "('y', '<f8')])"),
    "0-d-points": (_zero_d_points, 2, "points: an array of shape (), expected (n, dim)"),
    "0-d-kind": (_zero_d_kind, 2, "array 'kind': an array of shape (), expected (n,) or (n, k)"),
    "4-columns-3d": (_four_columns, 3, "points: 4 coordinates per particle, expected (n, dim) with 1, 2 or 3 "
                                       "coordinates per particle"),
    "no-rows": (_no_rows, 2, "points: no particles (the file has 0 points)"),
}


@pytest.mark.mpi
@pytest.mark.parametrize("defect", sorted(MALFORMED))
def test_malformed_npz_arrays_are_refused_naming_the_file_and_the_array(comm, mpi_tmp_path, defect):
    import sphpoisson
    from sphpoisson.errors import CaseError
    change, dim, message = MALFORMED[defect]
    points, arrays = sd.disk_scene(8)
    arrays = dict(arrays)
    out = change(points, arrays)
    if out is not None:
        points, arrays = out
    path = str(mpi_tmp_path / "scene.npz")
    _on_rank0(comm, lambda: np.savez(path, points=points, **arrays))
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_case(path, dim), comm=comm)
    assert str(info.value) == f"particles.file {path}: {message}"


def _csv_lines(text):
    return text.split("\n", 1)


CSV_DIALECTS = {
    "byte-order-mark": lambda t: "\ufeff" + t,
    "quoted-header": lambda t: ",".join(f'"{c}"' for c in _csv_lines(t)[0].split(",")) + "\n" + _csv_lines(t)[1],
    "comment-lines": lambda t: "# written by another code\n#\n" + _csv_lines(t)[0] + "\n# rows\n" + _csv_lines(t)[1],
}


@pytest.mark.mpi
def test_csv_with_a_byte_order_mark_quoted_names_or_comments_is_the_plain_file(comm, mpi_tmp_path):
    import sphpoisson
    from sphpoisson.errors import CaseError
    points, arrays = sd.disk_scene(8)
    plain = str(mpi_tmp_path / "plain.csv")
    _on_rank0(comm, lambda: sd.write(plain, points, dict(arrays)))
    with open(plain, encoding="utf-8") as fh:
        text = fh.read()
    reference = sphpoisson.run(_case(plain), comm=comm)
    for name, change in CSV_DIALECTS.items():
        path = str(mpi_tmp_path / f"{name}.csv")
        _on_rank0(comm, lambda: open(path, "w", encoding="utf-8").write(change(text)))
        result = sphpoisson.run(_case(path), comm=comm)
        same = comm.allreduce(bool(np.array_equal(result["u"], reference["u"])), op=MPI.LAND)
        collective_assert(comm, same, name)
    duplicate = str(mpi_tmp_path / "duplicate.csv")
    header, rest = _csv_lines(text)
    _on_rank0(comm, lambda: open(duplicate, "w", encoding="utf-8").write(header.replace("volume", "f") + "\n" + rest))
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_case(duplicate), comm=comm)
    assert str(info.value) == f"particles.file {duplicate}: the header names the column 'f' twice"


@pytest.mark.mpi
def test_a_directory_is_not_a_scene_file(comm, mpi_tmp_path):
    import sphpoisson
    from sphpoisson.errors import CaseError
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_case(mpi_tmp_path), comm=comm)
    assert str(info.value) == f"particles.file {mpi_tmp_path}: is a directory, not a file"


MPIRUN = shutil.which("mpirun")
# Runs per replacement mode; the suite's 2 each keep it cheap, SPHPOISSON_TRIAL_RUNS=10 is the
# 20-run trial.
TRIAL_RUNS = int(os.environ.get("SPHPOISSON_TRIAL_RUNS", "2"))


def _solution(directory):
    """``u`` of a run's output by file row (global id)."""
    from sphpoisson.output import read_pvtu
    _, data = read_pvtu(os.path.join(directory, "solution.pvtu"))
    u = np.empty(len(data["u"]))
    u[data["global_id"]] = data["u"]
    return u


def _run(tmp, out):
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    return subprocess.run([MPIRUN, "-n", "2", exe, "run", "case.toml", "--out", str(out), "--quiet"], cwd=tmp,
                          env=subprocess_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=120)


def _replace_while(stop, path, versions, atomic, seed):
    """Put the versions in place in turn every 0-30 ms until ``stop`` is set: an atomic rename,
    or a copy over the file (truncated, then written)."""
    rng = random.Random(seed)
    k = 0
    while not stop.is_set():
        k += 1
        source = versions[k % 2]
        if atomic:
            shutil.copyfile(source, path + ".tmp")
            os.replace(path + ".tmp", path)
        else:
            shutil.copyfile(source, path)
        time.sleep(rng.uniform(0.0, 0.03))


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_a_file_replaced_while_runs_read_it_is_solved_whole_or_refused(tmp_path):
    points, a, b = _versions(12)
    versions = [str(tmp_path / "a.npz"), str(tmp_path / "b.npz")]
    np.savez(versions[0], points=points, **a)
    np.savez(versions[1], points=points, **b)
    path = str(tmp_path / "scene.npz")
    (tmp_path / "case.toml").write_text('[particles]\nfile = "scene.npz"\n[boundary]\nmethod = "given"\n'
                                        f'[problem]\nsource = {{ field = "f" }}\nexact = "{sd.EXACT}"\n')
    solutions = []
    for k, version in enumerate(versions):
        shutil.copyfile(version, path)
        proc = _run(tmp_path, tmp_path / f"reference{k}")
        assert proc.returncode == 0, proc.stderr
        solutions.append(_solution(tmp_path / f"reference{k}"))
    assert np.max(np.abs(solutions[0] - solutions[1])) > 1e-3
    outcomes = {}
    for atomic in (True, False):
        for k in range(TRIAL_RUNS):
            stop = threading.Event()
            writer = threading.Thread(target=_replace_while, args=(stop, path, versions, atomic, k))
            writer.start()
            try:
                out = tmp_path / f"out-{atomic}-{k}"
                proc = _run(tmp_path, out)
            finally:
                stop.set()
                writer.join()
            info = f"atomic={atomic} run {k}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
            assert "Traceback" not in proc.stdout + proc.stderr, info
            if proc.returncode == 0:
                u = _solution(out)
                which = [np.max(np.abs(u - s)) <= 1e-10 * np.max(np.abs(s)) for s in solutions]
                assert any(which), "a solution of neither version: " + info
                outcome = f"version {which.index(True)}"
            else:
                assert proc.returncode == 2, info
                assert proc.stderr.count(f"sphpoisson: error: particles.file {path}: ") == 1, info
                outcome = "changed" if CHANGED in proc.stderr else "cannot be read"
            key = ("atomic" if atomic else "copy", outcome)
            outcomes[key] = outcomes.get(key, 0) + 1
    print("replaced-file trial:", outcomes)


@pytest.mark.mpi
def test_a_ghost1_output_is_a_scene_once_its_dirichlet_walls_are_kind_1(comm, mpi_tmp_path):
    """A ghost1 run's output marks its wall particles kind 2 (walls), Dirichlet walls too: read
    back as it is, the message says what to change; changed so, it gives the run's solution
    (a Dirichlet wall particle carries the wall value: a kind 1 particle)."""
    import sphpoisson
    from sphpoisson.errors import CaseError
    from sphpoisson.output import read_pvtu
    exact, source = "sin(pi*x)*sin(pi*y)", "-2*pi^2*sin(pi*x)*sin(pi*y)"
    first = sphpoisson.run({"domain": {"dim": 2}, "particles": {"n": [16, 16]}, "boundary": {"method": "ghost1"},
                            "solver": {"rtol": 1e-12}, "problem": {"exact": exact, "source": source}},
                           comm=comm, out_dir=str(mpi_tmp_path / "first"))
    output = str(mpi_tmp_path / "first" / "solution.pvtu")
    again = {"domain": {"dim": 2}, "particles": {"file": output, "value": "u"}, "boundary": {"method": "given"},
             "sph": {"h_over_dx": 1.3}, "solver": {"rtol": 1e-12}, "problem": {"source": source, "exact": exact}}
    with pytest.raises(CaseError) as info:
        sphpoisson.run(again, comm=comm)
    message = str(info.value)
    assert message.startswith(f"particles.file {output}: no Dirichlet particle (kind 1, array 'kind'): ")
    assert "its 64 kind 2 particles are Neumann walls" in message
    assert "give the Dirichlet wall particles kind 1" in message
    scene = str(mpi_tmp_path / "walls_dirichlet.npz")

    def write():
        x, data = read_pvtu(output)
        kind = np.where(data["kind"] == 2, 1, data["kind"])
        np.savez(scene, points=x[:, :2], kind=kind, u=data["u"], volume=data["volume"])
    _on_rank0(comm, write)
    second = sphpoisson.run({**again, "particles": {"file": scene, "value": "u"}}, comm=comm)
    assert second.summary["n_particles"] == first.summary["n_particles"]
    assert second.summary["nnz"] == first.summary["nnz"]
    for norm in ("l2", "linf"):
        assert second.summary["error"][norm] == pytest.approx(first.summary["error"][norm], rel=1e-8)


@pytest.mark.mpi
def test_an_unknown_without_neighbours_is_refused_naming_its_row(comm, mpi_tmp_path):
    """An unknown far from every other particle would make an empty row (the solver then does
    not converge): refused before the solve, naming the file row and the position."""
    import sphpoisson
    from sphpoisson.errors import CaseError
    points, arrays = sd.disk_scene(8)
    arrays = dict(arrays)
    row = len(points)
    points = np.vstack([points, [[3.0, 2.5]]])
    for name, a in arrays.items():
        arrays[name] = np.concatenate([a, [0 if name == "kind" else (a[0] if name == "volume" else 0.0)]])
    path = str(mpi_tmp_path / "lonely.npz")
    _on_rank0(comm, lambda: np.savez(path, points=points, **arrays))
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_case(path), comm=comm)
    message = str(info.value)
    assert message.startswith(f"particles.file {path}: points: an unknown (kind 0) with no other particle within "
                              "the kernel support (radius ")
    assert message.endswith(f") at 1 particle(s), e.g. row {row} at (3, 2.5): its row would be empty; increase "
                            "sph.h or sph.h_over_dx, or remove the particle")
