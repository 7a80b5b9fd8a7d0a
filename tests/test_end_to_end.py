"""The command line end to end: 1 and 2 ranks agree, files round-trip, PETSc options pass through."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import subprocess_env
from sphpoisson.output import read_pvd, read_pvtu

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASE = os.path.join(ROOT, "cases", "poisson2d.toml")
MPIRUN = shutil.which("mpirun")
SPH = shutil.which("sphpoisson") or os.path.join(os.path.dirname(sys.executable), "sphpoisson")
ARRAYS = {"u", "u_exact", "error", "rank", "kind", "global_id", "volume", "neighbours"}


def run(ranks, out, *args):
    cmd = [MPIRUN, "-n", str(ranks), SPH, "run", CASE, "--out", str(out), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    with open(os.path.join(out, "summary.json")) as fh:
        return json.load(fh), proc


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    args = ["--set", "particles.n=[40,36]", "--set", 'particles.distribution="perturbed"',
            "--set", "particles.eta=0.3215", "--set", "solver.rtol=1e-12"]
    return {r: (tmp / f"r{r}", run(r, tmp / f"r{r}", *args)[0]) for r in (1, 2)}


def by_id(out):
    pts, arr = read_pvtu(os.path.join(out, "solution.pvtu"))
    order = np.argsort(arr["global_id"])
    return pts[order], {k: v[order] for k, v in arr.items()}


def test_one_and_two_ranks_agree_by_global_id(pair):
    (d1, s1), (d2, s2) = pair[1], pair[2]
    p1, a1 = by_id(d1)
    p2, a2 = by_id(d2)
    assert np.array_equal(a1["global_id"], a2["global_id"])
    np.testing.assert_array_equal(p1, p2)                  # same particles, bit for bit
    assert np.max(np.abs(a1["u"] - a2["u"])) <= 1e-8 * np.max(np.abs(a1["u"]))
    assert abs(s1["error"]["l2"] - s2["error"]["l2"]) <= 1e-8 * s1["error"]["l2"]
    assert s1["ranks"] == 1 and s2["ranks"] == 2
    assert set(np.unique(a2["rank"])) == {0, 1}


def test_files_round_trip_and_match_the_summary(pair):
    out, s = pair[2]
    assert read_pvd(os.path.join(out, "solution.pvd"))[0][1] == "solution.pvtu"
    pts, a = read_pvtu(os.path.join(out, "solution.pvtu"))
    assert ARRAYS <= set(a)
    interior = a["kind"] == 0
    assert interior.sum() == s["n_particles"] == 40 * 36
    assert (~interior).sum() == s["n_boundary_particles"] > 0
    e = a["u"][interior] - a["u_exact"][interior]
    v = a["volume"][interior]
    l2 = np.sqrt(np.sum(v * e**2) / np.sum(v * a["u_exact"][interior] ** 2))
    assert abs(l2 - s["error"]["l2"]) <= 1e-12 * l2
    np.testing.assert_allclose(a["error"], a["u"] - a["u_exact"], rtol=0, atol=0)
    for key in ("n_particles", "ranks", "nnz", "timings", "case", "versions", "memory"):
        assert key in s
    assert s["ksp"]["converged"] and s["ksp"]["reason"] > 0
    assert s["timings"]["total"] >= sum(v for k, v in s["timings"].items() if k != "total") * 0.999
    assert not [f for f in os.listdir(os.path.dirname(out)) if ".partial-" in f]


def test_petsc_options_pass_through_and_override_the_case(tmp_path):
    s, proc = run(1, tmp_path / "a", "--set", "particles.n=[16,16]", "--set", 'solver.petsc={ksp_type="bcgs"}',
                  "-sph_ksp_type", "gmres", "-sph_ksp_converged_reason")
    assert s["ksp"]["ksp_type"] == "gmres"                 # command line beats [solver.petsc]
    assert "Linear sph_ solve converged" in proc.stdout
    s, _ = run(2, tmp_path / "b", "--set", "particles.n=[16,16]", "--set", 'solver.petsc={ksp_type="bcgs"}',
               "-sph_pc_type", "gamg")
    assert s["ksp"]["ksp_type"] == "bcgs" and s["ksp"]["pc_type"] == "gamg" and s["ksp"]["converged"]


def test_finite_difference_reference_from_the_command_line(tmp_path):
    s, _ = run(2, tmp_path / "fd", "--set", 'method="fd"', "--set", "particles.n=[64,64]")
    assert s["method"] == "fd" and s["n_particles"] == 64 * 64 and s["nnz"] == 5 * 64 * 64 - 4 * 64
    assert s["error"]["l2"] < 1e-3
    pts, a = read_pvtu(os.path.join(tmp_path / "fd", "solution.pvtu"))
    assert len(pts) == 64 * 64


def test_info_lists_what_is_available():
    proc = subprocess.run([SPH, "info"], capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    from sphpoisson import kernels, operators
    for word in ("mcg", "mea", "second_derivative", "dummy", "none", "PETSc", "hypre",
                 *kernels.names(), *operators.names()):
        assert word in proc.stdout, word
    # The new quartic's published defect is shown, not hidden.
    line = next(ln for ln in proc.stdout.splitlines() if ln.strip().startswith("new_quartic"))
    assert "Known defects: negative" in line


def test_operators_task_from_the_command_line_on_one_and_two_ranks(tmp_path):
    case = os.path.join(ROOT, "cases", "operators_sin6x.toml")
    sets = ["--set", "particles.n=[30,24]", "--set", 'particles.distribution="perturbed"',
            "--set", "particles.eta=0.4999"]
    out = {}
    for ranks in (1, 2):
        d = tmp_path / f"r{ranks}"
        proc = subprocess.run([MPIRUN, "-n", str(ranks), SPH, "run", case, "--out", str(d), *sets],
                              capture_output=True, text=True, timeout=120, env=subprocess_env())
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.count("grad_renormalized") == 1          # rank 0 prints, once
        with open(d / "summary.json") as fh:
            out[ranks] = (json.load(fh), by_id(d))
    (s1, (p1, a1)), (s2, (p2, a2)) = out[1], out[2]
    from sphpoisson import operators
    assert set(s1["operators"]) == set(operators.names())
    for name, e in s1["operators"].items():
        assert abs(e["l2"] - s2["operators"][name]["l2"]) <= 1e-12 * max(1.0, e["l2"]), name
        assert {name, f"{name}_error"} <= set(a2)
        np.testing.assert_allclose(a1[name], a2[name], rtol=1e-11, atol=1e-11)
    for c in ("C_0^0", "C_1^0", "C_0^1", "C_1^1"):
        np.testing.assert_allclose(a1[c], a2[c], rtol=1e-11, atol=1e-13)
        assert abs(s1["consistency"][c]["rms"] - s2["consistency"][c]["rms"]) <= 1e-12
    np.testing.assert_array_equal(p1, p2)
    # The summary's figures are those of the arrays written (interior particles only).
    m = a2["kind"] == 0
    err = a2["gminus_error"][m]
    exact = a2["gminus"][m] - err
    l2 = np.sqrt(np.sum(err**2) / np.sum(exact**2))
    assert abs(l2 / s2["operators"]["gminus"]["l2"] - 1.0) < 1e-10


def test_non_finite_data_on_one_rank_stops_every_rank(tmp_path):
    # log(y - 0.5) is NaN only on the lower half, which one rank owns: all ranks must stop cleanly.
    cmd = [MPIRUN, "-n", "2", SPH, "run", CASE, "--out", str(tmp_path / "o"), "--set", "particles.n=[16,16]",
           "--set", 'problem.source="log(y - 0.5)"']
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env=subprocess_env())
    assert proc.returncode == 2
    assert proc.stderr.count("problem.source: not a finite number at") == 1
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "o").exists()
