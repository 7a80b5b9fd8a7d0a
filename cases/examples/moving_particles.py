"""Moving particles: a time-stepping loop with a pressure-like Poisson solve every step.

Each step advects the particles of the unit square by a smooth divergence-free velocity field
(the walls' Dirichlet layers stay), then solves ``lap(p) = f`` on the particles where they now
are, with one :class:`sphpoisson.Solver` over all the steps: the owners, and for a few steps the
AMG hierarchy, are kept (``summary["repeated"]`` says what was kept and why).  The pressure-like
field has a known solution, so every step reports its error.  Every ``--every`` steps the
step's output directory is written (``steps/step_NNNN/``: ``solution.pvtu``, ``summary.json``,
...), and ``moving_particles.pvd`` lists them: ParaView opens it as one time series.

    mpirun -n 2 python cases/examples/moving_particles.py --n 256 --steps 200 --out out/moving_particles

Each rank passes its slice of the particles (here: a block of the lattice by row), as any user's
script under ``mpirun`` does.  The last lines report the resident memory per rank over the steps.
"""

import argparse
import os
import time

import numpy as np
from mpi4py import MPI

import sphpoisson
from sphpoisson.output import atomic_write_text, pvd_xml


def velocity(x):
    """A divergence-free field that vanishes on the walls of the unit square."""
    sx, sy = np.sin(np.pi * x[:, 0]), np.sin(np.pi * x[:, 1])
    return np.stack([sx ** 2 * np.sin(2 * np.pi * x[:, 1]), -np.sin(2 * np.pi * x[:, 0]) * sy ** 2], axis=1)


def pressure(x, t):
    """The pressure-like field at time ``t`` and its Laplacian: ``(p, lap p)``."""
    a = 1.0 + 0.5 * np.sin(2.0 * np.pi * t)
    p = a * np.sin(np.pi * x[:, 0]) * np.sin(np.pi * x[:, 1]) + x[:, 0] * x[:, 1]
    return p, -2.0 * np.pi ** 2 * (p - x[:, 0] * x[:, 1])


def particles(comm, n):
    """This rank's slice: the cell centres of an n x n lattice and three Dirichlet layers."""
    dx = 1.0 / n
    c = (np.arange(-3, n + 3) + 0.5) * dx
    x = np.stack(np.meshgrid(c, c, indexing="ij"), axis=-1).reshape(-1, 2)
    kind = ((x < 0.0) | (x > 1.0)).any(axis=1).astype(np.int8)
    lo, hi = len(x) * comm.rank // comm.size, len(x) * (comm.rank + 1) // comm.size
    return x[lo:hi], np.full(hi - lo, dx * dx), kind[lo:hi], dx


def resident_bytes():
    """This process's resident memory now (not its peak)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=128, help="lattice cells per axis (default 128)")
    ap.add_argument("--steps", type=int, default=50, help="time steps (default 50)")
    ap.add_argument("--move", type=float, default=0.02,
                    help="the largest displacement per step, in lattice spacings (default 0.02)")
    ap.add_argument("--every", type=int, default=10, help="write every K steps and the last (default 10; 0: none)")
    ap.add_argument("--laplacian", default="mcg", help="sph.laplacian (default mcg)")
    ap.add_argument("--out", default="out/moving_particles", help="output directory")
    args = ap.parse_args()
    comm = MPI.COMM_WORLD
    x, volume, kind, dx = particles(comm, args.n)
    moving = (kind == 0)[:, None]
    dt = args.move * dx                    # max |velocity| is 1: no particle moves more than args.move dx
    written, rss, t, t0 = [], [], 0.0, time.perf_counter()
    with sphpoisson.Solver(x, volume, kind=kind, options={"sph.laplacian": args.laplacian}, comm=comm) as solver:
        for step in range(args.steps + 1):
            if step:
                x = x + dt * velocity(x) * moving
                t += dt
                solver.update(x)
            p, lap_p = pressure(x, t)
            write = args.every > 0 and (step % args.every == 0 or step == args.steps)
            out_dir = os.path.join(args.out, "steps", f"step_{step:04d}") if write else None
            result = solver.solve(lap_p, value=p, exact=p, out_dir=out_dir)
            if write:
                written.append((t, os.path.join("steps", f"step_{step:04d}", "solution.pvtu")))
            rss.append(comm.allreduce(resident_bytes(), op=MPI.MAX))
            s = result.summary
            if comm.rank == 0 and (write or step == 1):
                print(f"step {step:4d}  t {t:.4f}  L2 error {s['error']['l2']:.3e}  iterations "
                      f"{s['ksp']['iterations']:3d}  preconditioner {s['repeated']['preconditioner']:7s}  "
                      f"{s['timings']['total']:.3f} s  max RSS/rank {rss[-1] / 2**20:.0f} MiB", flush=True)
    if comm.rank == 0:
        if written:
            atomic_write_text(os.path.join(args.out, "moving_particles.pvd"), pvd_xml(written))
            print(f"ParaView: {os.path.join(args.out, 'moving_particles.pvd')} ({len(written)} steps)")
        mark = min(20, args.steps)
        print(f"{args.steps} steps in {time.perf_counter() - t0:.1f} s; resident memory per rank (max): step {mark} "
              f"{rss[mark] / 2**20:.1f} MiB, step {args.steps} {rss[-1] / 2**20:.1f} MiB")


if __name__ == "__main__":
    main()
