"""The run pipeline: case -> particles -> partition -> halo -> rows -> PETSc solve -> errors -> output.

``run(comm, case)`` drives one case (``method = "sph"`` or the finite-difference reference
``method = "fd"``) and returns the summary dict; :mod:`sphpoisson.cli` turns errors into exit
statuses.  Every stage is timed; the summary reports, per stage, the maximum over ranks.
"""

import functools
import os
import platform
import resource
import sys
import time

import numpy as np
from mpi4py import MPI

from . import __version__, boundary, kernels, neighbours, scene
from .diagnostics import relative_errors
from .errors import guarded
from .expressions import compile_expression
from .halo import gather_halo
from .partition import partition
from .particles import INTERIOR, Lattice, Particles, generate_interior, id_slice, lattice_sites
from .timing import StageTimer

SPH_STAGES = ("particles", "partition", "halo", "boundary", "neighbours", "assembly", "ksp_setup", "ksp_solve", "errors",
              "consistency", "output")
OPERATOR_STAGES = ("particles", "partition", "halo", "boundary", "operators", "errors", "consistency", "output")
FD_STAGES = ("grid", "assembly", "ksp_setup", "ksp_solve", "errors", "output")


def compile_problem(case):
    """The case's expressions, compiled once (None for those the task does not use, and for
    fields of a scene file, which :mod:`sphpoisson.scene` provides with the particles)."""
    return {k: compile_expression(case["problem"][k], f"problem.{k}") if isinstance(case["problem"][k], str)
            else None for k in ("exact", "source")}


def smoothing_length(case, lattice):
    return case["sph"]["h_over_dx"] * lattice.spacing


def build_particles(comm, case, timer, exact=None, scene_rows=None):
    """Generate and partition the particles of an SPH case, gather the halo, build the images.

    Collective.  Returns a dict: ``lattice``, ``domain``, ``walls`` (the domain without its
    periodic faces), ``conditions``, ``kernel``, ``h``, ``layers``, ``part`` (the
    :class:`~sphpoisson.partition.Partition`), ``held`` (owned particles, halo copies, then image
    particles), ``unknown`` (the unknown number of every held particle, -1 if none), ``links``
    (:class:`~sphpoisson.boundary.Links` of every held particle), ``n_ghosts``, ``n_images``.
    A scene (``particles.file``, or ``scene_rows`` given by the Python API) is built by
    :func:`sphpoisson.scene.build_particles`.
    """
    if case["particles"]["file"]:
        return scene.build_particles(comm, case, timer, exact=exact, rows=scene_rows)
    from .geometry.shapes import make_domain
    rank, size = comm.Get_rank(), comm.Get_size()
    lattice = Lattice.from_case(case)
    dim = lattice.dim
    kernel = kernels.get(case["sph"]["kernel"], dim)
    h = smoothing_length(case, lattice)
    radius = kernel.support * h
    periodic = case["boundary"]["periodic"]
    domain = make_domain(case["domain"]["shape"], case["domain"]["box"], case["domain"]["file"])
    walls = boundary.wall_geometry(domain, periodic)
    cond = boundary.Conditions(case, walls, exact)
    with timer.stage("particles"):
        nlayers = boundary.layers(case, lattice, radius)
        interior = generate_interior(case, lattice, *id_slice(lattice.count, rank, size), domain=domain)
        if case["particles"]["distribution"] == "chaotic" and domain.shape != "box":
            interior.volume[:] = domain.measure / max(comm.allreduce(len(interior)), 1)
        interior = boundary.pin(case, cond, walls, lattice, interior)
        n_static = boundary.static_count(case, walls if domain.shape == "box" else domain, lattice, nlayers)
        static = boundary.static_particles(case, domain if boundary.treatment(case).on_wall else walls,
                                           lattice, nlayers, radius, *id_slice(n_static, rank, size))
        local = Particles.concat([interior, static], dim)
    with timer.stage("partition"):
        pad = np.asarray(nlayers) * lattice.dx
        part = partition(comm, local, lattice.lo - pad, lattice.hi + pad)
    with timer.stage("halo"):
        # A relative margin so that pairs exactly at the support radius are never lost.
        ghosts, ghost_unknown = gather_halo(comm, part, radius * (1 + 1e-9))
        held = Particles.concat([part.particles, ghosts], dim)
        unknown = np.concatenate([part.unknown, ghost_unknown])
    with timer.stage("boundary"):
        need_layer = boundary.treatment(case).needs_layer(cond)
        n_images = 0
        if need_layer:
            layer = boundary.gather_layer(comm, part, walls, domain, [("x", "y", "z").index(a) for a in periodic],
                                          max(2.0 * radius + 2.0 * lattice.spacing,
                                              (boundary.COMPACT6_SITES + 1.0) * lattice.spacing))
        else:
            layer = None
        links = _guard(comm, lambda: boundary.boundary_links(case, cond, walls, held, unknown, layer, lattice.spacing))
        if need_layer:
            images, image_links = _guard(comm, lambda: boundary.build_images(case, cond, walls, domain, layer, radius,
                                                                              lattice.spacing))
            keep = _near_rows(part, images.x, radius * (1 + 1e-9))
            images = images.take(keep)
            image_links = image_links.take(keep)
            held = Particles.concat([held, images], dim)
            links = boundary.Links.concat([links, image_links])
            n_images = len(images)
    return {"lattice": lattice, "domain": domain, "walls": walls, "conditions": cond, "kernel": kernel, "h": h,
            "layers": nlayers, "part": part, "held": held, "unknown": unknown, "links": links,
            "n_ghosts": len(ghosts), "n_images": n_images}


