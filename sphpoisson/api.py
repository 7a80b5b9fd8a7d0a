"""The Python API: solve a case, or a particle set held in arrays, inside the calling process.

::

    import sphpoisson
    result = sphpoisson.run("cases/scene_disk.toml")          # a case file, or a case dict
    result.summary["error"]["l2"], result["u"], result["global_id"]

    result = sphpoisson.solve(points, volume, source, kind=kind, value=value,
                              options={"sph.laplacian": "fatehi_manzari"})

Both are collective over ``comm`` (default ``MPI.COMM_WORLD``) and run the same pipeline as
``sphpoisson run``: the same case gives the same summary and solution.  Decisions:

* Nothing is written unless ``out_dir`` is given (then exactly what the command line writes);
  the summary of a run that wrote nothing has ``files == []`` and ``output_dir is None``.
* A solver that did not converge does not raise: ``result.summary["ksp"]["converged"]`` says so
  (the command line turns it into exit status 3).  A bad case or scene raises
  :class:`~sphpoisson.errors.CaseError` on every rank.
* The result holds the particles this rank owns after the partition, not those it passed in:
  ``result["global_id"]`` is the row of each in the file, or, for :func:`solve`, its position in
  the concatenation of every rank's input arrays in rank order.
"""

from dataclasses import dataclass

import numpy as np

from . import pipeline
from .case import apply_overrides, load_case, parse_override, resolve
from .errors import CaseError, guarded

__all__ = ["Result", "Solver", "run", "solve"]


@dataclass
class Result:
    """What a solve returns on each rank.

    Attributes
    ----------
    summary : dict
        The run's summary, as ``summary.json`` holds it (the same on every rank).
    points : ndarray (n, dim)
        Positions of the particles this rank owns (unknowns and boundary particles).
    arrays : dict of str -> ndarray
        Their point arrays, as the output files hold them: ``u``, ``kind``, ``global_id``,
        ``volume``, ``u_exact`` and ``error`` (with an exact solution), diagnostics...
    """

    summary: dict
    points: np.ndarray
    arrays: dict

    def __getitem__(self, name):
        return self.arrays[name]


def _comm(comm):
    if comm is not None:
        return comm
    from mpi4py import MPI
    return MPI.COMM_WORLD


def _execute(comm, case, out_dir, rows=None):
    guarded(comm, lambda: _check_solver_options(case))
    with _isolated():
        return _execute_isolated(comm, case, out_dir, rows)


def _execute_isolated(comm, case, out_dir, rows=None):
    if out_dir is not None:
        from .outdir import check_out_dir
        out_dir = guarded(comm, lambda: check_out_dir(out_dir, "run", "out_dir"))
    summary, fields = pipeline.run_case(comm, case, out_dir=out_dir, argv=["sphpoisson.run"],
                                        write=out_dir is not None, scene_rows=rows)
    dim = case["domain"]["dim"]
    return Result(summary, np.asarray(fields["points"])[:, :dim], fields["arrays"])


def run(case, comm=None, out_dir=None, overrides=()):
    """Solve a case, as ``sphpoisson run`` does.  Collective.

    Parameters
    ----------
    case : str, path-like or dict
        A case file (TOML), or a case table as a dict (what the TOML file would hold; a relative
        ``particles.file`` is then relative to the working directory).
    comm : mpi4py.MPI.Comm, optional
        Default ``MPI.COMM_WORLD``.
    out_dir : str, optional
        Write the run's output directory there; by default nothing is written.
    overrides : sequence of str or (key, value)
        ``--set`` overrides, e.g. ``["particles.n=[32,32]"]``.

    Returns
    -------
    Result
    """
    comm = _comm(comm)
    return _execute(comm, _resolved(comm, case, overrides), out_dir)


def _resolved(comm, case, overrides):
    """The resolved case of a case file or dict and its overrides (:func:`run`, :meth:`Solver.from_case`).  Collective."""
    if isinstance(case, dict):
        raw = apply_overrides(case, [parse_override(o) if isinstance(o, str) else o for o in overrides])
        resolved = guarded(comm, lambda: resolve(raw, name=str(raw.get("name", "case"))))
    else:
        resolved = guarded(comm, lambda: load_case(str(case), overrides))
    return resolved


