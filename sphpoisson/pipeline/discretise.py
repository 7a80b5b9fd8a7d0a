"""The discretisation stage of an SPH solve: the problem's data at the particles and the rows.

:func:`discretise_sph` builds the particle set and assembles this rank's rows (CSR and
right-hand side) into a :class:`Discretisation`; the PETSc matrix is made from it by the solve
(:mod:`sphpoisson.pipeline.solve`), so that tests can inspect the rows.
"""

import dataclasses
import functools

import numpy as np
from mpi4py import MPI

from .. import boundary, solver
from ..assembly import upper_triangle
from ..assembly.stability import row_stability
from ..errors import CaseError
from ..expressions import compile_expression
from ..particles import INTERIOR
from ..timing import StageTimer
from .particles import build_particles, searching


@dataclasses.dataclass(frozen=True)
class Problem:
    """The data of ``lap(u) = f``: ``source`` (f) and ``exact`` (the exact solution, None if the
    case gives none), each an object with ``at(points)``: a compiled expression, or a scene's
    :class:`~sphpoisson.scene.PointField` at the owned particles."""

    source: object
    exact: object

    def with_fields(self, fields):
        """This problem with the entries a scene gives as fields (``{"source"|"exact": field}``)."""
        return dataclasses.replace(self, **fields) if fields else self


def compile_problem(case):
    """The case's :class:`Problem`, its expressions compiled once (None for those the task does
    not use, and for fields of a scene file, which :mod:`sphpoisson.scene` provides with the
    particles)."""
    return Problem(**{k: compile_expression(case["problem"][k], f"problem.{k}")
                      if isinstance(case["problem"][k], str) else None for k in ("exact", "source")})


@dataclasses.dataclass
class Discretisation:
    """What :func:`discretise_sph` returns: the particle set and this rank's rows.

    Attributes
    ----------
    particles : sphpoisson.particle_set.ParticleSet
    problem : Problem
        The source and the exact solution, a scene's fields included.
    rows : ndarray of int64
        The owned particles that are unknowns (rows), as indices into ``particles.part``.
    system : sphpoisson.assembly.Rows
        The rows in CSR form (global columns), the right-hand side, the neighbour counts and,
        when asked for, the kernel moments; ``symmetric`` says whether the matrix is.
    fallback_rows : ndarray of bool
        The rows where a corrected Laplacian fell back to MCG (all False for a pair form).
    row_condition : ndarray or None
        Each row's conditioning figure where the form computes one (``gmls``: the Frobenius
        condition of its least-squares system), else None.
    companion : sphpoisson.assembly.Rows or None
        With ``solver.pc_matrix = "mcg"``, the MCG rows of the same particles, support and
        boundary links, for the preconditioner to be built from; else None.
    rhs : RightHandSide or None
        For repeated solves, what the right-hand side is made of; else None.
    stability : dict
        The rows' distance from an M-matrix (:func:`~sphpoisson.assembly.stability.row_stability`).
    """

    particles: object
    problem: Problem
    rows: np.ndarray
    system: object
    fallback_rows: np.ndarray
    row_condition: object = None
    companion: object = None
    rhs: object = None
    stability: dict = None


def _assembly_form(case, particles, rows):
    """The case's Laplacian as the assembly takes it: ``(form, couplings)``.

    ``couplings`` are the weights of the boundary rows' couplings where the form has its own
    (the corrected forms), None for the pair weights.
    """
    from .. import laplacians
    held = particles.held.particles
    form = laplacians.assembly_form(case["sph"]["laplacian"], particles.kernel, particles.h, case["sph"])
    if case["boundary"]["neumann"] == "gmls" and hasattr(form, "constrain"):
        _flux_constraints(form, particles, held.x[rows])
    couplings = None if form.coupling_weights is None else functools.partial(form.coupling_weights, held, rows)
    return form, couplings


def _flux_constraints(form, particles, x):
    """Hand a form that fits its rows under the Neumann flux (``boundary.neumann = "gmls"``) each
    row's nearest wall point where that wall is a Neumann one within the support: the offset,
    the normal and the flux there (NaN offsets elsewhere).  A scene file has no wall geometry:
    its nearest Neumann (kind 2) particle stands for it."""
    reach = particles.kernel.support * particles.h
    if particles.walls is None:
        if particles.flux_points is None or not len(x):
            return
        from scipy.spatial import cKDTree
        wx, wn, wq = particles.flux_points
        if not len(wx):
            return
        dist, k = cKDTree(wx).query(x)
        offset, normal, flux = wx[k] - x, wn[k], wq[k].copy()
        near = dist <= reach
    else:
        cond = particles.conditions
        foot, normal, part = particles.walls.closest(x) if len(x) else (x, x, np.zeros(0, dtype=np.int64))
        offset = foot - x
        near = cond.neumann[part] & (np.linalg.norm(offset, axis=1) <= reach)
        flux = np.zeros(len(x))
        if near.any():
            flux[near] = cond.flux(part[near], foot[near], normal[near])
    offset[~near] = np.nan
    form.constrain(offset, normal, flux)


