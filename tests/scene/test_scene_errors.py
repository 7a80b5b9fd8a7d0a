"""Bad scene files: one clear message naming the file and the array, on every rank.

In process (the API, marked ``mpi``: the message is the same on every rank count), then through
``mpirun -n 2 sphpoisson run``: exit status 2, the message printed once, no traceback, nothing
written.
"""

import concurrent.futures
import importlib.util
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, subprocess_env

spec = importlib.util.spec_from_file_location("scene_disk", os.path.join(ROOT, "cases", "scene_disk.py"))
sd = importlib.util.module_from_spec(spec)
spec.loader.exec_module(sd)


def _scene():
    points, arrays = sd.disk_scene(8)
    return points, dict(arrays)


def _nan_position(p, a):
    p[7, 1] = np.nan


def _z_not_zero(p, a):
    return np.pad(p, ((0, 0), (0, 1)), constant_values=0.25), a


def _coincident(p, a):
    p[9] = p[5]


def _kind_3(p, a):
    a["kind"][3] = 3


def _negative_volume(p, a):
    a["volume"][2] = -1.0


def _nan_source(p, a):
    a["f"][4] = np.nan


def _short_volume(p, a):
    a["volume"] = a["volume"][:-5]


def _no_value(p, a):
    del a["value"]


def _neumann_without_normal(p, a):
    a["kind"][-1] = 2
    a["flux"] = np.zeros(len(p))


#: id -> (change of the arrays, case changes, the message after "particles.file <path>: ")
DEFECTS = {
    "nan-position": (_nan_position, {}, "points: not a finite position at 1 particle(s), e.g. row 7"),
    "wrong-dimension-z": (_z_not_zero, {}, "points: wrong dimension: domain.dim = 2 but coordinate z is not 0 at "
                                           f"{len(sd.disk_scene(8)[0])} particle(s), e.g. row 0"),
    "wrong-dimension-dim3": (None, {"domain": {"dim": 3}}, "points: 2 coordinate(s) per particle, domain.dim = 3 "
                                                          "needs 3"),
    "coincident": (_coincident, {}, "points: coincident particles (the same position) at 2 particle(s), e.g. rows "
                                    "5 and 9"),
    "kind-3": (_kind_3, {}, "array 'kind' (particles.kind): a kind outside 0, 1, 2 (0 unknown, 1 Dirichlet, 2 "
                            "Neumann) at 1 particle(s), e.g. row 3 (kind 3)"),
    "negative-volume": (_negative_volume, {}, "array 'volume' (particles.volume): not a positive finite volume at 1 "
                                              "particle(s), e.g. row 2"),
    "short-array": (_short_volume, {}, f"array 'volume': {len(sd.disk_scene(8)[0]) - 5} entries for "
                                       f"{len(sd.disk_scene(8)[0])} points"),
    "nan-source": (_nan_source, {}, "array 'f' (problem.source): not a finite number at 1 particle(s), e.g. row 4"),
    "missing-value": (_no_value, {"problem": {"exact": None}}, "no array 'value' (particles.value: the Dirichlet "
                                                               "value of kind 1 particles) and no problem.exact to "
                                                               "take it from"),
    "missing-field": (None, {"problem": {"source": {"field": "g"}}}, "no array 'g' (problem.source = {field = "
                                                                     "'g'})"),
    "missing-normal": (_neumann_without_normal, {}, "no array 'normal' (particles.normal: the outward normal at "
                                                    "kind 2 particles)"),
}


def _write_bad(directory, defect, fmt="npz"):
    points, arrays = _scene()
    change = DEFECTS[defect][0]
    if change is not None:
        out = change(points, arrays)
        if out is not None:
            points, arrays = out
    path = os.path.join(str(directory), f"scene.{fmt}")
    if fmt == "npz":
        np.savez(path, points=points, **arrays)
    else:
        sd.write(path, points, arrays)
    return path


def _raw_case(path, defect):
    raw = {"domain": {"dim": 2}, "particles": {"file": path}, "boundary": {"method": "given"},
           "problem": {"source": {"field": "f"}, "exact": sd.EXACT}}
    for table, values in DEFECTS[defect][1].items():
        raw[table] = {**raw.get(table, {}), **values}
        raw[table] = {k: v for k, v in raw[table].items() if v is not None}
    return raw


@pytest.mark.mpi
@pytest.mark.parametrize("defect", sorted(DEFECTS))
def test_bad_scene_files_are_refused_naming_the_file_and_the_array(comm, mpi_tmp_path, defect):
    import sphpoisson
    from sphpoisson.errors import CaseError
    path = _write_bad(mpi_tmp_path, defect) if comm.rank == 0 else None
    path = comm.bcast(path)
    with pytest.raises(CaseError) as info:
        sphpoisson.run(_raw_case(path, defect), comm=comm)
    assert str(info.value) == f"particles.file {path}: {DEFECTS[defect][2]}"