def solve(points, volume, source, *, kind=None, value=None, flux=None, normal=None, exact=None,
          options=None, comm=None, out_dir=None):
    """Solve ``lap(u) = source`` on particles held in arrays (each rank passes its own).  Collective.

    The arrays follow the scene conventions of :mod:`sphpoisson.scene` (docs/guide/scenes.md): every
    rank passes any number of particles (its slice of the set), all arrays one entry per particle.

    Parameters
    ----------
    points : array_like (n, dim)
        Positions; ``dim`` (1, 2 or 3) is the problem's dimension.
    volume : array_like (n,) or None
        Particle volumes; None: the Shepard estimate ``1 / sum_j W``.
    source : array_like (n,) or str
        The right-hand side at every particle (read at the unknowns), or an expression in x, y, z.
    kind : array_like (n,), optional
        0 unknown (default), 1 Dirichlet, 2 Neumann.
    value : array_like (n,), optional
        Dirichlet values of kind 1 particles (default: ``exact`` there).
    flux, normal : array_like (n,) and (n, dim), optional
        Outward normal derivative and outward normal at kind 2 particles.
    exact : array_like (n,) or str, optional
        The exact solution, for error norms (and the default boundary data).
    options : dict, optional
        More case keys as dotted keys, e.g. ``{"sph.laplacian": "fatehi_manzari", "sph.h": 0.03,
        "solver.rtol": 1e-10}`` (default kernel, ``h_over_dx`` and Laplacian as in a case file).
    comm : mpi4py.MPI.Comm, optional
        Default ``MPI.COMM_WORLD``.
    out_dir : str, optional
        Write an output directory as ``sphpoisson run`` would; by default nothing is written.

    Returns
    -------
    Result
    """
    comm = _comm(comm)
    case, rows = _array_case(comm, points, {"volume": volume, "kind": kind, "value": value, "flux": flux,
                                            "normal": normal}, {"source": source, "exact": exact}, options)
    return _execute(comm, case, out_dir, rows=rows)


def _array_case(comm, points, arrays, problem_arrays, options):
    """The case and the scene rows of particles given in arrays (:func:`solve`, :class:`Solver`).

    Collective: every check is agreed, so a bad argument on one rank raises the same
    ``CaseError`` on every rank, and so do arguments that differ between the ranks where they
    must not (the dimension, which arrays are given, the options)."""
    from .scene import Rows
    x, arrays, problem = guarded(comm, lambda: _checked_arrays(points, arrays, problem_arrays))
    _same_on_every_rank(comm, "points", f"{x.shape[1]} coordinates per point")
    _same_on_every_rank(comm, "the arguments", "arrays " + ", ".join(sorted(arrays)) + "; "
                        + ", ".join(f"{k} {'an expression' if isinstance(v, str) else 'an array'}"
                                    for k, v in sorted(problem.items())))
    for role, v in problem.items():
        if isinstance(v, str):
            _same_on_every_rank(comm, role, repr(v))
    _same_on_every_rank(comm, "options", _canonical(options or {}))
    raw = {"name": "arrays", "domain": {"dim": x.shape[1]}, "particles": {"file": "(arrays)"},
           "boundary": {"method": "given"}, "problem": problem}
    raw = guarded(comm, lambda: apply_overrides(raw, list((options or {}).items())))
    case = guarded(comm, lambda: resolve(raw, name="arrays"))
    case["particles"]["file"] = "(arrays passed to sphpoisson.solve)"
    start = comm.exscan(len(x)) or 0
    rows = Rows(case["particles"]["file"], int(start), int(comm.allreduce(len(x))), x, arrays)
    return case, rows


def _checked_arrays(points, arrays, problem_arrays):
    """This rank's arguments as arrays, or a ``CaseError`` naming the argument.  Not collective
    (``guarded``)."""
    x = _numbers("points", points)
    if x.ndim != 2 or not 1 <= x.shape[1] <= 3:
        raise CaseError(f"points: expected an array of shape (n, dim) with dim 1, 2 or 3, got shape {x.shape}")
    out = {}
    for name, a in arrays.items():
        if a is not None:
            out[name] = _numbers(name, a, integer=name == "kind")
    problem = {}
    for role, a in problem_arrays.items():
        if isinstance(a, str):
            problem[role] = a
        elif a is not None:
            out[role] = _numbers(role, a)
            problem[role] = {"field": role}
    for name, a in out.items():
        if a.ndim == 0:
            raise CaseError(f"{name}: expected one value per point, got a scalar ({a.item()!r}); pass an array of "
                            f"{len(x)} entries")
        if len(a) != len(x):
            raise CaseError(f"{name}: {len(a)} entries for {len(x)} points")
    return x, out, problem


def _numbers(name, a, integer=False):
    """``a`` as a plain numeric array (no structured or object dtype), or a ``CaseError``."""
    values = None
    try:
        values = np.asarray(a)
        if values.dtype.names is not None or values.dtype.kind not in "biuf":
            raise TypeError
        return values if integer else values.astype(np.float64, copy=False)
    except (TypeError, ValueError):
        raise CaseError(f"{name}: expected an array of numbers, got {type(a).__name__}"
                        + (f" of dtype {values.dtype}" if isinstance(a, np.ndarray) else "")) from None


def _canonical(value):
    """A text that is equal for equal option values (for comparing the ranks' options)."""
    import json
    return json.dumps(value, sort_keys=True, default=repr)


def _same_on_every_rank(comm, name, text):
    """Raise the same ``CaseError`` on every rank unless ``text`` is the same on all.  Collective."""
    texts = comm.allgather(text)
    differ = [r for r, t in enumerate(texts) if t != texts[0]]
    if differ:
        r = differ[0]
        raise CaseError(f"{name}: every rank must pass the same; rank 0 passes {texts[0]}, rank {r} passes {texts[r]}")


def _check_solver_options(case):
    """The case's PETSc options probed as the command line probes them (``CaseError`` where
    PETSc rejects one).  Not collective."""
    from .solver import check_options
    with _isolated():
        check_options(case)


