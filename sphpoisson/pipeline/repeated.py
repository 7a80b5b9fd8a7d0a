"""Repeated solves on one particle set: what does not change kept between right-hand sides and
particle moves (the Python API's :class:`sphpoisson.Solver`, docs/guide/api.md).

:class:`RepeatedSolve` builds the particle set, its partition, halo and rows, PETSc's matrix and
the preconditioner once.  Then:

* :meth:`~RepeatedSolve.solve` of new data (source, boundary values, fluxes, exact solution) on
  the same particles needs no pair search, no matrix and no preconditioner setup: the
  right-hand side is linear in the data, ``rhs = -V f + C @ offset``, with the boundary coupling
  ``C`` kept from the assembly (:class:`~sphpoisson.pipeline.discretise.RightHandSide`) and the
  boundary particles' offsets relinked to the new data (``ParticleSet.relink``).
* :meth:`~RepeatedSolve.update` of a scene's particles that moved (same ids, same kinds) keeps
  the owners (while the halo stays within :data:`HALO_GROWTH` of its size at the partition),
  gathers the halo, links and assembles the rows again, and keeps the AMG hierarchy built from
  an earlier matrix (PETSc's reuse-preconditioner flag) until the iterations grow past
  :data:`REBUILD_ITERATIONS` times those after the build, or :data:`MAX_REUSE` updates.  The
  Krylov method multiplies the new matrix, so the solution is the new matrix's to the solver
  tolerance; a solve that does not converge on a reused preconditioner is redone on a fresh
  one.  Each result's summary says what was reused and why (``repeated``).

Every method is collective.
"""

import copy
import time

import numpy as np

from .. import laplacians, resources, solver
from ..errors import CaseError, guarded
from ..expressions import compile_expression
from ..timing import StageTimer
from . import singular
from .discretise import Problem, _flux_constraints, _require_finite, assemble_system, discretise_sph
from .driver import SPH_STAGES, _finish_summary, write_output
from .results import owned_values
from .solve import (_Diagnostics, _errors, _fields, _linear_problem, _PureNeumann, _summary, _upper_rows, solver_choice,
                    sph_warnings)

#: A solve on a reused preconditioner taking more than this times the iterations of the first
#: solve after its build (plus 2) has the next update rebuild it.
REBUILD_ITERATIONS = 1.5
#: Updates after which the preconditioner is rebuilt whatever the iterations.
MAX_REUSE = 10
#: The solve after an update starts from the previous solution, whose error is smooth: a residual
#: test stops it where its error is larger than a zero-start solve's, so its rtol is the case's
#: times this factor (measured at 1024^2: the L2 error 1.1e-8 from a converged solve's at the
#: case's rtol 1e-8, a fresh solve's 3.6e-10).
WARM_START_RTOL = 0.1
#: The halo outgrowing its size at the partition by this factor has the next update partition
#: the particles again (they moved away from their owners' neighbourhoods).
HALO_GROWTH = 1.5


class _Known:
    """Data the caller passed as arrays: stands where the problem's expression stands (the
    summary asks only whether there is an exact solution; the solve has the values)."""