def _searching(fn):
    """Run a collective stage of ``(comm, case, ...)`` under the case's neighbour search."""
    @functools.wraps(fn)
    def run_with_search(comm, case, *args, **kwargs):
        with neighbours.searching(case["sph"]["neighbour_search"]):
            return fn(comm, case, *args, **kwargs)
    return run_with_search


def _guard(comm, fn):
    """Run ``fn``; a ValueError on any rank becomes one CaseError on every rank.  Collective."""
    return guarded(comm, fn)


def _near_rows(part, x, radius):
    """Indices of the points ``x`` within ``radius`` of this rank's rows' bounding box."""
    rows = part.particles.x[part.unknown >= 0]
    if not len(rows) or not len(x):
        return np.zeros(0, dtype=np.int64)
    lo, hi = rows.min(axis=0) - radius, rows.max(axis=0) + radius
    return np.flatnonzero(np.all((x >= lo) & (x <= hi), axis=1))


@_searching
def discretise_sph(comm, case, timer, scene_rows=None):
    """Generate, partition and assemble the SPH system of a case.

    Collective.  Returns the dict of :func:`build_particles` plus the problem, the rows (CSR,
    rhs) and metadata; the matrix itself is created by the caller (:func:`solve_sph`), so
    tests can inspect the rows.  ``scene_rows``: a scene's arrays (:func:`build_particles`).
    """
    from .assembly import assemble_rows
    problem = compile_problem(case)
    d = build_particles(comm, case, timer, exact=problem["exact"], scene_rows=scene_rows)
    problem.update(d.get("fields", {}))
    part, held, links = d["part"], d["held"], d["links"]
    with timer.stage("assembly"):
        rows = np.flatnonzero(part.unknown >= 0)
        f = _finite_problem_data(comm, case, problem, d)
        # The assembly takes every boundary particle as a known value (its offset); the boundary
        # rows stage then adds the couplings of those linked to unknowns (images, extrapolations).
        from . import laplacians
        from .boundary import rows as boundary_rows
        pair_form = laplacians.assembly_form(case["sph"]["laplacian"], d["kernel"], d["h"], case["sph"])
        couplings = (None if pair_form.coupling_weights is None
                     else functools.partial(pair_form.coupling_weights, held, rows))
        column = np.where(held.kind == INTERIOR, links.own, -1)
        sys_rows = assemble_rows(held, column, links.offset, rows, part.row0, part.n_global, d["kernel"],
                                 d["h"], case["sph"], f, form=pair_form,
                                 moments=bool(case["diagnostics"]["consistency"]), engine=case["sph"]["engine"])
        sys_rows.indptr, sys_rows.indices, sys_rows.data = boundary_rows.add_couplings(
            sys_rows.indptr, sys_rows.indices, sys_rows.data, part.n_global, held, links, rows, d["kernel"],
            d["h"], case["sph"], weights=couplings)
        d["fallback_rows"] = pair_form.fallback_rows
    # Report the neighbour search on its own: the benchmark compares search + assembly with KSP;
    # the moment sums of the consistency diagnostics, taken in the same pass, count as theirs.
    timer.seconds["assembly"] -= sys_rows.search_seconds + sys_rows.moment_seconds
    timer.seconds["neighbours"] = sys_rows.search_seconds
    if sys_rows.moments is not None:
        timer.seconds["consistency"] = sys_rows.moment_seconds
    sys_rows.symmetric = sys_rows.symmetric and boundary.is_symmetric(case, d["conditions"], d["domain"])
    d.update({"problem": problem, "rows": rows, "system": sys_rows})
    return d


def _lattice_displacement(case, lattice, particles, rows):
    """``|x - x_lattice| / dx`` of interior rows, or None for a chaotic set."""
    if case["particles"]["distribution"] == "chaotic" or case["particles"]["file"]:
        return None
    site = lattice_sites(lattice, particles.gid[rows])
    return np.linalg.norm(particles.x[rows] - site, axis=1) / lattice.spacing