def _isolated():
    from .solver import isolated
    return isolated()


class Solver:
    """Repeated solves on one particle set: the partition, the neighbours, the matrix and the AMG
    hierarchy kept between right-hand sides and particle moves.  Collective.

    ::

        with sphpoisson.Solver(points, volume, kind=kind, options={"sph.laplacian": "gmls"}) as s:
            r1 = s.solve(f1, value=g1)         # the matrix and the preconditioner are reused ...
            r2 = s.solve(f2, value=g2)         # ... for any number of data
            s.update(points + dt * velocity)   # particles moved: same ids and kinds
            r3 = s.solve(f3, value=g3)

    The arguments are those of :func:`solve` that describe the particles; each rank passes its
    slice, as there.  :meth:`from_case` makes one of a case (file or dict).  Decisions (the rules
    are :mod:`sphpoisson.pipeline.repeated`):

    * :meth:`solve` of new data reuses everything: the right-hand side is made from the data
      and the boundary coupling kept from the assembly, then one Krylov solve on the kept
      preconditioner.  Its result is the fresh solve's to rounding (the same matrix, the same
      preconditioner, the zero initial guess).
    * :meth:`update` keeps the owners and, for a few steps, the AMG hierarchy of an earlier
      matrix; the halo, the links and the rows are built again.  The solve after it starts from
      the previous solution and ends at the solver tolerance, so it equals a fresh solve to
      that tolerance, not to rounding.  ``result.summary["repeated"]`` says what was kept and why.
    * :meth:`close` (or the ``with`` block's end) destroys the PETSc objects; a Solver is not
      usable after it.
    """

    def __init__(self, points, volume=None, *, kind=None, normal=None, options=None, comm=None):
        from .pipeline.repeated import RepeatedSolve
        self.comm = _comm(comm)
        n = guarded(self.comm, lambda: len(_numbers("points", points)))
        kinds = np.zeros(n, dtype=np.int8) if kind is None else guarded(self.comm, lambda: _numbers("kind", kind, True))
        # Placeholder data (zero): the particles' set and matrix do not depend on them.  Every
        # rank passes the same arrays, whatever kinds its own slice holds.
        from mpi4py import MPI
        present = [self.comm.allreduce(bool(has), op=MPI.LOR) for has in (kind is None or np.any(kinds == 1),
                                                                         np.any(kinds == 2))]
        data = {"volume": volume, "kind": kind, "normal": normal,
                "value": np.zeros(n) if present[0] else None, "flux": np.zeros(n) if present[1] else None}
        case, rows = _array_case(self.comm, points, data, {"source": "0"}, options)
        guarded(self.comm, lambda: _check_solver_options(case))
        with _isolated():
            self._repeated = RepeatedSolve(self.comm, case, scene_rows=rows)

    @classmethod
    def from_case(cls, case, comm=None, overrides=()):
        """A Solver of a case (a TOML file or a dict, as :func:`run` takes).  Collective.  Its
        :meth:`solve` takes expressions for ``source`` and ``exact`` (None: the case's); a case's
        lattice cannot :meth:`update`."""
        from .pipeline.repeated import RepeatedSolve
        comm = _comm(comm)
        resolved = _resolved(comm, case, overrides)
        guarded(comm, lambda: _check_solver_options(resolved))
        self = cls.__new__(cls)
        self.comm = comm
        with _isolated():
            self._repeated = RepeatedSolve(comm, resolved)
        return self

    def solve(self, source=None, value=None, flux=None, exact=None, out_dir=None):
        """Solve ``lap(u) = source`` on the particles as they are now.  Collective.

        ``source``, ``exact``: this rank's values (in the order of the arrays it passed) or an
        expression in x, y, z; ``value``, ``flux``: the Dirichlet values and Neumann fluxes
        (default: ``exact`` there).  ``out_dir``: write the output directory of this solve, as
        ``sphpoisson run`` would.  Returns a :class:`Result`.
        """
        self._live()
        if out_dir is not None:
            from .outdir import check_out_dir
            out_dir = guarded(self.comm, lambda: check_out_dir(out_dir, "run", "out_dir"))
        with _isolated():
            summary, fields = self._repeated.solve(source=source, value=value, flux=flux, exact=exact, out_dir=out_dir)
        dim = summary["case"]["domain"]["dim"]
        return Result(summary, np.asarray(fields["points"])[:, :dim], fields["arrays"])

    def update(self, points, volume=None):
        """The particles moved: this rank's new positions (and volumes), in the order of the
        arrays it passed; the same particles, the same kinds.  Collective."""
        self._live()
        with _isolated():
            self._repeated.update(points, volume)

    def close(self):
        """Destroy the matrices, the preconditioner and the KSP.  Collective."""
        if getattr(self, "_repeated", None) is not None:
            self._repeated.close()
            self._repeated = None

    def _live(self):
        if getattr(self, "_repeated", None) is None:
            raise CaseError("sphpoisson.Solver: closed (close() or the end of its with block destroyed it)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