class RepeatedSolve:
    """One particle set, its matrix and preconditioner, solved for any number of data.
    Collective.

    Parameters
    ----------
    comm : mpi4py communicator
    case : dict
        A resolved SPH case (``task = "solve"``); for a scene of arrays, its ``particles.file``
        is ``(arrays)`` and ``scene_rows`` holds them.
    scene_rows : sphpoisson.scene.Rows, optional
        The arrays of a scene given by the Python API; :meth:`update` moves them.
    """

    def __init__(self, comm, case, scene_rows=None, argv=None):
        if case["method"] != "sph" or case["task"] != "solve":
            raise CaseError("sphpoisson.Solver: repeated solves are of the SPH Poisson task (method = \"sph\", "
                            "task = \"solve\")")
        self.comm, self.case, self.scene_rows = comm, case, scene_rows
        self.argv = argv or ["sphpoisson.Solver"]
        self.form = laplacians.get(case["sph"]["laplacian"])
        self.krylov = self.nullspace = self.disc = None
        self.solves = self.updates = self.reuses = 0
        self.previous = None               # the last solution, the initial guess after an update
        self.moved = False                 # an update since the last solve
        self._given = set()                # the boundary data the last solve was given as arrays
        self.built_iterations = None       # of the first solve after the preconditioner's build
        self.last_iterations = None
        t0 = time.perf_counter()
        self._timer = StageTimer()
        self._reuse = {"preconditioner": "built", "why": "the first matrix", "partition": "new"}
        self._build(self._timer)
        self._pending = time.perf_counter() - t0       # work since the last solve, counted in the next one

    # -- the particle set, the rows, the matrix --------------------------------------------------

    def _build(self, timer):
        disc = discretise_sph(self.comm, self.case, timer, scene_rows=self.scene_rows,
                              upper_if_symmetric=_upper_rows(self.case, self.form), repeated=True)
        self.halo_at_partition = max(self.comm.allreduce(disc.particles.n_halo), 1)
        self._matrix(disc, timer, reuse=False)

    def _matrix(self, disc, timer, reuse):
        """PETSc's matrix of ``disc`` for the Krylov method (the preconditioner rebuilt unless
        ``reuse``), the diagnostics, the pure-Neumann handling.  Collective."""
        comm = self.comm
        if self.krylov is None:          # the solver is chosen once, from the first matrix
            self.solve_case, self.choice = solver_choice(self.case, disc)
        case = self.solve_case
        diagnostics = _Diagnostics(comm, case, disc, timer)
        diagnostics.now()
        pure = _PureNeumann.of(comm, disc)
        with timer.stage("assembly"):
            problem, pc = _linear_problem(comm, case, self.form, disc, pure)
        diagnostics.late()
        A, P, nullspace = problem.A, problem.preconditioner, problem.nullspace
        problem.b.destroy()
        problem.A = problem.preconditioner = problem.nullspace = problem.b = None
        resources.release_freed_memory()
        if self.krylov is None:
            self.nullspace = nullspace
            dim = disc.particles.part.particles.x.shape[1]
            self.krylov = solver.Krylov(comm, case["solver"], disc.system.symmetric, "sph_",
                                        solver.amg_table(case, self.form, disc.system.symmetric, dim), nullspace)
        elif nullspace is not None:
            nullspace.destroy()
        self.krylov.set_operator(A, P, reuse=reuse, own_matrix=True)
        self.disc, self.pure, self.pc, self.diagnostics = disc, pure, pc, diagnostics

    # -- solves ----------------------------------------------------------------------------------

    def solve(self, source=None, value=None, flux=None, exact=None, out_dir=None, progress=None):
        """Solve for new data on the particles as they are; return ``(summary, fields)`` as
        :func:`~sphpoisson.pipeline.run_case` does.  Collective.

        ``source`` and ``exact``: an expression in x, y, z, or (a scene of arrays) this rank's
        values in the order of its rows of the scene; None keeps the case's.  ``value`` and
        ``flux`` (a scene): this rank's Dirichlet values and Neumann fluxes, in the same order
        (None: ``exact`` there, as for a scene file).
        """
        comm, case, disc = self.comm, copy.deepcopy(self.case), self.disc
        # The summary's stages and total: this solve's, and the construction's or the update's
        # before it.
        timer, t_start = self._timer, time.perf_counter() - self._pending
        self._timer, self._pending = StageTimer(), 0.0
        part, rows = disc.particles.part, disc.rows
        owned = part.particles
        with timer.stage("boundary"):
            links, f, u_exact, flux_rows = self._data(case, source, value, flux, exact)
        with timer.stage("assembly"):
            _require_finite(comm, "problem.source", owned.take(rows), f)
            held = disc.particles.held
            _require_finite(comm, "problem.exact or the boundary values", held.particles, links.offset)
            rhs = disc.rhs(f, links.offset, flux_rows)
            disc.system.rhs = rhs
            compatibility, dropped = self._singular(f)
            b = solver.vector(comm, rhs, part.n_global)
        guess = self.previous if self.moved else None
        tighten = WARM_START_RTOL if guess is not None else 1.0
        self.moved = False
        try:
            u, info = self.krylov.solve(b, guess, tighten)
            if not info["converged"] and self._reuse["preconditioner"] == "reused":
                self.krylov.rebuild()
                self._reuse = {**self._reuse, "preconditioner": "rebuilt",
                               "why": f"the solve on the reused preconditioner did not converge "
                                      f"({info['reason_name']} after {info['iterations']} iterations)"}
                setup = self.krylov.setup_seconds
                u, info = self.krylov.solve(b, guess, tighten)
                info["setup_seconds"] = setup
                self.built_iterations = None
        finally:
            b.destroy()
        info.update(self.pc.info, choice=self.choice)
        timer.seconds["ksp_setup"] = timer.seconds.get("ksp_setup", 0.0) + info.pop("setup_seconds")
        timer.seconds["ksp_solve"] = info.pop("solve_seconds")
        self.previous = u.copy()
        self.last_iterations = info["iterations"]
        if self.built_iterations is None:
            self.built_iterations = info["iterations"]
        with timer.stage("errors"):
            u, u_exact, errors = _errors(comm, disc, u, dropped, compatibility, u_exact=u_exact)
            u_all = owned_values(comm, part, u, links.take(np.arange(len(owned))))
        fields = _fields(comm, case, disc, u_all, u_exact, self.diagnostics.fields, source_rows=f)
        out = _summary(comm, case, disc, self.pc.local_nnz, info, errors, compatibility, self.diagnostics.summary)
        out["ksp"]["pc_nnz"] = out["nnz"] if self.pc.nnz is None else self.pc.nnz
        out["warnings"] = sph_warnings(comm, case, disc.particles, disc.system.neighbours, out)
        self.solves += 1
        out["repeated"] = {"solve": self.solves, "update": self.updates, **self._reuse}
        self._reuse = {"preconditioner": "kept", "why": "the same matrix", "partition": "kept"}
        summary = {"name": case["name"], "method": case["method"], "task": case["task"],
                   "ranks": comm.Get_size(), **out}
        if out_dir is None:
            _finish_summary(comm, case, summary, timer, SPH_STAGES, t_start, self.argv, [], None)
        else:
            from ..console import Progress
            with (progress or Progress(comm, show=False)) as shown:
                write_output(comm, case, out_dir, summary, fields, timer, SPH_STAGES, t_start, self.argv, shown)
        return summary, fields

    def _data(self, case, source, value, flux, exact):
        """The held particles' links of the new data, the source at the rows, the exact solution
        at the owned particles (None without one) and the flux the rows' fits honour.  ``case``
        (a copy) gets the new problem entries.  Collective."""
        comm, disc = self.comm, self.disc
        particles = disc.particles
        owned, rows = particles.part.particles, disc.rows
        scene = particles.scene
        problem = case["problem"]
        source, exact, value, flux = guarded(comm, lambda: _given_data(scene, source, exact, value, flux))
        arrays = {}
        for role, given in (("source", source), ("exact", exact)):
            if isinstance(given, str):
                problem[role] = given
            elif given is not None:
                arrays[role] = given
                problem[role] = {"field": role}
        # The case's own fields (a scene file's arrays), where no new data replace them.
        fielded = {role for role in ("source", "exact") if isinstance(problem[role], dict)}
        expressions = {role: compile_expression(problem[role], f"problem.{role}")
                       for role in ("source", "exact") if isinstance(problem[role], str)}
        if scene is None:
            from .. import boundary
            cond = boundary.Conditions(case, particles.walls, expressions.get("exact"))
            links = particles.relink(cond)
            flux_points, conditions = None, cond
            particles.conditions = cond
        else:
            data = dict(scene.data)
            for role, given in (("value", value), ("flux", flux)):
                if given is not None:
                    data[role] = given
                elif role in self._given:
                    data.pop(role, None)   # the last solve's: this one's come from exact
            data.update(arrays)
            if "value" not in data and "exact" in fielded:
                data["value"] = data["exact"]
            scene.data = data
            links, flux_points = guarded(comm, lambda: particles.relink(scene, expressions.get("exact")))
            conditions = particles.conditions
        self._given = {r for r, g in (("value", value), ("flux", flux)) if g is not None}
        f = (scene.fetch(comm, owned.gid[rows], "source") if "source" in fielded
             else expressions["source"].at(owned.x[rows]))
        u_exact = None
        if "exact" in fielded:
            u_exact = scene.fetch(comm, owned.gid, "exact")
        elif "exact" in expressions:
            u_exact = expressions["exact"].at(owned.x)
        disc.problem = Problem(source=expressions.get("source", _Known()),
                               exact=expressions.get("exact", _Known() if u_exact is not None else None))
        held = particles.held
        if not (np.array_equal(links.link, held.links.link) and np.array_equal(links.scale, held.links.scale)):
            raise RuntimeError("sphpoisson.Solver: the boundary links of the new data differ from the matrix's")
        particles.held.links = links
        flux_rows = None
        if disc.rhs.flux_weight is not None:
            flux_rows = self._fluxes(particles, flux_points, conditions, owned.x[rows])
        return links, f, u_exact, flux_rows

    @staticmethod
    def _fluxes(particles, flux_points, conditions, x):
        """The Neumann flux the rows' fits honour (``boundary.neumann = "gmls"``)."""
        import dataclasses

        class Recorder:
            flux = None

            def constrain(self, foot, normal, flux):
                self.flux = flux

        recorder = Recorder()
        _flux_constraints(recorder, dataclasses.replace(particles, flux_points=flux_points, conditions=conditions), x)
        return recorder.flux

    def _singular(self, f):
        """The compatibility of pure Neumann data and the dropped equation of a pinned system,
        for the right-hand side now in the rows.  Collective."""
        pure, disc = self.pure, self.disc
        if pure.compatibility is None:
            return None, None
        compatibility = singular.compatibility(self.comm, disc, f)
        dropped = pure.dropped
        if dropped is not None:
            part, rhs = disc.particles.part, disc.system.rhs
            if part.row0 == 0 and part.n_local > 0:
                dropped = (dropped[0], dropped[1], float(rhs[0]))
                rhs[0] = 0.0
        return compatibility, dropped

    # -- particles that moved --------------------------------------------------------------------

    def update(self, points, volume=None):
        """The scene's particles moved: this rank's new positions (and volumes), in the order of
        its rows of the scene, the same particles and kinds.  Collective."""
        disc = self.disc
        if disc.particles.scene is None or self.scene_rows is None:
            raise CaseError("sphpoisson.Solver.update: particles that move are those of a Solver of arrays "
                            "(sphpoisson.Solver(points, volume, ...)); a case's lattice is regenerated, not moved")
        t0 = time.perf_counter()
        try:
            self._update(points, volume)
        finally:
            self._pending += time.perf_counter() - t0

    def _update(self, points, volume):
        from ..scene import build as scene_build
        comm, case, disc = self.comm, self.case, self.disc
        rows = self.scene_rows
        x = np.asarray(points, dtype=np.float64)
        guarded(comm, lambda: _check_moved(x, volume, rows))
        timer = self._timer
        self.updates += 1
        rows.x = x
        if volume is not None:
            rows.arrays["volume"] = np.asarray(volume, dtype=np.float64)
        grown = self.comm.allreduce(disc.particles.n_halo) > HALO_GROWTH * self.halo_at_partition
        self.moved, self.previous = not grown, None if grown else self.previous
        if grown:
            self._release_matrix_state()
            self._build(timer)
            self.reuses, self.built_iterations = 0, None
            self._reuse = {"preconditioner": "built", "partition": "new",
                           "why": f"the halo outgrew {HALO_GROWTH:g} times its size at the partition"}
            return
        reuse, why = self._reuse_rule()
        with searching_of(case):
            particles = scene_build.moved_particles(comm, case, timer, disc.particles, x,
                                                    None if volume is None else np.asarray(volume, dtype=np.float64))
            placeholder = Problem(source=compile_expression("0", "problem.source"), exact=None)
            new = assemble_system(comm, case, timer, particles, placeholder, _upper_rows(case, self.form), True)
        self._matrix(new, timer, reuse=reuse)
        self.reuses = self.reuses + 1 if reuse else 0
        if not reuse:
            self.built_iterations = None
        self._reuse = {"preconditioner": "reused" if reuse else "built", "why": why, "partition": "kept"}

    def _reuse_rule(self):
        """Whether the next matrix keeps the preconditioner, and why."""
        if self.last_iterations is None or self.built_iterations is None:
            return False, "no solve on the preconditioner yet"
        limit = REBUILD_ITERATIONS * self.built_iterations + 2
        if self.last_iterations > limit:
            return False, (f"the last solve took {self.last_iterations} iterations, more than {limit:g} "
                           f"({REBUILD_ITERATIONS:g} x {self.built_iterations} after the build + 2)")
        if self.reuses >= MAX_REUSE:
            return False, f"{MAX_REUSE} updates on one preconditioner"
        return True, (f"the last solve took {self.last_iterations} iterations (rebuilt past {limit:g}), "
                      f"update {self.reuses + 1} of at most {MAX_REUSE} on it")

    def _release_matrix_state(self):
        if self.krylov is not None:
            self.krylov.destroy()
            self.krylov = None
        if self.nullspace is not None:
            self.nullspace.destroy()
            self.nullspace = None

    def close(self):
        """Destroy the KSP, the matrices and the preconditioner.  Collective."""
        self._release_matrix_state()
        self.disc = None