def consistency_diagnostics(comm, case, d, timer, sums=None):
    """Consistency residuals per particle and globally, and the disorder of the set.

    Collective.  ``sums`` are the kernel moments if a pass over the pairs already computed them
    (the assembly's, or an operator pass); otherwise one pass computes them.  Returns
    ``(per_particle, summary)``.
    """
    from . import consistency, operators
    part, held = d["part"], d.get("held")          # held: only where ``sums`` lack something
    rows = np.flatnonzero(part.unknown >= 0)
    with timer.stage("consistency"):
        if sums is None:
            _, sums, _ = operators.evaluate(held, rows, d["kernel"], d["h"], case["sph"], [], None, None)
        per = consistency.residuals(sums, d["h"])
        nn = sums.get("nearest")
        if nn is None:
            nn = consistency.nearest_distances(held.x, held.x[rows])
        disorder = consistency.disorder(comm, nn, per["C_0^1"],
                                        _lattice_displacement(case, d["lattice"], part.particles, rows))
        # The residuals come from one set of sums; only the requested ones are reported.
        names = consistency.requested(case["diagnostics"]["consistency"] or True)
        per = {name: per[name] for name in names}
        summary = {"consistency": consistency.summarise(comm, per), "disorder": disorder}
    return per, summary


def _finite_problem_data(comm, case, problem, d):
    """The source at the rows; stops every rank with one message if it or the boundary data
    (``problem.exact``, condition values) is not finite at some particle.  Collective."""
    part, held, links = d["part"], d["held"], d["links"]
    x_rows = part.particles.x[part.unknown >= 0]
    f = problem["source"].at(x_rows)
    _require_finite(comm, "problem.source", x_rows, f)
    given = any(c["value"] for c in case["boundary"]["conditions"].values())
    _require_finite(comm, "problem.exact" + (" or boundary.conditions" if given else ""), held.x, links.offset)
    return f


def _finite_field(comm, field, held):
    """Value, gradient and Laplacian of an operators field at the held particles; stops every
    rank with one message where one is not finite.  Collective."""
    value, gradient, lap = field.derivatives(held.x)
    for what, a in (("value", value), ("gradient", gradient), ("Laplacian", lap)):
        _require_finite(comm, "operators.field" + ("" if what == "value" else f" ({what})"), held.x,
                        a if a.ndim == 1 else a.sum(axis=1))
    return value, gradient, lap


def check_data(comm, case):
    """What ``sphpoisson check`` validates beyond the case file: the data at every particle.

    Collective.  Builds the particle set of an SPH case (no matrix, no solve) and stops every
    rank with one ``CaseError`` where ``problem.source``, ``problem.exact``, a boundary condition
    value or ``operators.field`` is not a finite number at some particle, as ``run`` would.
    """
    if case["method"] != "sph":
        return
    timer = StageTimer()
    if case["task"] == "operators":
        field = compile_expression(case["operators"]["field"], "operators.field")
        _finite_field(comm, field, build_particles(comm, case, timer, exact=field)["held"])
    else:
        problem = compile_problem(case)
        d = build_particles(comm, case, timer, exact=problem["exact"])
        problem.update(d.get("fields", {}))
        _finite_problem_data(comm, case, problem, d)


def _require_finite(comm, key, x, values):
    """Stop every rank with one message if an expression is not finite somewhere.  Collective.

    The bad points may all sit on one rank; the count and a first example are agreed on by all.
    """
    from .errors import CaseError
    bad = ~np.isfinite(values)
    first = tuple(np.round(x[np.argmax(bad)], 6).tolist()) if bad.any() else None
    counts = comm.allgather((int(bad.sum()), first))
    total = sum(c for c, _ in counts)
    if total:
        where = next(p for c, p in counts if c)
        raise CaseError(f"{key}: not a finite number at {total} particle(s), e.g. at {where}")


