"""The SPH solve: the discretisation's rows into PETSc, the KSP solve, the errors, the fields.

:func:`solve_sph` reads as its steps; the helpers below it keep the memory peak low: the
diagnostics that need the held particles, the singular-system handling, the held particles
released, the matrix made (our rows freed as PETSc takes them), the solve, PETSc's objects
destroyed, then the errors, the output arrays and the summary.
"""

from dataclasses import dataclass

import numpy as np

from .. import boundary, laplacians, resources, solver
from ..assembly import drop_small_entries, row_diagonal
from ..diagnostics import relative_errors
from . import singular
from .diagnose import consistency_diagnostics
from .discretise import discretise_sph
from .particles import searching
from .trust import stability_warnings
from .results import error_keys, min_mean_max, on_rows, owned_values, particle_arrays, particle_set_summary

#: Fraction of rows above which the MCG fallback of a corrected Laplacian is reported.
FALLBACK_WARN = 0.01


@searching
def solve_sph(comm, case, timer, scene_rows=None):
    """Discretise and solve an SPH case.  Collective.  Returns (fields, summary-part).

    Without an exact solution (``problem.exact``) there are no error norms (``error`` is None,
    no ``u_exact``/``error`` arrays); the residual and the diagnostics stay.
    """
    form = laplacians.get(case["sph"]["laplacian"])
    # 1. The particles, their partition and halo, the boundary and the rows of the matrix.
    disc = discretise_sph(comm, case, timer, scene_rows=scene_rows, upper_if_symmetric=_upper_rows(case, form))
    diagnostics = _Diagnostics(comm, case, disc, timer)
    diagnostics.now()
    case, choice = solver_choice(case, disc)
    # 2. A system defined up to a constant (pure Neumann or periodic data).
    pure = _PureNeumann.of(comm, disc)
    owned_links = _release_held(disc)
    # 3. PETSc's system.
    with timer.stage("assembly"):
        problem, pc = _linear_problem(comm, case, form, disc, pure)
    diagnostics.late()
    resources.release_freed_memory()      # what the stages before freed, before hypre's hierarchy
    # 4. The solve.
    with problem:
        u, info = problem.solve(case["solver"], prefix="sph_",
                                amg_defaults=solver.amg_table(case, form, disc.system.symmetric,
                                                              disc.particles.part.particles.x.shape[1]))
    info.update(pc.info, choice=choice)
    timer.seconds["ksp_setup"] = info.pop("setup_seconds")
    timer.seconds["ksp_solve"] = info.pop("solve_seconds")
    resources.release_freed_memory()      # hypre's matrix and hierarchy, before the output's arrays
    # 5. The errors and the results.
    with timer.stage("errors"):
        u, u_exact, errors = _errors(comm, disc, u, pure.dropped, pure.compatibility)
        u_all = owned_values(comm, disc.particles.part, u, owned_links)
    fields = _fields(comm, case, disc, u_all, u_exact, diagnostics.fields)
    out = _summary(comm, case, disc, pc.local_nnz, info, errors, pure.compatibility, diagnostics.summary)
    out["ksp"]["pc_nnz"] = out["nnz"] if pc.nnz is None else pc.nnz      # None: built from the matrix itself
    out["warnings"] = sph_warnings(comm, case, disc.particles, disc.system.neighbours, out)
    return fields, out


def solver_choice(case, disc):
    """The case with ``solver.pc_type = "auto"`` resolved from the rows' stability measures
    (:func:`~sphpoisson.solver.choose_pc`), and the reason for a choice other than BoomerAMG's
    defaults (None).  Rows kept as an upper triangle (a symmetric matrix, whose rows are never
    weak) and a preconditioner asked of the MCG companion (``solver.pc_matrix = "mcg"``) keep
    BoomerAMG.  Not collective."""
    if disc.system.upper or solver.pc_from_companion(case):
        return case, None
    part = disc.particles.part
    chosen, why = solver.choose_pc(case["solver"], disc.stability, part.n_global, part.particles.x.shape[1])
    return {**case, "solver": chosen}, why


