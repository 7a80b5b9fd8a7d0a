"""The Python API under ``mpirun`` exactly as a user's script runs it: no ``comm`` argument, each
rank its slice of the arrays.  Bad arguments on one rank raise the same ``CaseError`` on every
rank, quickly (never a hang); arguments that must agree across ranks are compared; the API
solves are isolated from the options a script put into PETSc's database."""

import json
import os
import shutil
import subprocess
import sys

import pytest

from conftest import subprocess_env

MPIRUN = shutil.which("mpirun")

SCRIPT = r'''
import json, sys, time
import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
import sphpoisson
from sphpoisson.errors import CaseError

comm = MPI.COMM_WORLD
rank, size = comm.Get_rank(), comm.Get_size()
n = 30
dx = 1.0 / n
c = (np.arange(-3, n + 3) + 0.5) * dx
X, Y = np.meshgrid(c, c, indexing="ij")
P = np.c_[X.ravel(), Y.ravel()]
K = ((P < 0) | (P > 1)).any(axis=1).astype(int)
mine = np.array_split(np.arange(len(P)), size)[rank]
P, K = P[mine], K[mine]
u = np.sin(np.pi * P[:, 0]) * np.sin(np.pi * P[:, 1])
V = np.full(len(P), dx * dx)
f = -2 * np.pi ** 2 * u
out = {}

# A script's own PETSc options of our prefix: they must not reach the API's solves.
PETSc.Options().setValue("sph_ksp_type", "preonly")
PETSc.Options().setValue("sph_pc_type", "none")
r = sphpoisson.solve(P, V, f, kind=K, value=u, exact=u)
out["plain"] = [r.summary["ksp"]["converged"], r.summary["ksp"]["ksp_type"], r.summary["error"]["l2"]]
with sphpoisson.Solver(P, V, kind=K) as s:
    out["solver"] = s.solve(f, value=u, exact=u).summary["error"]["l2"]
out["options_kept"] = PETSc.Options().getString("sph_ksp_type", "")
PETSc.Options().delValue("sph_ksp_type")
PETSc.Options().delValue("sph_pc_type")

last = rank == size - 1
bad = {
    "short volume": lambda: sphpoisson.solve(P, V[:-1] if last else V, f, kind=K, value=u),
    "transposed points": lambda: sphpoisson.solve(P.T.copy() if last else P, V, f, kind=K, value=u),
    "another dimension": lambda: sphpoisson.solve(np.c_[P, np.zeros(len(P))] if last else P, V, f, kind=K, value=u),
    "scalar volume": lambda: sphpoisson.solve(P, dx * dx if last else V, f, kind=K, value=u),
    "structured points": lambda: sphpoisson.solve(np.zeros(len(P), dtype=[("x", float), ("y", float)]) if last
                                                  else P, V, f, kind=K, value=u),
    "options differ": lambda: sphpoisson.solve(P, V, f, kind=K, value=u, options={"sph.h_over_dx": 1.3 + 0.1 * rank}),
    "source kinds differ": lambda: sphpoisson.solve(P, V, "0" if last else f, kind=K, value=u),
    "bad petsc option": lambda: sphpoisson.solve(P, V, f, kind=K, value=u,
                                                 options={"solver.petsc": {"ksp_gmres_restart": "abc"}}),
    "solver short volume": lambda: sphpoisson.Solver(P, V[:-1] if last else V, kind=K),
}
for name, call in bad.items():
    t = time.perf_counter()
    try:
        call()
        result = "no error"
    except CaseError as exc:
        result = "CaseError: " + str(exc)
    except Exception as exc:
        result = f"{type(exc).__name__}: {exc}"
    out[name] = [result, time.perf_counter() - t]
everyone = comm.gather(out, root=0)
if rank == 0:
    print(json.dumps(everyone))
'''


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not found")
def test_the_api_under_mpirun_as_a_users_script_runs_it(tmp_path):
    script = tmp_path / "script.py"
    script.write_text(SCRIPT)
    proc = subprocess.run([MPIRUN, "-n", "2", sys.executable, "-m", "mpi4py", str(script)], env=subprocess_env(),
                          capture_output=True, text=True, timeout=300, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ranks = json.loads(proc.stdout.strip().splitlines()[-1])
    assert len(ranks) == 2
    for out in ranks:
        converged, ksp_type, l2 = out["plain"]
        assert converged and ksp_type != "preonly" and l2 < 1e-2, out["plain"]
        assert out["solver"] == pytest.approx(l2, rel=1e-8)
        assert out["options_kept"] == "preonly"          # the script's own options are put back
    expected = {
        "short volume": "CaseError: volume: 647 entries for 648 points",
        "transposed points": "CaseError: points: expected an array of shape (n, dim) with dim 1, 2 or 3, got shape (2, 648)",
        "another dimension": "CaseError: points: every rank must pass the same; rank 0 passes 2 coordinates per point, "
                             "rank 1 passes 3 coordinates per point",
        "scalar volume": "CaseError: volume: expected one value per point, got a scalar",
        "structured points": "CaseError: points: expected an array of numbers, got ndarray of dtype",
        "options differ": "CaseError: options: every rank must pass the same; rank 0 passes",
        "source kinds differ": "CaseError: the arguments: every rank must pass the same; rank 0 passes arrays",
        "bad petsc option": "CaseError: solver.petsc.ksp_gmres_restart: PETSc rejects the options",
        "solver short volume": "CaseError: volume: 647 entries for 648 points",
    }
    for name, start in expected.items():
        messages = {out[name][0] for out in ranks}
        assert len(messages) == 1, (name, messages)              # the same error on every rank
        assert messages.pop().startswith(start), (name, ranks[0][name])
        assert all(out[name][1] < 10.0 for out in ranks), (name, [out[name][1] for out in ranks])