def searching_of(case):
    """The case's neighbour search, as a context."""
    from .. import neighbours
    return neighbours.searching(case["sph"]["neighbour_search"])


def _check_moved(x, volume, rows):
    """Refuse new positions that are not the scene's rows moved.  Not collective (``guarded``)."""
    if x.shape != rows.x.shape:
        raise CaseError(f"points: update takes the new positions of this rank's {len(rows.x)} particles, shape "
                        f"{rows.x.shape}; got shape {x.shape}")
    if not np.isfinite(x).all():
        raise CaseError(f"points: not a finite position at {int(np.sum(~np.isfinite(x).all(axis=1)))} particle(s)")
    if volume is not None:
        v = np.asarray(volume, dtype=np.float64)
        if v.shape != (len(x),) or not (np.isfinite(v) & (v > 0)).all():
            raise CaseError(f"volume: update takes a positive finite volume for each of this rank's {len(x)} "
                            f"particles")


def _given_data(scene, source, exact, value, flux):
    """The data of a solve checked: expressions, or arrays of one value per row of the scene on
    this rank (``value`` and ``flux`` of a scene only).  Not collective (``guarded``)."""
    given = {"source": source, "exact": exact, "value": value, "flux": flux}
    for name, a in given.items():
        if scene is None and a is not None and (name in ("value", "flux") or not isinstance(a, str)):
            raise CaseError(f"{name}: a case's lattice takes {'an expression in x, y, z' if name in ('source', 'exact') else 'its boundary.conditions'}, "
                            "not an array (arrays are those of a Solver of arrays)")
        if name in ("value", "flux") and isinstance(a, str):
            raise CaseError(f"{name}: expected an array, one value per particle (an expression goes to exact)")
    n = len(scene.particles) if scene is not None else 0
    return [_rows_array(name, a, n) if a is not None and not isinstance(a, str) else a for name, a in given.items()]


def _rows_array(name, a, n):
    """``a`` as this rank's values at its ``n`` rows of the scene, or a CaseError.  Not collective
    (``guarded``)."""
    try:
        values = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise CaseError(f"{name}: expected numbers, one per particle, or an expression in x, y, z") from None
    if values.shape != (n,):
        raise CaseError(f"{name}: expected one value for each of this rank's {n} particles, got shape {values.shape}")
    return values