def _upper_rows(case, form):
    """Whether a symmetric matrix is assembled as its upper triangle: where its preconditioner is
    built from a filtered copy (the operator is then multiplied as U + U^T - D; the memory peak of
    3D runs)."""
    return solver.pc_drop(case, form, True, case["domain"]["dim"]) > 0


class _Diagnostics:
    """The consistency diagnostics of the rows' moment sums, taken before the held particles go
    or, for moments that carry everything (the nearest neighbour too), once the matrix is in
    PETSc and the held particles are gone: their temporaries then never stand on top of our rows
    (the memory peak of a 3D run).  Collective."""

    def __init__(self, comm, case, disc, timer):
        self.comm, self.case, self.disc, self.timer = comm, case, disc, timer
        moments = disc.system.moments
        self.wanted = bool(case["diagnostics"]["consistency"])
        self.wait = self.wanted and moments is not None and "nearest" in moments
        self.fields, self.summary = {}, {}

    def now(self):
        """Take them now unless they wait."""
        if self.wanted and not self.wait:
            self._take()

    def late(self):
        """Take them now if they waited."""
        if self.wait:
            self._take()

    def _take(self):
        s = self.disc.system
        self.fields, self.summary = consistency_diagnostics(self.comm, self.case, self.disc.particles, self.timer,
                                                            sums=s.moments)
        s.moments = None


@dataclass
class _PureNeumann:
    """A system without a Dirichlet part, defined up to a constant: its data's compatibility
    (None for a system that is not) and, for a matrix that is not symmetric, the equation of
    unknown 0 dropped for ``u_0 = 0`` (None: the constants are the null space instead)."""

    compatibility: dict = None
    dropped: tuple = None

    @property
    def nullspace_wanted(self):
        return self.compatibility is not None and self.dropped is None

    @classmethod
    def of(cls, comm, disc):
        """Collective."""
        if not disc.particles.conditions.pure_neumann:
            return cls()
        s = disc.system
        neumann = singular.compatibility(comm, disc)
        return cls(neumann, singular.pin_unknown_zero(disc.particles.part, s) if not s.symmetric else None)


def _release_held(disc):
    """Free the held particles and their halo before the matrix and the AMG hierarchy are built
    (the memory peak); returns the owned particles' links, a copy."""
    particles = disc.particles
    owned_links = particles.held.links.take(np.arange(len(particles.part.particles)))
    particles.release_held()
    resources.release_freed_memory()      # their pages, inside the heap, would stay resident
    return owned_links


@dataclass
class _Preconditioner:
    """What the summary records of the matrix the preconditioner is built from."""

    info: dict
    nnz: int
    local_nnz: int


def _linear_problem(comm, case, form, disc, pure):
    """The :class:`~sphpoisson.solver.LinearProblem` of the rows, and what the summary records
    of its preconditioner (:class:`_Preconditioner`).  Collective.  The rows' arrays are let go
    as PETSc takes them."""
    s, part = disc.system, disc.particles.part
    local_nnz = s.nnz
    companion_pc = solver.pc_from_companion(case)
    drop = solver.pc_drop(case, form, s.symmetric, case["domain"]["dim"])
    companion, disc.companion = disc.companion, None
    A, b, P, pc_nnz = _petsc_system(comm, case, part, s, 0.0 if companion is not None else drop, companion)
    del companion
    nullspace = solver.constant_nullspace(comm) if pure.nullspace_wanted else None
    problem = solver.LinearProblem(comm, A, b, s.symmetric, preconditioner=P, nullspace=nullspace)
    info = {"pc_drop": 0.0 if companion_pc else drop, "pc_matrix": "mcg" if companion_pc else "matrix"}
    return problem, _Preconditioner(info, pc_nnz, local_nnz)