@pytest.mark.mpi
def test_a_missing_scene_file_and_an_unreadable_one(comm, mpi_tmp_path):
    import sphpoisson
    from sphpoisson.errors import CaseError
    missing = str(mpi_tmp_path / "nowhere.vtu")
    with pytest.raises(CaseError, match=f"^particles.file {missing}: no such file$"):
        sphpoisson.run(_raw_case(missing, "nan-position"), comm=comm)
    broken = mpi_tmp_path / "broken.vtu"
    if comm.rank == 0:
        broken.write_text("this is no VTU file\n")
    comm.Barrier()
    with pytest.raises(CaseError, match=f"^particles.file {broken}: cannot be read: "):
        sphpoisson.run(_raw_case(str(broken), "nan-position"), comm=comm)


def test_scene_keys_are_checked_with_the_case():
    from sphpoisson.case import resolve
    from sphpoisson.errors import CaseError
    base = {"particles": {"file": "s.vtu"}, "boundary": {"method": "given"}, "problem": {"source": "0"}}
    cases = [
        ({"boundary": {"method": "dummy"}}, "boundary.method: particles.file brings its own boundary particles"),
        ({"particles": {"file": "s.vtu", "n": [8, 8]}}, "particles.n: describes a built-in particle set"),
        ({"sph": {"h": 0.1, "h_over_dx": 1.5}}, "sph.h: give sph.h (absolute) or sph.h_over_dx, not both"),
        ({"particles": {}}, "boundary.method: \"given\" takes the boundary particles from a scene file"),
    ]
    for change, message in cases:
        raw = {**base, **change}
        with pytest.raises(CaseError, match="^" + message.replace("(", r"\(").replace(")", r"\)")):
            resolve(raw)
    with pytest.raises(CaseError, match=r"^problem.source: \{field = 'f'\} names an array of a scene file"):
        resolve({"problem": {"source": {"field": "f"}, "exact": "0"}})
    with pytest.raises(CaseError, match="^problem.exact: is required: boundary part 'xmin'"):
        resolve({"problem": {"source": "0"}})
    # a resolved scene case (as summary.json holds it, every key present) resolves again
    from sphpoisson.case import load_case
    case = load_case(os.path.join(ROOT, "cases", "scene_disk.toml"))
    assert case["particles"]["file"] == os.path.join(ROOT, "cases", "scene_disk.vtu")
    assert resolve(dict(case), name=case["name"]) == case


MPIRUN = shutil.which("mpirun")
CLI_DEFECTS = ["nan-position", "wrong-dimension-z", "coincident", "kind-3", "missing-value", "missing-field"]


def _toml(raw):
    import json
    lines = []
    for table, values in raw.items():
        lines.append(f"[{table}]")
        for k, v in values.items():
            if isinstance(v, dict):
                v = "{ " + ", ".join(f"{kk} = {json.dumps(vv)}" for kk, vv in v.items()) + " }"
            else:
                v = json.dumps(v)
            lines.append(f"{k} = {v}")
    return "\n".join(lines) + "\n"


def _cli(tmp, defect, fmt):
    path = _write_bad(tmp, defect, fmt)
    raw = _raw_case(os.path.basename(path), defect)          # relative to the case file
    (tmp / "case.toml").write_text(_toml(raw))
    before = sorted(os.listdir(tmp))
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    proc = subprocess.run([MPIRUN, "-n", "2", exe, "run", "case.toml", "--out", str(tmp / "out")], cwd=tmp,
                          env=subprocess_env(), stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=120)
    return proc, path, before, sorted(os.listdir(tmp))


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_bad_scene_files_exit_2_on_two_ranks_with_one_message_and_nothing_written(tmp_path):
    dirs = {d: tmp_path / d for d in CLI_DEFECTS}
    for d in dirs.values():
        d.mkdir()
    with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
        # .vtu for some (rank 0 reads, scatters) and .npz for the others (every rank reads its slice)
        futures = {d: pool.submit(_cli, dirs[d], d, "vtu" if k % 2 else "npz") for k, d in enumerate(CLI_DEFECTS)}
        results = {d: f.result() for d, f in futures.items()}
    for defect, (proc, path, before, after) in results.items():
        info = f"{defect}: exit {proc.returncode}\n{proc.stdout}\n{proc.stderr}"
        assert proc.returncode == 2, info
        assert "Traceback" not in proc.stdout + proc.stderr, info
        message = f"sphpoisson: error: particles.file {path}: "
        assert proc.stderr.count(message) == 1, info
        expected = DEFECTS[defect][2]
        if defect == "wrong-dimension-z":        # the row count, as the file gives it
            expected = expected.split(" at ")[0]
        assert expected in proc.stderr, info
        assert after == before, info