@_searching
def solve_sph(comm, case, timer, scene_rows=None):
    """Discretise and solve an SPH case.  Collective.  Returns (fields, summary-part).

    Without an exact solution (``problem.exact``) there are no error norms (``error`` is None,
    no ``u_exact``/``error`` arrays); the residual and the diagnostics stay.
    """
    from . import laplacians, resources, solver
    d = discretise_sph(comm, case, timer, scene_rows=scene_rows)
    part, s = d["part"], d["system"]
    diag_fields, diag_summary = {}, {}
    # Moments that carry everything (the nearest neighbour too) are turned into residuals once
    # the matrix is in PETSc and the held particles are gone: their temporaries then never
    # stand on top of our rows (the memory peak of a 3D run).
    late = bool(case["diagnostics"]["consistency"]) and s.moments is not None and "nearest" in s.moments
    if case["diagnostics"]["consistency"] and not late:
        diag_fields, diag_summary = consistency_diagnostics(comm, case, d, timer, sums=s.moments)
        s.moments = None
    owned = part.particles
    owned_links = d["links"].take(np.arange(len(owned)))       # copies: the held arrays are freed below
    cond = d["conditions"]
    singular = cond.pure_neumann      # no Dirichlet part: defined up to a constant
    neumann = _compatibility(comm, d, s) if singular else None
    # A symmetric singular matrix gets the constant null space (its left null space too); a
    # non-symmetric one has an unknown left null vector, so the equation of unknown 0 is dropped
    # and that unknown pinned instead (the data's incompatibility then sits in that one
    # equation, whose residual is reported), and the solution is fixed by zero mean after.
    dropped = _pin_unknown_zero(part, s) if singular and not s.symmetric else None
    # The held particles and their halo are not needed past this point: free them before the
    # matrix and the AMG hierarchy are built (the memory peak).
    del d["held"], d["unknown"], d["links"]
    resources.release_freed_memory()      # their pages, inside the heap, would stay resident
    with timer.stage("assembly"):
        local_nnz = s.nnz
        # With hypre on several ranks our rows stream into hypre's matrix, ours shrinking as
        # they go: one copy of the matrix at a time, where an AIJ matrix converted for hypre
        # makes two (the memory peak of a 3D run).  The AIJ matrix serves the other cases.
        make = solver.create_hypre_matrix if solver.hypre_matrix_wanted(comm, case["solver"]) else solver.create_matrix
        A = make(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data, symmetric=s.symmetric)
        b = solver.vector(comm, s.rhs, part.n_global)
        # PETSc holds its own copy: free ours before hypre builds its hierarchy.
        s.indptr = s.indices = s.data = None
    if late:
        diag_fields, diag_summary = consistency_diagnostics(comm, case, d, timer, sums=s.moments)
        s.moments = None
    resources.release_freed_memory()      # what the stages before freed, before hypre's hierarchy
    nullspace = solver.constant_nullspace(comm) if singular and dropped is None else None
    # BoomerAMG defaults (solver.py): the PMIS table for the corrected forms and for CG on a 2D
    # disordered set, the 3D table for CG in 3D, the lattice table for CG on a 2D lattice, hypre's
    # own for the other GMRES solves.
    p = case["particles"]
    disordered = (bool(p["file"]) or p["distribution"] == "chaotic"
                  or (p["distribution"] == "perturbed" and p["eta"] > 0))
    if laplacians.kind(case["sph"]["laplacian"]) == "corrected":
        amg = solver.BOOMERAMG_PMIS_DEFAULTS
    elif s.symmetric and owned.x.shape[1] == 3:
        amg = solver.BOOMERAMG_3D_DEFAULTS
    elif s.symmetric and disordered:
        amg = solver.BOOMERAMG_PMIS_DEFAULTS
    else:
        amg = None
    u, info = solver.solve(comm, A, b, case["solver"], symmetric=s.symmetric, prefix="sph_", nullspace=nullspace,
                           amg_defaults=amg)
    timer.seconds["ksp_setup"] = info.pop("setup_seconds")
    timer.seconds["ksp_solve"] = info.pop("solve_seconds")
    A.destroy()
    b.destroy()
    if nullspace is not None:
        nullspace.destroy()
    resources.release_freed_memory()      # hypre's matrix and hierarchy, before the output's arrays
    with timer.stage("errors"):
        rows = d["rows"]
        exact = d["problem"]["exact"]
        u_exact_all = exact.at(owned.x) if exact is not None else None
        vol = owned.volume[rows]
        if dropped is not None:
            neumann["dropped_equation_residual_relative"] = _dropped_residual(comm, part, u, dropped, neumann)
        if singular:
            # Defined up to a constant: compare zero-mean (volume-weighted) solutions (zero mean
            # itself without an exact solution).
            ref = np.sum(vol * u_exact_all[rows]) if exact is not None else 0.0
            sums = comm.allreduce(np.array([np.sum(vol * u), ref, np.sum(vol)]))
            u = u + (sums[1] - sums[0]) / sums[2]
            neumann["mean_shift"] = float((sums[1] - sums[0]) / sums[2])
        errors = relative_errors(comm, u, u_exact_all[rows], vol) if exact is not None else None
        u_all = _owned_values(comm, part, u, owned_links)
    neigh = np.zeros(len(owned), dtype=np.int32)
    neigh[rows] = s.neighbours
    fields = {
        "points": owned.x,
        "arrays": {"u": u_all,
                   **({"u_exact": u_exact_all, "error": u_all - u_exact_all} if exact is not None else {}),
                   **({"source": _on_rows({"f": d["problem"]["source"].at(owned.x[rows])}, rows, len(owned))["f"]}
                      if case["particles"]["file"] else {}),
                   "rank": np.full(len(owned), comm.Get_rank(), dtype=np.int32),
                   "kind": owned.kind.astype(np.int32), "global_id": owned.gid,
                   "volume": owned.volume, "neighbours": neigh,
                   **_on_rows({**diag_fields, "laplacian_fallback": d["fallback_rows"].astype(np.int8)},
                              rows, len(owned))},
    }
    nb = _minmeanmax(comm, s.neighbours)
    nnz = comm.allreduce(local_nnz)
    n_boundary = comm.allreduce(int(np.sum(owned.kind != INTERIOR)))
    loads = comm.allgather(part.n_local)
    out = {
        "n_particles": part.n_global, "n_boundary_particles": n_boundary,
        "h": d["h"], "dx": d["lattice"].spacing, "boundary_layers": list(d["layers"]),
        "kernel": {"name": d["kernel"].name, "support": d["kernel"].support},
        "nnz": nnz, "neighbours": nb, "ksp": info, "error": _error_keys(errors) if errors else None,
        "exact_solution": exact is not None,
        "laplacian": {"form": case["sph"]["laplacian"],
                      "fallback_rows": comm.allreduce(int(d["fallback_rows"].sum()))},
        "partition": {"unknowns_per_rank": loads,
                      "imbalance": max(loads) / (sum(loads) / len(loads)) if sum(loads) else 1.0,
                      "halo_copies": comm.allreduce(d["n_ghosts"])},
        "boundary": {"method": case["boundary"]["method"],
                     "shape": "file" if case["particles"]["file"] else case["domain"]["shape"],
                     "images": comm.allreduce(d["n_images"]), "symmetric": s.symmetric,
                     "pure_neumann": bool(singular), **({"compatibility": neumann} if neumann else {})},
        **diag_summary,
    }
    out["warnings"] = sph_warnings(comm, case, d, s.neighbours, out)
    return fields, out


