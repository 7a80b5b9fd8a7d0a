"""The halo at 8 ranks (an oversubscribed job of the command line): the copies each rank receives
stay within a compact block's, the wall layer each holds is its part of the layer, not all of it,
and ``scripts/scale_sim.py`` predicts the job rank by rank."""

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
# A Neumann wall: the links need the near-wall layer (boundary/images.py gather_layer).
SETS = ["particles.n=[64,64]", "output.vtu=false", 'boundary.conditions.ymin={type="neumann"}']


def test_halo_and_layer_of_eight_ranks_within_their_share_and_as_simulated(tmp_path):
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
    # Each rank holds the layer within reach of its own particles: gathered whole, every rank
    # would hold at least the one-rank layer.
    whole = scale_sim.simulate(load_case(CASE, SETS), 1)["layer_max"]
    assert whole > 0 and max(part["layer_per_rank"]) < 0.5 * whole, (part["layer_per_rank"], whole)


def test_aligned_blocks_tile_the_range():
    from sphpoisson.halo import aligned_blocks
    rng = np.random.default_rng(0)
    for start, stop in [(0, 1), (0, 2**62), (5, 6), (3, 2**40 + 17)] + \
            [tuple(sorted(rng.integers(0, 2**62, 2).tolist())) for _ in range(20)]:
        starts, stops = aligned_blocks(start, stop)
        assert starts[0] == start and stops[-1] == stop and starts[1:] == stops[:-1]
        for a, b in zip(starts, stops):
            size = b - a
            assert size & (size - 1) == 0 and a % size == 0        # a power of two, aligned
        assert len(starts) <= 2 * stop.bit_length()


def test_the_halo_selection_is_the_points_near_a_box():
    # select_halo (a k-d tree query per box, then the exact test) against the per-axis test of
    # every point against every box.
    from sphpoisson.halo import select_halo
    rng = np.random.default_rng(1)
    for dim in (1, 2, 3):
        x = rng.random((3000, dim))
        lo = rng.random((12, dim))
        boxes = np.hstack([lo, lo + 0.3 * rng.random((12, dim))])
        radius = 0.05
        near = np.any(np.all((x[:, None, :] >= boxes[None, :, :dim] - radius)
                             & (x[:, None, :] <= boxes[None, :, dim:] + radius), axis=2), axis=1)
        np.testing.assert_array_equal(select_halo(x, boxes, radius), np.flatnonzero(near))
