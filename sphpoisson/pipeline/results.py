"""What the tasks report: the per-particle arrays of the output files and the summary figures."""

import numpy as np
from mpi4py import MPI

from ..particles import INTERIOR


def particle_arrays(comm, kind, gid, volume):
    """The arrays every output carries for the owned points: ``rank``, ``kind``, ``global_id``,
    ``volume`` (in that order)."""
    return {"rank": np.full(len(gid), comm.Get_rank(), dtype=np.int32), "kind": kind, "global_id": gid,
            "volume": volume}


def on_rows(arrays, rows, n):
    """Arrays known on the interior rows, spread over all ``n`` owned particles (0 elsewhere).

    Vectors are padded to 3 components, as VTK and ParaView expect.
    """
    out = {}
    for name, a in arrays.items():
        a = np.asarray(a)
        shape = (n,) if a.ndim == 1 else (n, 3)
        full = np.zeros(shape, dtype=a.dtype if a.dtype != bool else np.int8)
        if a.ndim == 1:
            full[rows] = a
        else:
            full[rows, :a.shape[1]] = a
        out[name] = full
    return out


def error_keys(errors):
    """The error norms a summary reports, of :func:`sphpoisson.diagnostics.relative_errors`."""
    return {"l2": errors["l2"], "linf": errors["linf"], "relative": errors["relative"]}


def min_mean_max(comm, values):
    """``{"min", "mean", "max"}`` of values spread over the ranks.  Collective."""
    values = np.asarray(values)
    n = comm.allreduce(len(values))
    s = comm.allreduce(float(values.sum()))
    lo = comm.allreduce(float(values.min()) if len(values) else np.inf, op=MPI.MIN)
    hi = comm.allreduce(float(values.max()) if len(values) else -np.inf, op=MPI.MAX)
    return {"min": lo, "mean": s / max(n, 1), "max": hi}


def particle_set_summary(comm, particles):
    """The summary entries of an SPH particle set: sizes, ``h``, ``dx``, layers, kernel, and for
    a scene file the version read (``scene``: file, size, mtime_ns, blake2b).  Collective."""
    part, owned = particles.part, particles.part.particles
    scene = particles.scene.identity if particles.scene is not None else None
    return {"n_particles": part.n_global,
            "n_boundary_particles": comm.allreduce(int(np.sum(owned.kind != INTERIOR))),
            "h": particles.h, "dx": particles.lattice.spacing, "boundary_layers": list(particles.layers),
            "kernel": {"name": particles.kernel.name, "support": particles.kernel.support},
            **({"scene": dict(scene)} if scene else {})}


def fetch(comm, part, u, index):
    """``u[index]`` for global unknown numbers owned by any rank.  Collective."""
    row0s = np.array(comm.allgather(part.row0) + [part.n_global])
    index = np.asarray(index, dtype=np.int64)
    owner = np.searchsorted(row0s, index, side="right") - 1
    asked = comm.alltoall([index[owner == r] for r in range(comm.Get_size())])
    replies = comm.alltoall([u[np.asarray(a, dtype=np.int64) - part.row0] for a in asked])
    values = np.empty(len(index))
    for r in range(comm.Get_size()):
        values[owner == r] = replies[r]
    return values


def owned_values(comm, part, u, links):
    """``sum_k scale_k * u[link_k] + offset`` for every owned particle (links may point to other ranks).

    Collective: the unknowns a rank needs from others are fetched from their owners.
    """
    values = fetch(comm, part, u, links.link)
    return links.offset + np.bincount(links.term_particle(), weights=links.scale * values, minlength=len(links))