#: Fraction of rows above which the MCG fallback of a corrected Laplacian is reported.
FALLBACK_WARN = 0.01


def sph_warnings(comm, case, d, row_neighbours, result):
    """Conditions under which a run succeeds but its error may not mean what it seems.  Collective.

    * a corrected Laplacian fell back to MCG on more than 1 % of the rows;
    * rows whose support holds fewer neighbours than the second-order Taylor monomials
      (``dim + dim (dim + 1) / 2``: 2 in 1D, 5 in 2D, 9 in 3D), below which no Laplacian can be
      consistent there;
    * a lattice too small for any particle's support to lie inside the domain
      (``n < 2 support h/dx + 1`` on some axis): every row is a boundary row.
    """
    dim = d["lattice"].dim
    warnings = []
    n_rows = result["n_particles"]
    fallback = result["laplacian"]["fallback_rows"]
    if n_rows and fallback > FALLBACK_WARN * n_rows:
        warnings.append(f"sph.laplacian = {case['sph']['laplacian']!r} fell back to MCG on {fallback} of "
                        f"{n_rows} rows ({100 * fallback / n_rows:.0f} %): the solve is mostly MCG's")
    need = dim + dim * (dim + 1) // 2
    few = comm.allreduce(int(np.sum(np.asarray(row_neighbours) < need)))
    if few:
        sph = case["sph"]
        setting = f"sph.h = {sph['h']:g}" if sph["h"] else f"sph.h_over_dx = {sph['h_over_dx']:g}"
        warnings.append(f"{few} of {n_rows} rows have fewer than {need} neighbours ({setting}): their "
                        f"Laplacian cannot be consistent")
    reach = d["kernel"].support * case["sph"]["h_over_dx"]
    if not case["particles"]["file"] and min(case["particles"]["n"]) < 2 * reach + 1:
        warnings.append(f"particles.n = {case['particles']['n']} is too small for the error to mean much: no "
                        f"particle's support ({reach:.2g} dx) lies inside the domain")
    return warnings


