"""The moving-particles example (cases/examples/moving_particles.py) runs under ``mpirun -n 2`` as a
user runs it: its ``.pvd`` lists the steps written, each a complete run directory whose
solution ParaView reads, on particles that moved, with the error of a converging solve."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, subprocess_env

MPIRUN = shutil.which("mpirun")
EXAMPLE = os.path.join(ROOT, "cases", "examples", "moving_particles.py")


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_the_example_writes_a_time_series_of_moving_particles(tmp_path):
    from sphpoisson.output import read_pvd, read_pvtu
    out = tmp_path / "moving"
    proc = subprocess.run([MPIRUN, "-n", "2", sys.executable, EXAMPLE, "--n", "24", "--steps", "4", "--every", "2",
                           "--move", "0.2", "--out", str(out)], env=subprocess_env(), capture_output=True, text=True,
                          timeout=240)
    assert proc.returncode == 0, proc.stderr
    series = read_pvd(out / "moving_particles.pvd")
    assert [os.path.dirname(f) for _, f in series] == [os.path.join("steps", f"step_{k:04d}") for k in (0, 2, 4)]
    times = [t for t, _ in series]
    assert times[0] == 0.0 and np.all(np.diff(times) > 0)
    positions = []
    for t, name in series:
        points, data = read_pvtu(out / name)
        with open(out / os.path.dirname(name) / "summary.json") as f:
            summary = json.load(f)
        assert summary["ksp"]["converged"] and summary["error"]["l2"] < 0.02, summary["error"]
        assert sorted(set(data["rank"])) == [0, 1]
        positions.append(points[np.argsort(data["global_id"])])
        assert summary["repeated"]["update"] == int(round(t / times[1] * 2)) if t else summary["repeated"]["update"] == 0
    # VTK's reader (ParaView's) sees one time series of the same steps.
    import pyvista
    reader = pyvista.get_reader(str(out / "moving_particles.pvd"))
    assert np.allclose(reader.time_values, times)
    reader.set_active_time_value(times[-1])
    assert reader.read()[0].n_points == len(positions[-1])
    moved = np.abs(positions[-1] - positions[0]).max()
    assert 0 < moved <= 4 * 0.2 / 24 * (1 + 1e-9)         # no particle moves more than --move dx a step
    assert "resident memory per rank" in proc.stdout