@searching
def discretise_sph(comm, case, timer, scene_rows=None, upper_if_symmetric=False, repeated=False):
    """Generate, partition and assemble the SPH system of a case.

    Collective.  Returns the :class:`Discretisation`; the matrix itself is created by the caller
    (:func:`~sphpoisson.pipeline.solve_sph`), so tests can inspect the rows.  ``scene_rows``: a
    scene's arrays (:func:`~sphpoisson.pipeline.build_particles`).  ``upper_if_symmetric``: where
    the matrix is symmetric, keep only its upper triangle (``system.upper``; half the memory of
    the rows, for a solve that builds its preconditioner from a filtered copy).  ``repeated``:
    for repeated solves, the particle set can be relinked to other data and the rows carry
    what their right-hand side is made of (``Discretisation.rhs``).
    """
    problem = compile_problem(case)
    particles = build_particles(comm, case, timer, exact=problem.exact, scene_rows=scene_rows, relinkable=repeated)
    return assemble_system(comm, case, timer, particles, problem.with_fields(particles.fields),
                           upper_if_symmetric, repeated)


def assemble_system(comm, case, timer, particles, problem, upper_if_symmetric=False, repeated=False):
    """The :class:`Discretisation` of a particle set: this rank's rows assembled.  Collective.

    The arguments are those of :func:`discretise_sph`, the particle set built
    (:func:`~sphpoisson.pipeline.build_particles`) and the problem with its fields.
    """
    from ..assembly import assemble_rows
    from ..boundary import rows as boundary_rows
    part, held, links = particles.part, particles.held.particles, particles.held.links
    kernel, h = particles.kernel, particles.h
    with timer.stage("assembly"):
        rows = np.flatnonzero(part.unknown >= 0)
        f = _finite_problem_data(comm, case, problem, particles)
        # The assembly takes every boundary particle as a known value (its offset); the boundary
        # rows stage then adds the couplings of those linked to unknowns (images, extrapolations).
        form, couplings = _assembly_form(case, particles, rows)
        column = np.where(held.kind == INTERIOR, links.own, -1)
        symmetric = form.symmetric and boundary.is_symmetric(case, particles.conditions, particles.domain)
        upper = upper_if_symmetric and symmetric
        sys_rows = assemble_rows(held, column, links.offset, rows, part.row0, part.n_global, kernel, h,
                                 case["sph"], f, form=form,
                                 moments=bool(case["diagnostics"]["consistency"]), engine=case["sph"]["engine"],
                                 upper=upper, boundary_coupling=repeated)
        fallback = form.fallback_rows
        sys_rows.indptr, sys_rows.indices, sys_rows.data = boundary_rows.add_couplings(
            sys_rows.indptr, sys_rows.indices, sys_rows.data, part.n_global, held, links, rows, kernel,
            h, case["sph"], weights=couplings)
        if upper:             # couplings go into both triangles: the upper one's are the matrix's
            sys_rows.indptr, sys_rows.indices, sys_rows.data = upper_triangle(
                sys_rows.indptr, sys_rows.indices, sys_rows.data, part.row0)
        stability = row_stability(comm, sys_rows.indptr, sys_rows.indices, sys_rows.data, part.row0, upper=upper)
        companion = None
        if solver.pc_from_companion(case):
            companion = _companion_rows(case, particles, column, rows, f)
    # Report the neighbour search on its own: the benchmark compares search + assembly with KSP;
    # the moment sums of the consistency diagnostics, taken in the same pass, count as theirs.
    timer.seconds["assembly"] -= sys_rows.search_seconds + sys_rows.moment_seconds
    timer.seconds["neighbours"] = sys_rows.search_seconds
    if sys_rows.moments is not None:
        timer.seconds["consistency"] = sys_rows.moment_seconds
    sys_rows.symmetric = symmetric
    rhs = None
    if repeated:
        rhs = RightHandSide(held.volume[rows], getattr(form, "source_divisor", None),
                            getattr(form, "flux_weight", None), sys_rows.boundary_coupling)
        sys_rows.boundary_coupling = None
    return Discretisation(particles=particles, problem=problem, rows=rows, system=sys_rows, fallback_rows=fallback,
                          row_condition=getattr(form, "row_condition", None), companion=companion, rhs=rhs,
                          stability=stability)