def _compatibility(comm, d, s):
    """Compatibility of pure Neumann (or periodic) data.  Collective.

    The discrete condition for the singular symmetric system is ``sum_i b_i = 0`` (b orthogonal
    to the constants, its null space); the continuous one is ``int f dOmega = oint q dS``.  Both
    are reported; the data are flagged incompatible when the continuous mismatch exceeds 5 % of
    ``int |f| + oint |q|`` (quadrature of both integrals is accurate to far better than that at any
    resolution the solver accepts, while truly incompatible data miss by order one).  The solve
    goes on either way: the right-hand side is projected on the range and the least-squares
    solution is returned.
    """
    part, rows = d["part"], d["rows"]
    f = d["problem"]["source"].at(part.particles.x[rows])
    vol = part.particles.volume[rows]
    rhs = s.rhs
    local = np.array([rhs.sum(), np.abs(rhs).sum(), np.sum(vol * f), np.sum(vol * np.abs(f))])
    tot = comm.allreduce(local)
    flux = flux_abs = 0.0
    cond, walls, domain = d["conditions"], d["walls"], d["domain"]
    if cond.present.any():
        x, normal, _, weight = domain.wall_points(d["lattice"].dx)
        _, _, wpart = walls.closest(x)
        keep = cond.present[wpart] & (weight > 0)
        q = cond.flux(wpart[keep], x[keep], normal[keep])
        flux, flux_abs = float(np.sum(weight[keep] * q)), float(np.sum(weight[keep] * np.abs(q)))
    scale = tot[3] + flux_abs
    mismatch = abs(tot[2] - flux) / scale if scale > 0 else 0.0
    return {"rhs_sum_relative": float(abs(tot[0]) / tot[1]) if tot[1] > 0 else 0.0,
            "rhs_abs_mean": float(tot[1] / max(comm.allreduce(len(rhs)), 1)),
            "source_integral": float(tot[2]), "boundary_flux": flux, "mismatch_relative": float(mismatch),
            "compatible": bool(mismatch <= 0.05)}


def _pin_unknown_zero(part, s):
    """Drop the equation of unknown 0 and pin it (u_0 = 0), in place.  Not collective.

    Returns the dropped row ``(columns, values, rhs)`` on the rank that owns it (else an empty
    one), so that its residual can be measured after the solve.
    """
    dropped = (np.empty(0, np.int64), np.empty(0), 0.0)
    if part.row0 == 0 and part.n_local > 0:
        lo, hi = int(s.indptr[0]), int(s.indptr[1])
        cols, vals = s.indices[lo:hi].astype(np.int64), s.data[lo:hi].copy()
        dropped = (cols, vals, float(s.rhs[0]))
        diag = vals[cols == 0].sum()
        s.data[lo:hi] = np.where(cols == 0, diag, 0.0)
        s.rhs[0] = 0.0
    # Column 0 leaves every other row (u_0 = 0 is known).
    col0 = s.indices == 0
    if part.row0 == 0 and part.n_local > 0:
        col0[int(s.indptr[0]):int(s.indptr[1])] = False
    s.data[col0] = 0.0
    return dropped


def _dropped_residual(comm, part, u, dropped, neumann):
    """``|b_0 - (A u)_0|`` of the dropped equation over the mean |b_i|.  Collective."""
    cols, vals, rhs0 = dropped
    values = _fetch(comm, part, u, cols)
    r = abs(rhs0 - float(np.dot(vals, values))) if len(cols) else 0.0
    r = comm.allreduce(r)
    n = comm.allreduce(part.n_local)
    return float(r / max(neumann["rhs_abs_mean"], 1e-300)) if n else 0.0


def _fetch(comm, part, u, index):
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


def _owned_values(comm, part, u, links):
    """``sum_k scale_k * u[link_k] + offset`` for every owned particle (links may point to other ranks).

    Collective: the unknowns a rank needs from others are fetched from their owners.
    """
    values = _fetch(comm, part, u, links.link)
    return links.offset + np.bincount(links.term_particle(), weights=links.scale * values, minlength=len(links))


def _on_rows(arrays, rows, n):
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


@_searching
def evaluate_operators(comm, case, timer):
    """The ``task = "operators"`` run: apply SPH operators to a field, measure their errors.

    Collective.  The field ``operators.field`` is evaluated at every held particle (boundary
    particles included, so they act as dummy particles carrying the field); its exact gradient
    and Laplacian come from automatic differentiation of the expression.  Each operator's error
    is relative to its exact result (absolute where that vanishes everywhere, e.g. the gradient
    of a constant), over the owned interior particles.
    """
    from . import operators
    field = compile_expression(case["operators"]["field"], "operators.field")
    # Boundary particles carry the field itself (it plays the role of the exact solution).
    d = build_particles(comm, case, timer, exact=field)
    part, held = d["part"], d["held"]
    owned = part.particles
    rows = np.flatnonzero(part.unknown >= 0)
    names = case["operators"]["apply"]
    with timer.stage("operators"):
        value, gradient, lap = _finite_field(comm, field, held)
        results, sums, singular = operators.evaluate(held, rows, d["kernel"], d["h"], case["sph"], names,
                                                     value, gradient)
    with timer.stage("errors"):
        exact = {"value": value[rows], "gradient": gradient[rows], "laplacian": lap[rows]}
        vol = owned.volume[rows]
        report, arrays = {}, {}
        for name in names:
            target = exact[operators.REGISTRY[name].exact]
            report[name] = _error_keys(relative_errors(comm, results[name], target, vol))
            arrays[name] = results[name]
            arrays[f"{name}_error"] = results[name] - target
        n_singular = comm.allreduce(int(singular.sum()))
        if "grad_renormalized" in report:
            report["grad_renormalized"]["singular_fallback"] = n_singular
    per, diag = consistency_diagnostics(comm, case, d, timer, sums=sums)
    arrays.update(per)
    arrays["singular_moments"] = singular.astype(np.int8)
    fields = {"points": owned.x,
              "arrays": {**_on_rows(arrays, rows, len(owned)),
                         "field": value[:len(owned)],
                         "rank": np.full(len(owned), comm.Get_rank(), dtype=np.int32),
                         "kind": owned.kind.astype(np.int32), "global_id": owned.gid,
                         "volume": owned.volume}}
    out = {"n_particles": part.n_global,
           "n_boundary_particles": comm.allreduce(int(np.sum(owned.kind != INTERIOR))),
           "h": d["h"], "dx": d["lattice"].spacing, "boundary_layers": list(d["layers"]),
           "kernel": {"name": d["kernel"].name, "support": d["kernel"].support},
           "operators": report, **diag}
    return fields, out


