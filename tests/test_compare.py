"""``sphpoisson compare``: runs side by side, ratios to the first, the difference of two fields."""

import json
import os
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, subprocess_env

MPIRUN = shutil.which("mpirun") or "mpirun"
SPH = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
POISSON = os.path.join(ROOT, "cases", "poisson2d.toml")
SET = ["--set", "particles.n=[32,32]", "--set", "particles.distribution=perturbed", "--set", "particles.eta=0.4999"]


def _sph(*args, ranks=1, cwd=None):
    cmd = ([MPIRUN, "-n", str(ranks)] if ranks > 1 else []) + [SPH, *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=subprocess_env(), cwd=cwd)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("compare")
    for name, form in (("mcg", "mcg"), ("fm", "fatehi_manzari")):
        proc = _sph("run", POISSON, "--out", str(base / name), "--quiet", *SET, "--set", f"sph.laplacian={form}",
                    ranks=2)
        assert proc.returncode == 0, proc.stderr
    proc = _sph("run", POISSON, "--out", str(base / "other"), "--quiet", "--set", "particles.n=[24,24]")
    assert proc.returncode == 0, proc.stderr
    return base


def _summary(path):
    with open(path / "summary.json") as f:
        return json.load(f)


def _row(out, label):
    line = next(x for x in out.splitlines() if x.startswith(f"| {label} "))
    return [c.strip() for c in line.strip("|").split("|")]


def test_compare_reports_case_differences_and_ratios(runs):
    proc = _sph("compare", str(runs / "mcg"), str(runs / "fm"), ranks=2)
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.count("case keys that differ:") == 1               # printed once, by rank 0
    assert _row(out, "sph.laplacian") == ["sph.laplacian", '"mcg"', '"fatehi_manzari"']
    assert not re.search(r"^\| particles\.", out, flags=re.M)       # the same set: no difference there
    mcg, fm = _summary(runs / "mcg"), _summary(runs / "fm")
    label, a, b, ratio = _row(out, "error L2")
    assert float(a) == pytest.approx(mcg["error"]["l2"], rel=1e-3)
    assert float(ratio) == pytest.approx(fm["error"]["l2"] / mcg["error"]["l2"], rel=1e-3)
    assert float(ratio) < 0.1              # the corrected form is far more accurate on this set
    label, a, b, ratio = _row(out, "time total [s]")
    assert float(ratio) == pytest.approx(fm["timings"]["total"] / mcg["timings"]["total"], rel=1e-3)
    assert _row(out, "iterations")[1:3] == [str(mcg["ksp"]["iterations"]), str(fm["ksp"]["iterations"])]


def test_field_difference_is_written_for_paraview(runs, tmp_path):
    pv = pytest.importorskip("pyvista")
    vtu = tmp_path / "du.vtu"
    proc = _sph("compare", str(runs / "mcg"), str(runs / "fm"), "--field", "u", "--vtu", str(vtu))
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {vtu}" in proc.stdout
    grid = pv.read(vtu)
    a, b = pv.read(runs / "mcg" / "solution.pvtu"), pv.read(runs / "fm" / "solution.pvtu")
    assert grid.n_points == a.n_points == b.n_points
    # Matched by global id: B - A of u is the difference of the two runs' errors.
    order_a = np.lexsort((a["global_id"], a["kind"]))
    order_b = np.lexsort((b["global_id"], b["kind"]))
    np.testing.assert_array_equal(grid["global_id"], np.asarray(a["global_id"])[order_a])
    np.testing.assert_allclose(grid["u_difference"],
                               np.asarray(b["error"])[order_b] - np.asarray(a["error"])[order_a], atol=1e-12)
    unknown = np.asarray(grid["kind"]) == 0
    vol = np.asarray(a["volume"])[order_a][unknown]
    d, ua = np.asarray(grid["u_difference"])[unknown], np.asarray(grid["u_a"])[unknown]
    l2 = np.sqrt(np.sum(vol * d * d) / np.sum(vol * ua * ua))
    printed = re.search(r"u: B - A over (\d+) unknowns \(relative\): L2 (\S+)", proc.stdout)
    assert int(printed.group(1)) == int(unknown.sum())
    assert float(printed.group(2)) == pytest.approx(l2, rel=1e-3)
    if shutil.which("pvpython"):
        script = f"from paraview.simple import *\nr = OpenDataFile({str(vtu)!r})\nr.UpdatePipeline()\n" \
                 "print(r.GetDataInformation().GetNumberOfPoints())\n"
        out = subprocess.run(["pvpython", "-c", script], capture_output=True, text=True, timeout=120)
        assert out.stdout.split()[-1] == str(grid.n_points)


@pytest.mark.parametrize("args, message", [
    (["{mcg}"], "RUN: compare needs at least two run directories"),
    (["{mcg}", "{missing}"], "holds no summary.json"),
    (["{mcg}", "{other}", "--field", "u"], "are not on the same particles"),
    (["{mcg}", "{fm}", "--field", "nothing"], "--field: no point array 'nothing'"),
    (["{mcg}", "{fm}", "{other}", "--field", "u"], "--field: compares the fields of exactly two runs"),
])
def test_compare_refuses_bad_input_with_exit_2(runs, tmp_path, args, message):
    paths = {"mcg": runs / "mcg", "fm": runs / "fm", "other": runs / "other", "missing": tmp_path}
    proc = _sph("compare", *[a.format(**paths) for a in args], cwd=tmp_path, ranks=2)
    assert proc.returncode == 2
    assert message in proc.stderr and proc.stderr.count("error:") == 1
    assert "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.vtu"))                      # nothing half-written
