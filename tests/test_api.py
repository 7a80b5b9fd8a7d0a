"""The Python API gives the command line's answer: ``mpirun -n 2 sphpoisson run`` of the shipped
scene case against :func:`sphpoisson.run` of the same case file and :func:`sphpoisson.solve` of
its arrays, in this (serial) process."""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, subprocess_env

CASE = os.path.join(ROOT, "cases", "scene_disk.toml")
SCENE = os.path.join(ROOT, "cases", "scene_disk.vtu")
MPIRUN = shutil.which("mpirun")


def test_the_shipped_scene_is_the_one_its_script_writes(tmp_path):
    import meshio
    out = tmp_path / "scene.vtu"
    subprocess.run([sys.executable, os.path.join(ROOT, "cases", "scene_disk.py"), "--out", str(out)], check=True,
                   capture_output=True, env=subprocess_env())
    shipped, fresh = meshio.read(SCENE), meshio.read(out)
    assert np.array_equal(shipped.points, fresh.points)
    for name in ("volume", "kind", "value", "f"):
        assert np.array_equal(shipped.point_data[name], fresh.point_data[name]), name


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_api_run_and_solve_give_the_cli_answer(tmp_path):
    import json
    import meshio
    import sphpoisson
    from sphpoisson.output import read_pvtu
    tight = "solver.rtol=1e-12"
    exe = os.path.join(os.path.dirname(sys.executable), "sphpoisson")
    subprocess.run([MPIRUN, "-n", "2", exe, "run", CASE, "--set", tight, "--out", str(tmp_path / "cli"), "--quiet"],
                   check=True, env=subprocess_env(), capture_output=True, timeout=120)
    with open(tmp_path / "cli" / "summary.json") as f:
        cli = json.load(f)
    points, data = read_pvtu(tmp_path / "cli" / "solution.pvtu")
    u_cli = np.empty(len(points))
    u_cli[data["global_id"]] = data["u"]                   # by row of the scene file
    assert cli["ranks"] == 2

    def by_row(result):
        u = np.empty(len(points))
        u[result["global_id"]] = result["u"]
        return u

    r = sphpoisson.run(CASE, overrides=[tight])
    assert r.summary["ranks"] == 1 and r.summary["files"] == [] and r.summary["output_dir"] is None
    assert np.max(np.abs(by_row(r) - u_cli)) < 1e-10 * np.max(np.abs(u_cli))
    assert r.summary["error"]["l2"] == pytest.approx(cli["error"]["l2"], rel=1e-8)
    assert r.summary["n_particles"] == cli["n_particles"] and r.summary["nnz"] == cli["nnz"]

    scene = meshio.read(SCENE)
    a = scene.point_data
    s = sphpoisson.solve(scene.points[:, :2], a["volume"], a["f"], kind=a["kind"], value=a["value"],
                         exact="sin(pi*x)*sin(pi*y)",
                         options={"sph.h_over_dx": 1.5, "sph.laplacian": "fatehi_manzari", "solver.rtol": 1e-12})
    assert np.max(np.abs(by_row(s) - u_cli)) < 1e-10 * np.max(np.abs(u_cli))
    assert s.summary["error"]["l2"] == pytest.approx(cli["error"]["l2"], rel=1e-8)