def solve_fd_case(comm, case, timer):
    """The finite-difference reference solve of the same size.  Collective."""
    from .fd import solve_fd
    r = solve_fd(comm, case, timer)
    n = len(r["u"])
    fields = {"points": r["points"],
              "arrays": {"u": r["u"], "u_exact": r["u_exact"], "error": r["u"] - r["u_exact"],
                         "rank": np.full(n, comm.Get_rank(), dtype=np.int32),
                         "kind": np.zeros(n, dtype=np.int32), "global_id": r["global_id"],
                         "volume": r["volume"]}}
    return fields, {"n_particles": r["n_unknowns"], "nnz": r["nnz"], "ksp": r["ksp"],
                    "error": _error_keys(r["errors"])}


def _error_keys(errors):
    return {"l2": errors["l2"], "linf": errors["linf"], "relative": errors["relative"]}


def _minmeanmax(comm, values):
    values = np.asarray(values)
    n = comm.allreduce(len(values))
    s = comm.allreduce(float(values.sum()))
    lo = comm.allreduce(float(values.min()) if len(values) else np.inf, op=MPI.MIN)
    hi = comm.allreduce(float(values.max()) if len(values) else -np.inf, op=MPI.MAX)
    return {"min": lo, "mean": s / max(n, 1), "max": hi}


def peak_memory(comm, n_unknowns):
    """Peak resident memory per rank and in all (ru_maxrss).  Collective."""
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    per_rank = comm.allgather(int(rss))
    return {"peak_rss_bytes_per_rank": per_rank, "peak_rss_bytes_total": sum(per_rank),
            "bytes_per_unknown": sum(per_rank) / max(n_unknowns, 1)}


def versions():
    import scipy
    from . import solver
    v = {"sphpoisson": __version__, "python": platform.python_version(), "numpy": np.__version__,
         "scipy": scipy.__version__, "mpi4py": __import__("mpi4py").__version__,
         "mpi": MPI.Get_library_version().splitlines()[0].strip()}
    v.update(solver.versions())
    return v


def _header(comm, case):
    """The line a run starts with: what is solved, how, on how many ranks."""
    n = case["particles"]["n"]
    what = f"{case['domain']['dim']}D {case['domain']['shape']}, lattice {' x '.join(map(str, n))}"
    if case["particles"]["file"]:
        sph = case["sph"]
        what = f"{case['domain']['dim']}D particles of {case['particles']['file']}"
        how = (f"{sph['kernel']} " + (f"h {sph['h']:g}" if sph["h"] else f"h/dx {sph['h_over_dx']:g}")
               + f", {sph['laplacian']}, given boundary particles")
    elif case["method"] == "fd":
        how = "finite differences"
    else:
        sph, p = case["sph"], case["particles"]
        how = (f"{p['distribution']}{' eta ' + format(p['eta'], 'g') if p['distribution'] == 'perturbed' else ''}, "
               f"{sph['kernel']} h/dx {sph['h_over_dx']:g}, {sph['laplacian']}, {case['boundary']['method']} boundary")
    return f"sphpoisson {__version__} {case['task']} '{case['name']}' on {comm.Get_size()} rank(s): {what}; {how}"


def _finish_summary(comm, case, summary, timer, stages, t_start, argv, files, output_dir):
    """Add the timings (worst over ranks), memory, versions and the case to ``summary``.  Collective."""
    from . import resources, solver
    local = np.array([timer.seconds.get(k, 0.0) for k in stages])
    worst = np.empty_like(local)
    comm.Allreduce(local, worst, op=MPI.MAX)
    timings = dict(zip(stages, worst.tolist()))
    timings["total"] = comm.allreduce(time.perf_counter() - t_start, op=MPI.MAX)
    memory = peak_memory(comm, summary["n_particles"])
    if not case["particles"]["file"]:        # the estimate counts a lattice; a scene's size is its file's
        memory["estimate_bytes"] = resources.estimate_bytes(case, comm.Get_size())
    summary.update({
        "timings": timings, "memory": memory, "versions": versions(), "petsc_options": solver.options_used(),
        "command": argv if argv is not None else sys.argv,
        "host": platform.node(), "files": files, "log": "run.log" if files else None,
        "output_dir": output_dir, "case": case,
    })