def _petsc_system(comm, case, part, s, drop=0.0, companion=None):
    """PETSc's matrix, right-hand side and preconditioner matrix of the rows ``s``, whose CSR
    arrays are then let go (PETSc holds its own copy: ours are freed before hypre builds its
    hierarchy).  Returns ``(A, b, P, pc_nnz)``: ``P`` is None unless ``drop > 0``, when it is
    the copy of the rows without their small entries (:func:`~sphpoisson.assembly.small_entries.drop_small_entries`)
    that the preconditioner is built from, and ``pc_nnz`` the global entries of the matrix the
    preconditioner is built from.  Rows that are the upper triangle of a symmetric matrix
    (``s.upper``) give that copy through :func:`~sphpoisson.solver.filtered_from_upper` and an
    ``A`` that keeps them (:func:`~sphpoisson.solver.create_upper_matrix`).  ``companion``: rows
    (:func:`~sphpoisson.pipeline.discretise._companion_rows`) that ``P`` is made of instead, their
    arrays handed over as those of ``s``.  Collective."""
    # With hypre on several ranks our rows stream into hypre's matrix, ours shrinking as
    # they go: one copy of the matrix at a time, where an AIJ matrix converted for hypre
    # makes two (the memory peak of a 3D run).  The AIJ matrix serves the other cases, and
    # the operator of a solve whose preconditioner has a matrix of its own (only multiplied).
    to_hypre = solver.hypre_matrix_wanted(comm, case["solver"])
    engine = case["sph"]["engine"]
    A, P, pc_nnz = None, None, None
    with solver.Owned() as own:          # on an error, what was made goes
        if companion is not None:
            pc_nnz = comm.allreduce(int(companion.indptr[-1]))
            P = own(solver.create_matrix(comm, part.n_local, part.n_global, companion.indptr, companion.indices,
                                         companion.data, consume=True))
            companion.indptr = companion.indices = companion.data = None
        elif drop > 0:
            if s.upper:
                # The filtered copy's whole rows from the triangle, then the operator on the
                # triangle's own arrays, then hypre's copy: never two copies of the triangle.
                diagonal = row_diagonal(s.indptr, s.indices, s.data, part.row0, engine=engine)
                scales = solver.column_scales(comm, part.n_local, part.n_global, s.indices, diagonal)
                rows = solver.filtered_from_upper(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data,
                                                  drop, scales, engine=engine)
                del scales, diagonal
                A = own(solver.create_upper_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data))
                s.indptr = s.indices = s.data = None
            else:                     # not symmetric (a symmetric matrix with a drop is assembled upper)
                rows = drop_small_entries(s.indptr, s.indices, s.data, part.row0, drop, engine=engine)
            resources.release_freed_memory()
            pc_nnz = comm.allreduce(int(rows[0][-1]))
            # The copy streams into hypre where its memory matters (the upper triangle's, the peak
            # of a 3D run); otherwise an AIJ matrix on our arrays is as small and no slower
            # (docs/dev/performance.md).
            P = own(solver.create_hypre_matrix(comm, part.n_local, part.n_global, *rows, norms=False)
                    if to_hypre and s.upper
                    else solver.create_matrix(comm, part.n_local, part.n_global, *rows, consume=True))
            del rows
            resources.release_freed_memory()
        if A is None and to_hypre and P is None:
            A = own(solver.create_hypre_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data,
                                               symmetric=s.symmetric))
        elif A is None:
            A = own(solver.create_matrix(comm, part.n_local, part.n_global, s.indptr, s.indices, s.data,
                                         symmetric=s.symmetric, consume=True, norms=True))
        b = own(solver.vector(comm, s.rhs, part.n_global))
        s.indptr = s.indices = s.data = None
        return own.release(A), own.release(b), own.release(P), pc_nnz


def _errors(comm, disc, u, dropped, neumann, u_exact=None):
    """The solution fixed where it is defined up to a constant, the exact solution at the owned
    particles (None without one) and the error norms (None without one).  Collective.

    A dropped equation's residual and the mean shift go into ``neumann``.  ``u_exact``: the
    exact solution at the owned particles where the caller has it (else the problem's).
    """
    part, rows, exact = disc.particles.part, disc.rows, disc.problem.exact
    owned = part.particles
    if u_exact is None and exact is not None:
        u_exact = exact.at(owned.x)
    exact = u_exact
    vol = owned.volume[rows]
    if dropped is not None:
        neumann["dropped_equation_residual_relative"] = singular.dropped_residual(comm, part, u, dropped, neumann)
    if neumann is not None:
        # Defined up to a constant: compare zero-mean (volume-weighted) solutions (zero mean
        # itself without an exact solution).
        shift = singular.zero_mean_shift(comm, u, vol, u_exact[rows] if exact is not None else None)
        u = u + shift
        neumann["mean_shift"] = float(shift)
    errors = relative_errors(comm, u, u_exact[rows], vol) if exact is not None else None
    return u, u_exact, errors


