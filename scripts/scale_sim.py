"""What every rank of a large job would own, receive as halo and hold as wall layer, on one process.

    python scripts/scale_sim.py --dim 2 --ranks 1000 --per-rank 4096

builds the particles of a lattice case of ``ranks * per_rank`` interior particles (a cube of
``round((ranks * per_rank) ** (1/dim))`` cells per axis; ``--case`` and ``--set`` as for
``sphpoisson run``, default ``cases/poisson2d.toml``), then runs the solver's own rules for a
job of ``--ranks`` ranks: the cut of :mod:`sphpoisson.partition` (``curve_cuts`` with this
process holding every particle, so its sum over the ranks is none), the curve order, the halo
rules of :mod:`sphpoisson.halo` (each rank's row boxes, the published extents, the partners,
each owner's selection for each requester) and the layer rule of
:mod:`sphpoisson.boundary.images` (the same exchange, at the layer's reach).  No MPI job is
started.  It prints JSON:

* ``halo_max_over_ideal``, ``halo_total_over_ideal``: the worst rank's halo copies, and their
  mean, over a compact block's, ``(s + 2L)^d - s^d`` with ``s = (rows / R)^(1/d)`` and ``L``
  the support in lattice layers (``floor(radius / dx)``);
* ``rows_imbalance``, ``load_imbalance``, ``owned_imbalance``: max over mean of the rows, of the
  cut's load (rows and weighed boundary particles) and of the owned particles;
* ``layer_max``: the most wall-layer and image particles one rank holds (the summary's
  ``layer_per_rank``: the layer particles within reach of its own and the images kept near its
  rows);
* the per-rank maxima and the seconds each rule took.
"""

import argparse
import json
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def job_case(args):
    """The resolved case of the simulated job."""
    from sphpoisson.case import load_case
    d = args.dim
    cells = int(round((args.ranks * args.per_rank) ** (1.0 / d)))
    sets = [f"domain.dim={d}", "domain.box=" + str([[0.0, 1.0]] * d), "particles.n=" + str([cells] * d),
            "output.vtu=false"] + list(args.set)
    return load_case(args.case, sets)