@dataclasses.dataclass
class RightHandSide:
    """What the rows' right-hand side is made of, for solves of other data on the same rows:
    ``rhs = -V (f / divisor - flux_weight q) + C @ offset``, with ``f`` the source at the rows,
    ``q`` the Neumann flux the rows' fits honour (``boundary.neumann = "gmls"``), ``offset`` the
    held particles' link offsets (their boundary values) and ``C`` the boundary coupling
    (:class:`~sphpoisson.assembly.engine.BoundaryCoupling`)."""

    volume: np.ndarray
    divisor: object
    flux_weight: object
    coupling: object

    def __call__(self, source, offset, flux=None):
        f = source if self.divisor is None else source / self.divisor
        if self.flux_weight is not None and flux is not None:
            f = f - self.flux_weight * flux
        return -self.volume * f + self.coupling @ offset


def _companion_rows(case, particles, column, rows, source):
    """The MCG rows of the case's particles and boundary links (``solver.pc_matrix = "mcg"``): the
    low-order matrix a preconditioner may be built from, over the same neighbours (a form whose
    search reaches beyond its rows' fits, ``gmls``, gives the smoothing length of its fits:
    ``companion_h``).  Not collective."""
    from .. import laplacians
    from ..assembly import assemble_rows
    from ..boundary import rows as boundary_rows
    part, held, links = particles.part, particles.held.particles, particles.held.links
    sph = {**case["sph"], "laplacian": "mcg"}
    assembler = laplacians.get(case["sph"]["laplacian"]).assembler
    h = particles.h
    if hasattr(assembler, "companion_h"):
        h = assembler.companion_h(h, held.x.shape[1])
    kernel = particles.kernel
    comp = assemble_rows(held, column, links.offset, rows, part.row0, part.n_global, kernel, h, sph, source,
                         form=laplacians.PairForm(kernel, h, sph), engine=case["sph"]["engine"])
    comp.indptr, comp.indices, comp.data = boundary_rows.add_couplings(
        comp.indptr, comp.indices, comp.data, part.n_global, held, links, rows, kernel, h, sph)
    return comp


def _finite_problem_data(comm, case, problem, particles):
    """The source at the rows; stops every rank with one message if it or the boundary data
    (``problem.exact``, condition values) is not finite at some particle.  Collective."""
    part, held, links = particles.part, particles.held.particles, particles.held.links
    rows = part.unknown >= 0
    x_rows = part.particles.x[rows]
    f = problem.source.at(x_rows)
    _require_finite(comm, "problem.source", part.particles.take(np.flatnonzero(rows)), f)
    given = any(c["value"] for c in case["boundary"]["conditions"].values())
    _require_finite(comm, "problem.exact" + (" or boundary.conditions" if given else ""), held, links.offset)
    return f


def finite_field(comm, field, held):
    """Value, gradient and Laplacian of an operators field at the held particles; stops every
    rank with one message where one is not finite.  Collective."""
    value, gradient, lap = field.derivatives(held.x)
    for what, a in (("value", value), ("gradient", gradient), ("Laplacian", lap)):
        _require_finite(comm, "operators.field" + ("" if what == "value" else f" ({what})"), held,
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
        finite_field(comm, field, build_particles(comm, case, timer, exact=field).held.particles)
    else:
        problem = compile_problem(case)
        particles = build_particles(comm, case, timer, exact=problem.exact)
        _finite_problem_data(comm, case, problem.with_fields(particles.fields), particles)


def _require_finite(comm, key, particles, values):
    """Stop every rank with one message if an expression is not finite at some of ``particles``
    (a :class:`~sphpoisson.particles.Particles`; ``values`` one per particle).  Collective.

    A particle held on several ranks (a halo copy, an image near two ranks' rows) counts once:
    the bad particles' ids are counted at the rank ``id mod size``.  The count and the example,
    the bad particle of the smallest id, do not depend on the rank count.
    """
    from ..partition import exchange
    bad = np.flatnonzero(~np.isfinite(values))
    size = comm.Get_size()
    gid = particles.gid[bad]
    got = exchange(comm, gid.view(np.float64)[:, None], (gid % size).astype(np.int64)) if size > 1 \
        else gid.view(np.float64)[:, None]
    total = comm.allreduce(len(np.unique(got[:, 0].view(np.int64))))
    if total:
        first = int(gid.min()) if len(gid) else np.iinfo(np.int64).max
        smallest = comm.allreduce(first, op=MPI.MIN)
        mine = bad[gid == smallest]
        where = tuple(np.round(particles.x[mine[0]], 6).tolist()) if len(mine) else None
        where = next(w for w in comm.allgather(where) if w is not None)
        raise CaseError(f"{key}: not a finite number at {total} particle(s), e.g. at {where}")