def _petsc_log_view(comm, directory):
    """PETSc's ``-log_view`` report of the run so far, as text on rank 0 (None elsewhere), when
    the user asked for it.  Collective."""
    from petsc4py import PETSc
    if not PETSc.Options().hasName("log_view"):
        return None
    path = os.path.join(str(directory), ".log_view.txt")
    viewer = PETSc.Viewer().createASCII(path, comm=comm)
    PETSc.Log.view(viewer)
    viewer.destroy()
    comm.Barrier()
    text = None
    if comm.Get_rank() == 0:
        with open(path) as f:
            text = f.read()
        os.unlink(path)
    return text


def run(comm, case, out_dir=None, argv=None, t_start=None, progress=None):
    """Run one case end to end and write its output directory; return the summary.

    Collective.  The output directory is staged and appears complete or not at all.  A solver
    that did not converge still gets its summary and fields written; the caller maps
    ``summary["ksp"]["converged"] == False`` to exit status 3.  ``progress``
    (:class:`~sphpoisson.console.Progress`) shows the stages as they run; without it they are
    only kept for the run's log, ``run.log``: those lines, the summary lines and, when the PETSc
    option ``-log_view`` is given, PETSc's performance report.
    """
    return run_case(comm, case, out_dir, argv, t_start, progress)[0]


def run_case(comm, case, out_dir=None, argv=None, t_start=None, progress=None, write=True, scene_rows=None):
    """:func:`run`, returning ``(summary, fields)``: the owned particles' points and arrays.

    Collective.  ``write=False`` writes no file (the summary's ``files`` is empty and its
    ``output_dir`` None); ``scene_rows`` are a scene's arrays given by the Python API
    (:mod:`sphpoisson.api`) instead of ``particles.file``.
    """
    from .console import Progress
    progress = Progress(comm, show=False) if progress is None else progress
    with progress:
        return _run(comm, case, out_dir, argv, t_start, progress, write, scene_rows)


def _run(comm, case, out_dir, argv, t_start, progress, write=True, scene_rows=None):
    from . import output
    from .console import format_summary, warning_lines
    timer = StageTimer()
    t_start = time.perf_counter() if t_start is None else t_start
    final_dir = out_dir or case["output"]["dir"]
    progress.line(_header(comm, case))
    if case["method"] == "fd":
        fields, result = solve_fd_case(comm, case, timer)
        stages = FD_STAGES
    elif case["task"] == "operators":
        fields, result = evaluate_operators(comm, case, timer)
        stages = OPERATOR_STAGES
    else:
        fields, result = solve_sph(comm, case, timer, scene_rows=scene_rows)
        stages = SPH_STAGES
    summary = {"name": case["name"], "method": case["method"], "task": case["task"],
               "ranks": comm.Get_size(), **result}
    if not write:
        _finish_summary(comm, case, summary, timer, stages, t_start, argv, [], None)
        return summary, fields
    with output.staged_output(comm, final_dir) as stage_dir:
        files = []
        t_out = time.perf_counter()
        progress.stage_started("output")
        if case["output"]["vtu"]:
            output.write_pvtu(comm, str(stage_dir), "solution", fields["points"], fields["arrays"],
                              compression=case["output"]["compression"])
            files = ["solution.pvtu", "solution.pvd", "solution/"]
            if {"u", "error"} <= set(fields["arrays"]):
                if comm.Get_rank() == 0:
                    output.write_paraview_state(os.path.join(str(stage_dir), "view.py"), final_dir,
                                                case["domain"]["dim"])
                files.append("view.py")
        # "output" in the summary: the field files (the summary itself is written after).
        timer.seconds["output"] = time.perf_counter() - t_out
        progress.stage_done("output", timer.seconds["output"])
        _finish_summary(comm, case, summary, timer, stages, t_start, argv, files + ["run.log", "summary.json"],
                        os.path.abspath(final_dir))
        log_view = _petsc_log_view(comm, stage_dir)
        if comm.Get_rank() == 0:
            log = progress.lines + format_summary(summary) + warning_lines(summary)
            if log_view:
                log += ["", "PETSc -log_view:", log_view.rstrip("\n")]
            output.atomic_write_text(os.path.join(str(stage_dir), "run.log"), "\n".join(log) + "\n")
            output.atomic_write_json(os.path.join(str(stage_dir), "summary.json"), summary)
    return summary, fields