def _fields(comm, case, disc, u_all, u_exact, diag_fields, source_rows=None):
    """The output arrays of the owned particles (``source_rows``: the source at the rows, where
    the caller has it)."""
    owned, rows, s = disc.particles.part.particles, disc.rows, disc.system
    if case["particles"]["file"] and source_rows is None:
        source_rows = disc.problem.source.at(owned.x[rows])
    neigh = np.zeros(len(owned), dtype=np.int32)
    neigh[rows] = s.neighbours
    return {
        "points": owned.x,
        "arrays": {"u": u_all,
                   **({"u_exact": u_exact, "error": u_all - u_exact} if u_exact is not None else {}),
                   **({"source": on_rows({"f": source_rows}, rows, len(owned))["f"]}
                      if case["particles"]["file"] else {}),
                   **particle_arrays(comm, owned.kind.astype(np.int32), owned.gid, owned.volume),
                   "neighbours": neigh,
                   **on_rows({**diag_fields, "laplacian_fallback": disc.fallback_rows.astype(np.int8)},
                             rows, len(owned))},
    }


def partition_summary(comm, particles):
    """The summary's ``partition``: per rank the unknowns (rows) and particles it owns, the halo
    copies it received and the wall-layer and image particles it holds, and the rows'
    imbalance (max over mean).  Collective."""
    p = particles.part
    per_rank = np.array(comm.allgather((p.n_local, len(p.particles), particles.n_halo,
                                        particles.n_layer + particles.n_images)), dtype=np.int64).T
    loads, owned, halo, layer = (v.tolist() for v in per_rank)
    return {"unknowns_per_rank": loads,
            "imbalance": max(loads) / (sum(loads) / len(loads)) if sum(loads) else 1.0,
            "halo_copies": int(sum(halo)), "owned_per_rank": owned, "halo_per_rank": halo, "layer_per_rank": layer}


def _summary(comm, case, disc, local_nnz, info, errors, neumann, diag_summary):
    """The SPH solve's part of the summary.  Collective."""
    particles, s = disc.particles, disc.system
    return {
        **particle_set_summary(comm, particles),
        "nnz": comm.allreduce(local_nnz), "neighbours": min_mean_max(comm, s.neighbours), "ksp": info,
        "error": error_keys(errors) if errors else None,
        "exact_solution": disc.problem.exact is not None,
        "laplacian": _laplacian_summary(comm, case, disc),
        "stability": disc.stability,
        "partition": partition_summary(comm, particles),
        "boundary": {"method": case["boundary"]["method"],
                     "shape": "file" if case["particles"]["file"] else case["domain"]["shape"],
                     "images": comm.allreduce(particles.n_images), "symmetric": s.symmetric,
                     "pure_neumann": bool(neumann is not None), **({"compatibility": neumann} if neumann else {})},
        **diag_summary,
    }


def _gmls_hint(case):
    """What a gmls run whose rows fall back should change: its support."""
    from ..case.resolve import default_h_over_dx
    sph = case["sph"]
    if sph["h"]:
        return "; a larger sph.h gives its rows more neighbours"
    return (f"; its rows need more neighbours: sph.h_over_dx = {sph['h_over_dx']:g}, the default for "
            f"sph.order = {sph['order']} is {default_h_over_dx(case):g}")


def _laplacian_summary(comm, case, disc):
    """The form, its fallback rows and, for a form of an order (``gmls``), the order and the
    rows' conditioning figures (finite ones: a fallback row has none; None when every row fell
    back).  Collective."""
    out = {"form": case["sph"]["laplacian"], "fallback_rows": comm.allreduce(int(disc.fallback_rows.sum()))}
    if disc.row_condition is not None:
        cond = np.asarray(disc.row_condition)
        out["order"] = case["sph"]["order"]
        finite = cond[np.isfinite(cond)]
        fitted = comm.allreduce(len(finite))
        out["condition"] = min_mean_max(comm, finite) if fitted else None
    return out