def simulate(case, ranks, per_rank=False):
    """Run the partition, halo and layer rules of a job of ``ranks`` ranks; return the figures
    (``per_rank``: with the summary's per-rank lists, ``unknowns_per_rank``, ``owned_per_rank``,
    ``halo_per_rank``, ``layer_per_rank``, for a comparison with a real job's)."""
    from mpi4py import MPI
    from sphpoisson import boundary, halo, partition as pt
    from sphpoisson.particles import INTERIOR
    from sphpoisson.pipeline.discretise import compile_problem
    from sphpoisson.pipeline.particles import lattice_geometry, lattice_particles, layer_reach, layer_width, near_rows
    seconds = {}
    t = time.perf_counter()
    lattice, kernel, h, radius, domain, walls, cond = lattice_geometry(case, compile_problem(case).exact)
    dim = lattice.dim
    every, nlayers, (lo, hi) = lattice_particles(MPI.COMM_SELF, case, lattice, domain, walls, cond, radius, 0, 1)
    seconds["particles"] = time.perf_counter() - t
    # The partition: the cut (one process holds every particle: no sum over ranks), the
    # destinations, then each rank's particles in curve order.
    t = time.perf_counter()
    key = pt.morton_keys(every.x, lo, hi)
    weight = pt.load_weights(every.kind)
    cuts, bins, subset = pt.curve_cuts(key, weight, dim, ranks)
    dest = pt.destinations(cuts, key, bins, subset, dim)
    del bins, subset
    order = pt._curve_order(key, every.gid)
    # The curve order is the owners' order (the cuts are monotone along it).
    every, key, dest = every.take(order), key[order], dest[order]
    bounds = np.searchsorted(dest, np.arange(ranks + 1))
    seconds["partition"] = time.perf_counter() - t
    rows_mask = every.kind == INTERIOR
    rows = np.add.reduceat(rows_mask, bounds[:-1]) * (np.diff(bounds) > 0)
    owned = np.diff(bounds)
    load = np.add.reduceat(weight[order], bounds[:-1]) * (np.diff(bounds) > 0)
    # The halo: every rank's row boxes and extent, then each owner's selection for each requester.
    t = time.perf_counter()
    radius_halo = radius * (1 + 1e-9)          # as the pipeline passes it
    seg = [slice(bounds[r], bounds[r + 1]) for r in range(ranks)]
    boxes, extents = [], []
    for r in range(ranks):
        x, m = every.x[seg[r]], rows_mask[seg[r]]
        boxes.append(halo.row_boxes(x[m], key[seg[r]][m]))
        extents.append(halo.rank_extent(boxes[-1], x))
    extents = np.array(extents)
    received = np.zeros(ranks, dtype=np.int64)
    sent = np.zeros(ranks, dtype=np.int64)
    partners = np.zeros(ranks, dtype=np.int64)
    for o in range(ranks):                     # each owner, as in gather_halo
        _, requesters = halo.partners(extents, o, radius_halo)
        partners[o] = len(requesters)
        theirs = [halo.boxes_for(boxes[r], extents[o], radius_halo) for r in requesters]
        for r, idx in zip(requesters, halo.halo_replies(every.x[seg[o]], theirs, radius_halo)):
            received[r] += len(idx)
            sent[o] += len(idx)
    seconds["halo"] = time.perf_counter() - t
    # The wall layer: what each rank holds under gather_layer's rule (the layer particles within
    # the reach of its owned particles' boxes and their periodic copies, each owner's selection
    # for each requester) and the images built from it that it keeps.
    t = time.perf_counter()
    layer = np.zeros(ranks, dtype=np.int64)
    if boundary.treatment(case).needs_layer(cond):
        from sphpoisson.boundary.images import layer_boxes, periodic_shifts
        axes = [("x", "y", "z").index(a) for a in case["boundary"]["periodic"]]
        near = boundary.near_layer(every.x, every.kind, walls, domain, axes, layer_width(radius, lattice))
        reach, shifts = layer_reach(radius, lattice), periodic_shifts(domain, axes)
        selected = [bounds[r] + np.flatnonzero(near[seg[r]]) for r in range(ranks)]
        held = [[selected[r]] for r in range(ranks)]
        lboxes = [layer_boxes(every.x[seg[r]], key[seg[r]]) for r in range(ranks)]
        lext = np.array([halo.rank_extent(lboxes[r], every.x[selected[r]]) for r in range(ranks)])
        for o in range(ranks):                 # each owner, as in gather_near
            _, requesters = halo.partners(lext, o, reach, shifts)
            theirs = [halo.boxes_for(lboxes[r], lext[o], reach, shifts) for r in requesters]
            for r, idx in zip(requesters, halo.halo_replies(every.x[selected[o]], theirs, reach)):
                held[r].append(selected[o][idx])
        unknown = np.full(len(every), -1, dtype=np.int64)
        unknown[rows_mask] = np.arange(int(rows_mask.sum()))       # curve order: the unknowns' numbers
        for r in range(ranks):
            idx = np.concatenate(held[r])
            idx = idx[np.argsort(every.gid[idx], kind="stable")]
            gathered = {"x": every.x[idx], "volume": every.volume[idx], "kind": every.kind[idx],
                        "gid": every.gid[idx], "unknown": unknown[idx]}
            made, _ = boundary.build_images(case, cond, walls, domain, gathered, radius, lattice.spacing)
            layer[r] = len(idx) + len(near_rows(boxes[r], made.x, radius_halo))
    seconds["layer"] = time.perf_counter() - t
    spacing = lattice.spacing
    L = int(np.floor(radius_halo / spacing))
    s = (rows.sum() / ranks) ** (1.0 / dim)
    ideal = (s + 2 * L) ** dim - s ** dim
    mean = lambda a: float(np.mean(a)) if len(a) else 0.0    # noqa: E731
    lists = {"unknowns_per_rank": rows.tolist(), "owned_per_rank": owned.tolist(), "halo_per_rank": received.tolist(),
             "layer_per_rank": layer.tolist()} if per_rank else {}
    return {**lists,
        "dim": dim, "ranks": ranks, "cells_per_axis": list(lattice.n), "rows": int(rows.sum()),
        "particles": int(len(every)), "boundary_method": case["boundary"]["method"],
        "support_layers": L, "ideal_halo_per_rank": ideal,
        "halo_max_over_ideal": float(received.max() / ideal), "halo_total_over_ideal": float(received.sum() / (ranks * ideal)),
        "halo_max": int(received.max()), "halo_total": int(received.sum()), "halo_sent_max": int(sent.max()),
        "partners_max": int(partners.max()), "partners_mean": mean(partners),
        "boxes_max": int(max(len(b) for b in boxes)),
        "rows_imbalance": float(rows.max() / mean(rows)), "load_imbalance": float(load.max() / mean(load)),
        "owned_imbalance": float(owned.max() / mean(owned)), "rows_max": int(rows.max()), "rows_min": int(rows.min()),
        "owned_max": int(owned.max()), "layer_max": int(layer.max()), "layer_total": int(layer.sum()),
        "seconds": {k: round(v, 2) for k, v in seconds.items()},
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dim", type=int, default=2, choices=(1, 2, 3))
    ap.add_argument("--ranks", type=int, required=True)
    ap.add_argument("--per-rank", type=int, default=4096, help="interior particles per rank (default 4096)")
    ap.add_argument("--case", default=os.path.join(ROOT, "cases", "poisson2d.toml"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a case key, as for sphpoisson run")
    ap.add_argument("--per-rank-lists", action="store_true", help="also the per-rank lists of the summary's partition")
    args = ap.parse_args(argv)
    print(json.dumps(simulate(job_case(args), args.ranks, args.per_rank_lists), indent=1))


if __name__ == "__main__":
    main()
