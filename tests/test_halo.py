"""The halo at 8 ranks (an oversubscribed job of the command line): the copies each rank receives
stay within a compact block's, and ``scripts/scale_sim.py`` predicts the job rank by rank."""

import json
import math
import os
import shutil
import subprocess
import sys

import numpy as np

from conftest import subprocess_env

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CASE = os.path.join(ROOT, "cases", "poisson2d.toml")
MPIRUN = shutil.which("mpirun")
SPH = shutil.which("sphpoisson") or os.path.join(os.path.dirname(sys.executable), "sphpoisson")
RANKS = 8
SETS = ["particles.n=[64,64]", "output.vtu=false"]


def test_halo_of_eight_ranks_within_a_compact_blocks_and_as_simulated(tmp_path):
    cmd = [MPIRUN, "-n", str(RANKS), SPH, "run", CASE, "--out", str(tmp_path), "--quiet"]
    for s in SETS:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120, env=subprocess_env())
    assert proc.returncode == 0, proc.stderr
    with open(tmp_path / "summary.json") as fh:
        summary = json.load(fh)
    part = summary["partition"]
    halo = np.array(part["halo_per_rank"])
    assert len(halo) == RANKS and part["halo_copies"] == halo.sum()
    # A compact block of rows/R particles, s on a side, receives (s + 2L)^d - s^d copies, L the
    # support in lattice layers (docs/scaling.md); the Morton segments' boxes stay close to it.
    case = summary["case"]
    from sphpoisson import kernels
    L = math.floor(kernels.get(case["sph"]["kernel"], 2).support * case["sph"]["h_over_dx"] * (1 + 1e-9))
    s = (sum(part["unknowns_per_rank"]) / RANKS) ** 0.5
    ideal = (s + 2 * L) ** 2 - s ** 2
    assert halo.sum() <= 1.5 * RANKS * ideal and halo.max() <= 2.0 * ideal, (halo, ideal)
    assert sum(part["owned_per_rank"]) == summary["n_particles"] + summary["n_boundary_particles"]
    # The simulation runs the same rules on one process: the same owners and halo, rank by rank.
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    import scale_sim
    from sphpoisson.case import load_case
    sim = scale_sim.simulate(load_case(CASE, SETS), RANKS, per_rank=True)
    for key in ("unknowns_per_rank", "owned_per_rank", "halo_per_rank", "layer_per_rank"):
        assert sim[key] == part[key], key