def sph_warnings(comm, case, particles, row_neighbours, result):
    """Conditions under which a run succeeds but its error may not mean what it seems.  Collective.

    * a corrected Laplacian fell back to MCG on more than 1 % of the rows;
    * rows whose support holds fewer neighbours than the second-order Taylor monomials
      (``dim + dim (dim + 1) / 2``: 2 in 1D, 5 in 2D, 9 in 3D), below which no Laplacian can be
      consistent there;
    * a lattice too small for any particle's support to lie inside the domain
      (``n < 2 support h/dx + 1`` on some axis): every row is a boundary row;
    * a lattice whose cells are not square (sides differing by more than 1 %: ``particles.n`` not
      in proportion to the box, e.g. a mesh's bounding box);
    * a treatment of wall particles on the walls (its spec's ``on_wall``: ``ghost1``, ``ghost12``)
      with a pair form on Neumann walls;
    * and those of :func:`~sphpoisson.pipeline.trust.stability_warnings`.

    ``particles`` is the :class:`~sphpoisson.particle_set.ParticleSet` of the solve.
    """
    dim = particles.lattice.dim
    warnings = []
    n_rows = result["n_particles"]
    fallback = result["laplacian"]["fallback_rows"]
    if n_rows and fallback > FALLBACK_WARN * n_rows:
        warnings.append(f"sph.laplacian = {case['sph']['laplacian']!r} fell back to MCG on {fallback} of "
                        f"{n_rows} rows ({100 * fallback / n_rows:.0f} %): the solve is mostly MCG's"
                        + (_gmls_hint(case) if case["sph"]["laplacian"] == "gmls" else ""))
    need = dim + dim * (dim + 1) // 2
    few = comm.allreduce(int(np.sum(np.asarray(row_neighbours) < need)))
    if few:
        sph = case["sph"]
        setting = f"sph.h = {sph['h']:g}" if sph["h"] else f"sph.h_over_dx = {sph['h_over_dx']:g}"
        warnings.append(f"{few} of {n_rows} rows have fewer than {need} neighbours ({setting}): their "
                        f"Laplacian cannot be consistent")
    reach = particles.kernel.support * case["sph"]["h_over_dx"]
    if not case["particles"]["file"]:
        dx = np.asarray(particles.lattice.dx, dtype=float)
        if dx.max() > 1.01 * dx.min():
            sides = np.asarray(case["domain"]["box"], dtype=float) @ np.array([-1.0, 1.0])
            square = np.maximum(1, np.round(sides / dx.min())).astype(int).tolist()
            warnings.append(f"particles.n = {case['particles']['n']} over domain.box gives cells of "
                            f"{' x '.join(format(d, '.3g') for d in dx)}, not square: the kernel is isotropic, so "
                            f"the error is the coarser spacing's; particles.n = {square} gives square cells")
    cond = particles.conditions
    neumann_walls = bool(np.any(cond.present & cond.neumann))
    if boundary.treatment(case).on_wall and neumann_walls and laplacians.kind(case["sph"]["laplacian"]) == "pair":
        warnings.append(f"boundary.method = {case['boundary']['method']!r} with the pair form sph.laplacian = "
                        f"{case['sph']['laplacian']!r} does not converge on Neumann walls whose flux is not zero (its "
                        f"wall layer carries no flux into the pair sums; measured: relative L2 0.38 at 16^2 to 0.44 "
                        f"at 128^2): use boundary.method = \"ghost2\" or \"dummy\", or a corrected form "
                        f"(\"fatehi_manzari\", \"gmls\")")
    if not case["particles"]["file"] and min(case["particles"]["n"]) < 2 * reach + 1:
        warnings.append(f"particles.n = {case['particles']['n']} is too small for the error to mean much: no "
                        f"particle's support ({reach:.2g} dx) lies inside the domain")
    return warnings + stability_warnings(case, result)
